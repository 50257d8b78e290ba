#!/usr/bin/env python
"""The share of each frame's gap that the guided fluid's surface closed, for a reconstruct run.

    OMP_NUM_THREADS=1 python scripts/dev/gap_closed.py CONFIG [--video V] [--set K=V ...]

Runs ``torchfluid reconstruct CONFIG ...`` into a temporary folder and prints, per frame, the
surface's rise over the frame projected on the gap it started with (target surface minus the
fluid's surface at the frame's start, both with their means removed, at the target columns):
1 closes the gap, below 1 lags it, above 1 overshoots (docs/BENCHMARKS.md, "The flow's closure").
Frame 0's gap is what the fluid's start in frame 0's shape left, near nothing, so its share is
noise.
"""

import json
import shutil
import sys
import tempfile

import torchfluid.pipeline as pipeline
from torchfluid.cli import main as cli


def main() -> None:
    shares = []
    advance = pipeline.Reconstructor.advance_frame

    def measured(self, fluid, frame, targets, offset, previous=None, trust_heights=True,
                 surface=None, neighbors=None):
        start = self.surface(fluid) if surface is None else surface
        result = advance(self, fluid, frame, targets, offset, previous, trust_heights, surface,
                         neighbors)
        gap = self.target_surface(targets, offset) - start
        rise = result.surface - start
        gap, rise = gap - gap.mean(), rise - rise.mean()
        shares.append(float((rise * gap).sum() / (gap * gap).sum().clamp_min(1e-30)))
        return result

    pipeline.Reconstructor.advance_frame = measured
    out = tempfile.mkdtemp()
    quiet = ["output.render_video=false", "output.meshes=false", "output.particles=false"]
    args = sys.argv[1:]
    if "--set" not in args:
        args += ["--set"]
    at = args.index("--set") + 1
    try:
        cli(["-q", "reconstruct", *args[:at], *quiet, *args[at:], "--out", f"{out}/run"])
    except SystemExit as exc:
        if exc.code:
            shutil.rmtree(out, ignore_errors=True)
            raise
    with open(f"{out}/run/metrics.json") as f:
        summary = json.load(f)["summary"]
    shutil.rmtree(out, ignore_errors=True)
    print(f"surface / truth std {summary['surface_rmse_rel']:.4f}, {summary['particles']} "
          "particles; the share of the gap closed, per frame:")
    print(" ".join(f"{s:.2f}" for s in shares))


if __name__ == "__main__":
    main()
