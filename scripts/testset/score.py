#!/usr/bin/env python
"""Score torchfluid on the independently rendered test set (scripts/testset/make_testset.py).

Every video goes through torchfluid's command line alone, with the light and the pixel size given
(``--set``, from OUT/manifest.json) and its ground truth given only to score it (``video.truth``);
nothing else of the video is known to the run unless ``--camera given`` passes its camera too.

* ``torchfluid heights`` for every stage: the low-frequency field (``heightfield_rel``, what the
  fluid follows) and the whole height field (``heightfield_full_rel``) against the truth, RMSE
  over the truth's standard deviation, from heights.npz, and the photometric residual where the
  version reports it;
* ``torchfluid reconstruct`` for the stages of ``--fluid``: the fluid surface against the truth
  (``surface_rmse_rel``), sized as the config sizes it (``--spacing-bounds`` caps
  ``fluid.spacing_bounds`` for quicker runs: a short chop then gets too few particles).

    python scripts/testset/score.py OUT [--stages pentland lambert_fit tsai_shah]
        [--fluid pentland lambert_fit] [--camera given|unknown] [--light given|auto]
        [--frames 10] [--only VIDEO ...] [--spacing-bounds MIN MAX] [--set KEY=VALUE ...]
        [--json scores.json] [--config CONFIG] [--loud]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

QUIET = ["output.render_video=false", "output.image_every=0", "output.points_every=0",
         "output.particles=false", "output.checkpoint_every=0"]
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "gentle_waves.yaml"
#: Stages that are a stage with settings (the rows of ``torchfluid bench sfs``).
STAGE_SETTINGS = {
    "lambert_fit@learned": ["heightfield.stage=lambert_fit", "heightfield.fit_start=learned"],
}


def overrides(video: Path, entry: dict, stage: str, args) -> list[str]:
    out = [*entry["set"], *STAGE_SETTINGS.get(stage, [f"heightfield.stage={stage}"]),
           f"video.truth={video / 'ground_truth.npz'}",
           f"video.stop={args.frames}"]
    if args.camera == "given":
        out += entry["camera_set"]
    if args.light == "auto":
        out = [o for o in out if not o.startswith("light.")] + ["light=auto"]
    return out + args.set


def command(name: str, config: Path, video: Path, out: str, settings: list[str], args) -> list:
    quiet = [] if args.loud else ["-q"]
    return [sys.executable, "-m", "torchfluid.cli", *quiet, name, str(config), "--video",
            str(video / "frames"), "--out", out, "--device", "cpu", "--set", *settings]


def relative_rmse(field: np.ndarray, truth: np.ndarray) -> float:
    """RMSE of fields (T, 1, H, W), their means removed, over the truth's std; mean over T."""
    field = field - field.mean(axis=(2, 3), keepdims=True)
    rel = np.sqrt(((field - truth) ** 2).mean(axis=(1, 2, 3))) / truth.std(axis=(1, 2, 3))
    return float(rel.mean())


def heights(video: Path, entry: dict, stage: str, args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(command("heights", args.config, video, f"{tmp}/run",
                                      overrides(video, entry, stage, args), args),
                              capture_output=True, text=True)
        if proc.returncode != 0:
            return {"error": proc.stderr.strip().splitlines()[-1]}
        data = np.load(f"{tmp}/run/heights.npz")
        low, truth = data["low"].astype(np.float64), data["ground_truth"].astype(np.float64)
        full = data["heights"].astype(np.float64)
        summary = json.loads(Path(f"{tmp}/run/metrics.json").read_text())["summary"]
    return {"heightfield_rel": relative_rmse(low, truth),
            "heightfield_full_rel": relative_rmse(full, truth),
            "photometric_residual": summary.get("photometric_residual_mean"),
            "light": summary.get("light"), "light_estimate": summary.get("light_estimate"),
            "light_error_deg": summary.get("light_error_deg_mean")}


def fluid(video: Path, entry: dict, stage: str, args) -> dict:
    settings = [*QUIET, *overrides(video, entry, stage, args)]
    if args.spacing_bounds:
        settings.append(f"fluid.spacing_bounds=[{args.spacing_bounds[0]},{args.spacing_bounds[1]}]")
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(command("reconstruct", args.config, video, f"{tmp}/run", settings,
                                      args), capture_output=True, text=True)
        if proc.returncode != 0:
            return {"fluid_error": proc.stderr.strip().splitlines()[-1]}
        summary = json.loads(Path(f"{tmp}/run/metrics.json").read_text())["summary"]
    truth_std = summary["surface_rmse_mean"] / summary["surface_rmse_rel"]
    return {"surface_rel": summary["surface_rmse_rel"],
            "fluid_heightfield_rel": summary["heightfield_rmse_mean"] / truth_std,
            "photometric_residual_fluid": summary.get("photometric_residual_fluid_mean"),
            "particles": summary["particles"], "steps_per_frame": summary["steps_per_frame"],
            "seconds_per_frame": summary["seconds_per_frame"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the test set folder")
    parser.add_argument("--stages", nargs="+", default=["pentland", "lambert_fit", "tsai_shah"])
    parser.add_argument("--fluid", nargs="*", default=["pentland", "lambert_fit"],
                        help="stages also reconstructed in full (the fluid surface)")
    parser.add_argument("--camera", choices=("given", "unknown"), default="unknown")
    parser.add_argument("--light", choices=("given", "auto"), default="given")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--spacing-bounds", type=float, nargs=2,
                        help="fluid.spacing_bounds of the fluid runs (default: the config's)")
    parser.add_argument("--only", nargs="*")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--config", type=Path, default=CONFIG,
                        help="the config every run starts from (default configs/gentle_waves.yaml)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="settings added to every run (for instance heightfield.checkpoint=F)")
    parser.add_argument("--loud", action="store_true",
                        help="no --quiet (for a torchfluid without it)")
    args = parser.parse_args()
    manifest = json.loads((args.out / "manifest.json").read_text())
    rows = []
    for entry in manifest:
        if args.only and entry["name"] not in args.only:
            continue
        for stage in args.stages:
            video = args.out / entry["name"]
            row = {"video": entry["name"], "stage": stage, "across_light": entry["across_light"],
                   **heights(video, entry, stage, args)}
            if stage in args.fluid:
                row.update(fluid(video, entry, stage, args))
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"camera": args.camera, "light": args.light,
                                         "frames": args.frames, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
