"""The fluid's start, flat against moved onto frame 0 (``guidance.initial_shape``), per config.

    OMP_NUM_THREADS=1 python scripts/dev/initial_shape_check.py [CONFIG ...] [--json FILE]

Runs ``torchfluid reconstruct CONFIG --set guidance.initial_shape=S`` for S in flat, frame (no
video, images, particles or checkpoints written) and prints the fluid surface's RMSE over the
truth's std, its first three frames, and Eq. 7 where the scene has particles.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
QUIET = ["output.render_video=false", "output.image_every=0", "output.points_every=0",
         "output.particles=false", "output.checkpoint_every=0"]
CONFIGS = ["gentle_waves", "slight_waves", "surge", "fountain", "sph_tank"]


def run(config: Path, shape: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "torchfluid.cli", "-q", "reconstruct", str(config),
                        "--out", f"{tmp}/run", "--set", *QUIET,
                        f"guidance.initial_shape={shape}"], check=True, stdout=subprocess.DEVNULL)
        metrics = json.loads(Path(f"{tmp}/run/metrics.json").read_text())
    s, rows = metrics["summary"], metrics["frames"]
    depth = s.get("depth_rmse_mean")
    return {"config": config.stem, "initial_shape": shape,
            "surface_rmse_rel": s["surface_rmse_rel"],
            "surface_rmse_mm": 1e3 * s["surface_rmse_mean"],
            "first_frames_rel": [r["surface_rmse"] / r["truth_std"] for r in rows[:3]],
            "depth_rmse_mm": None if depth is None else 1e3 * depth,
            "seconds_per_frame": s["seconds_per_frame"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("configs", nargs="*", default=CONFIGS)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = []
    for name in args.configs:
        for shape in ("flat", "frame"):
            row = run(ROOT / "configs" / f"{name}.yaml", shape)
            rows.append(row)
            first = " ".join(f"{x:.2f}" for x in row["first_frames_rel"])
            eq7 = "" if row["depth_rmse_mm"] is None else f"  Eq. 7 {row['depth_rmse_mm']:.3f} mm"
            print(f"{name:14s} {shape:5s} surface {row['surface_rmse_rel']:.4f} "
                  f"({row['surface_rmse_mm']:.3f} mm)  frames 0-2 {first}{eq7}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
