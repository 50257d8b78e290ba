#!/usr/bin/env python
"""The learned stage's own light, its side chosen two ways: by the skewness of the heights
(`crest_side`, what the stage does) and by the light head's own sign (what it did before).

    OMP_NUM_THREADS=1 python scripts/dev/light_side_ab.py [--checkpoint PATH] [--quick]

Prints, for each rule, `bench sfs`'s quadrant table (`light_sides`: every scene and held-out
family under tilts 45/135/225/315 at slant 45) and the training validation of the checkpoint
(`validate` on `configs/train/sfs_unet.yaml`'s validation sets). The head's sign is measured by
running the same code with `crest_side` keeping the head's direction.
"""

import argparse
from pathlib import Path
from unittest import mock

import torch

import torchfluid.heightfield.learned as learned
import torchfluid.train.loop as train_loop
from torchfluid.heightfield.bench import (
    FAMILY_FRAMES,
    FAMILY_KINDS,
    FAMILY_SEEDS,
    SCENE_KINDS,
    light_sides,
    light_sides_table,
)
from torchfluid.train.config import load_train_config
from torchfluid.train.data import validation_sets

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train" / "sfs_unet.yaml"


def head_side(network, windows, direction, pooled=True):
    """``crest_side`` with the light head's own sign kept."""
    return direction, network.heights(windows, direction)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="a learned.pt instead of the shipped network")
    parser.add_argument("--quick", action="store_true", help="two scenes, one draw: a smoke run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    extra = [f"heightfield.checkpoint={args.checkpoint}"] if args.checkpoint else []
    kinds = [(k, (0,), 25) for k in SCENE_KINDS] + [(k, FAMILY_SEEDS, FAMILY_FRAMES)
                                                     for k in FAMILY_KINDS]
    if args.quick:
        kinds = [("fountain", (0,), 3), ("crossing_swells", (0,), 3)]
    network = learned.read_learned_checkpoint(args.checkpoint or learned.DEFAULT_CHECKPOINT)
    sets = validation_sets(load_train_config(CONFIG, []))
    for label, side in (("the light head's sign", head_side), ("crest_side", learned.crest_side)):
        with mock.patch.object(learned, "crest_side", side), \
                mock.patch.object(train_loop, "crest_side", side):
            rows = light_sides(kinds, 32 if args.quick else 128, torch.device("cpu"),
                               ["heightfield.stage=learned", "heightfield.light_input=estimate",
                                *extra], ["heightfield.stage=learned", *extra])
            valid = train_loop.validate(network.network, sets, torch.device("cpu"))
        print(f"## the side by {label}\n\n{light_sides_table(rows)}\n")
        print(f"training validation: light error {valid['light_error_deg_mean']:.1f} deg, "
              f"heights under the estimate {valid['rmse_rel_estimated_mean']:.3f}\n")


if __name__ == "__main__":
    main()
