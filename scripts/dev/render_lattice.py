#!/usr/bin/env python
"""The particle lattice in the top-view render, by depth smoothing, on a run's own particles.

    python scripts/dev/render_lattice.py RUN_DIR [--figure PNG]

Re-renders every frame of a finished run (its ``particles/frame_NNNNN.ply``, its input and
height fields recomputed from its ``config.yaml``) with each ``render.smoothing`` and prints, as
means over the frames: the lattice measure of the render without and with the Eq. 6 detail
(:func:`torchfluid.metrics.lattice_power_db`: its spectral power at the lattice's frequencies over
the input frame's, dB), PSNR / SSIM against the input without and with the detail, the share of
the input's power at the waves' frequencies (below half the lattice frequency) the render without
the detail holds, and the median seconds of one top-view render; then the median seconds of one
surface mesh (``output.meshes``). ``--figure PNG`` saves the last frame's input beside its
renders without the detail by each smoothing, captioned (docs/lattice_before_after.png).
docs/BENCHMARKS.md ("Rendering without the particle lattice") lists the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from torchfluid.config import load_config
from torchfluid.io.ply import read_ply
from torchfluid.io.source import open_source
from torchfluid.metrics import band_power, lattice_power_db
from torchfluid.pipeline import Reconstructor
from torchfluid.render.views import labelled_strip, render_top_view
from torchfluid.runtime import read_json

SMOOTHINGS = ("bilateral", "curvature", "narrow")


def main(run: Path, figure: Path | None = None) -> None:
    cfg = load_config(run / "config.yaml")
    device = torch.device("cpu")
    source = open_source(cfg)
    chunks = source.chunks(cfg.video.chunk_size, device)
    first = next(chunks)
    rec, plan = Reconstructor.for_input(cfg, source.info, first.frames, device)
    frames, highs = [first.frames], [plan.first.high]
    for chunk in chunks:
        frames.append(chunk.frames)
        highs.append(rec.height_fields(chunk.frames, frames[-2][-1]).high)
    frame_all, high_all = torch.cat(frames), torch.cat(highs)
    paths = sorted((run / "particles").glob("frame_*.ply"))
    particles = [torch.from_numpy(read_ply(p)["positions"]).float() for p in paths]
    period = rec.block.spacing / rec.pixel_size
    summary = read_json(run / "metrics.json")["summary"]
    view = rec.patch_view(summary.get("still_level", rec.block.rest_level))
    print(f"{run}: {len(paths)} frames, {frame_all.shape[-1]}x{frame_all.shape[-2]} px, "
          f"{particles[0].shape[0]} particles, lattice period {period:.2f} px")
    print("| smoothing | lattice, low | lattice, low + high | PSNR low | PSNR low + high | "
          "SSIM low | SSIM low + high | wave power kept | s per render |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    panels = [("input", frame_all[-1])]
    for smoothing in SMOOTHINGS:
        v = dataclasses.replace(view, cfg=dataclasses.replace(view.cfg, smoothing=smoothing))
        rows, seconds = [], []
        for k, positions in enumerate(particles):
            frame, high = frame_all[k], high_all[k]
            t = time.perf_counter()
            top = render_top_view(v, frame, positions, high)
            seconds.append(time.perf_counter() - t)
            c = top.comparison
            low = c.render.image_low.mean(0, keepdim=True)
            waves = band_power(low, period, (0.0, 0.5)) / band_power(frame, period, (0.0, 0.5))
            rows.append((lattice_power_db(low, frame, period), top.lattice_power_db, c.psnr_low,
                         c.psnr_detail, c.ssim_low, c.ssim_detail, float(waves)))
        panels.append((f"{smoothing}: lattice {rows[-1][0]:+.1f} dB", low))
        m = [statistics.fmean(r[i] for r in rows) for i in range(7)]
        print(f"| {smoothing} | {m[0]:+.1f} dB | {m[1]:+.1f} dB | {m[2]:.2f} dB | {m[3]:.2f} dB | "
              f"{m[4]:.3f} | {m[5]:.3f} | {m[6]:.2f} | {statistics.median(seconds):.3f} |")
    seconds = []
    for positions in particles:
        state = rec.solver.initial_state(positions)
        t = time.perf_counter()
        mesh = rec.surface_mesh(state)
        seconds.append(time.perf_counter() - t)
    print(f"surface mesh: {statistics.median(seconds):.3f} s (median), {len(mesh.faces)} faces, "
          f"iso level {rec.mesh_settings().iso_level:.3f}")
    if figure is not None:
        strip = labelled_strip(panels).expand(3, -1, -1)
        rgb = (strip.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(figure), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--figure", type=Path, default=None)
    args = parser.parse_args()
    main(args.run, args.figure)
