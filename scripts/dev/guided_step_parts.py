#!/usr/bin/env python
"""Where a guided frame of the Quickstart spends its time: the frame, its SPH steps, and the parts
of one guided step.

    OMP_NUM_THREADS=1 python scripts/dev/guided_step_parts.py [KEY=VALUE ...]  # guidance.dt=auto

Runs `torchfluid reconstruct configs/gentle_waves.yaml` for 5 frames (no files beyond the
metrics), keeps the state that frame 4 starts from, then times (medians of 5 and of 30):
`Reconstructor.advance_frame` of frame 4 and the share of it inside `solver.step`; one guided
step; the same step without guidance; the guidance hook alone, and its forces, interior-flow
sample and pair list.
"""

import shutil
import statistics
import sys
import tempfile
import time

import torch

import torchfluid.pipeline as pipeline
from torchfluid.cli import main as cli
from torchfluid.guidance.forces import guidance_acceleration

FRAME = 4


def median_ms(fn, repeat: int = 30) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def captured_frame(overrides: list[str]):
    """``advance_frame`` itself, and the Reconstructor and the arguments of the Quickstart's
    frame :data:`FRAME` (a run of FRAME + 1 frames with ``overrides``)."""
    captured = {}
    advance = pipeline.Reconstructor.advance_frame

    def capture(self, fluid, frame, targets, offset, previous=None, **kwargs):
        if frame == FRAME:
            captured.update(rec=self, args=(fluid, frame, targets, offset, previous),
                            kwargs=kwargs)
        return advance(self, fluid, frame, targets, offset, previous, **kwargs)

    pipeline.Reconstructor.advance_frame = capture
    out = tempfile.mkdtemp()
    quiet = ["output.render_video=false", "output.meshes=false", "output.particles=false"]
    try:
        cli(["-q", "reconstruct", "configs/gentle_waves.yaml", "--out", f"{out}/run", "--set",
             f"scene.frames={FRAME + 1}", *quiet, *overrides])
    except SystemExit:
        pass
    finally:
        shutil.rmtree(out, ignore_errors=True)
        pipeline.Reconstructor.advance_frame = advance
    return advance, captured["rec"], captured["args"], captured["kwargs"]


def main() -> None:
    torch.set_num_threads(1)
    advance, rec, args, kwargs = captured_frame(sys.argv[1:])
    fluid, _, targets, offset, _ = args
    surface = kwargs.get("surface")
    solver = rec.solver

    with torch.no_grad():
        in_steps = []
        step = solver.step

        def timed_step(*a, **kw):
            start = time.perf_counter()
            result = step(*a, **kw)
            in_steps.append(time.perf_counter() - start)
            return result

        frames = []
        for _ in range(5):
            in_steps.clear()
            solver.step = timed_step
            start = time.perf_counter()
            result = advance(rec, *args, **kwargs)
            frames.append((time.perf_counter() - start, sum(in_steps), len(in_steps)))
            del solver.step
        total, steps, count = sorted(frames)[2]
        print(f"frame {FRAME}: {1e3 * total:.1f} ms, {count} steps taking {1e3 * steps:.1f} ms "
              f"({100 * steps / total:.0f} %)")

        flow = rec.interior_flow(fluid, targets, offset, surface)
        pairs = pipeline.TargetPairs(rec.weights.h, pipeline.PAIR_SKIN * rec.weights.h,
                                     solver.box)
        hook = pipeline.guidance_hook(targets, rec.weights, solver, pairs, [], flow)
        dt = rec.schedule.dt
        state, cache, _ = solver.step(fluid, None, dt, hook)
        rho = state.densities
        pair_list = pairs(state.positions, targets.positions)
        parts = {
            "guided step": lambda: solver.step(state, cache, dt, hook),
            "unguided step": lambda: solver.step(state, cache, dt, None),
            "guidance hook": lambda: hook(state, rho),
            "  forces": lambda: guidance_acceleration(
                state.positions, state.velocities, rho, solver.mass, targets, pair_list,
                rec.weights, box=solver.box),
            "  flow sample": lambda: flow.sample(state.positions),
            "  pair list (kept)": lambda: pairs(state.positions, targets.positions),
        }
        for name, fn in parts.items():
            print(f"{name:20s} {median_ms(fn):6.2f} ms")
        print(f"{state.n} fluid particles, {targets.positions.shape[0]} targets, "
              f"{pair_list[0].numel()} fluid-target pairs, {result.steps[-1].dt:.4g} s steps")


if __name__ == "__main__":
    main()
