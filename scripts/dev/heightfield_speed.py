#!/usr/bin/env python
"""Frames per second of height-field stages on one 16-frame chunk at 128 x 128, interleaved in one
process (each stage once per round, median of the rounds after a warm-up call):

    OMP_NUM_THREADS=1 python scripts/dev/heightfield_speed.py [--rounds 7] [--checkpoint PATH ...]

The stages: `pentland`, the shipped `learned` network with the light given and estimated, the
same two rows for every `--checkpoint` (a `learned.pt` of a training run), and the shipped network
run one frame at a time (`frame_by_frame`, as `lambert_fit` runs its learned start).
`torchfluid bench sfs` times each stage alone (median of 3); this puts them side by side, so that
a ratio between them holds on a noisy machine.
"""

import argparse
import statistics
import time

import torch

from torchfluid.config import load_config
from torchfluid.heightfield import build_stage
from torchfluid.scenes import build_scene

BASE = ["scene.resolution=128", "scene.frames=16"]


def stages(checkpoints: list[str]) -> dict[str, list[str]]:
    out = {"pentland": [], "learned": ["heightfield.stage=learned"],
           "learned@estimate": ["heightfield.stage=learned", "heightfield.light_input=estimate"]}
    for path in checkpoints:
        out[f"learned {path}"] = [*out["learned"], f"heightfield.checkpoint={path}"]
        out[f"learned@estimate {path}"] = [*out["learned@estimate"],
                                           f"heightfield.checkpoint={path}"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--checkpoint", nargs="*", default=[])
    args = parser.parse_args()
    torch.set_num_threads(1)
    scene = build_scene(load_config(None, BASE))
    frames = scene.render(scene.heights())
    built = {k: build_stage(load_config(None, [*BASE, *v])) for k, v in
             stages(args.checkpoint).items()}
    # the network one frame at a time, as lambert_fit's learned start runs it
    each = build_stage(load_config(None, [*BASE, *stages([])["learned"]]))
    each.frame_by_frame = True
    built["learned, frame by frame"] = each
    times: dict[str, list[float]] = {k: [] for k in built}
    with torch.no_grad():
        for stage in built.values():
            stage(frames)
        for _ in range(args.rounds):
            for name, stage in built.items():
                start = time.perf_counter()
                stage(frames)
                times[name].append(time.perf_counter() - start)
    for name, seconds in times.items():
        print(f"{name:40s} {frames.shape[0] / statistics.median(seconds):7.1f} frames/s")


if __name__ == "__main__":
    main()
