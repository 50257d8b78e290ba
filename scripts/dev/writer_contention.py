#!/usr/bin/env python
"""What work beside the frame loop costs it: the Quickstart's frame 4 alone, beside a thread of
the same process doing small torch operations, and beside a process doing the same.

    OMP_NUM_THREADS=1 python scripts/dev/writer_contention.py [--rounds 4]

Runs `torchfluid reconstruct configs/gentle_waves.yaml` for 5 frames (no files beyond the
metrics), keeps the state that frame 4 starts from, then times `Reconstructor.advance_frame` of
it (median of 5 per condition, the conditions interleaved per round). The busy work is a loop
of element-wise operations on 25,600 floats and a little pure Python, about what the views of a
frame are made of.
"""

import argparse
import multiprocessing
import statistics
import threading
import time

import torch
from guided_step_parts import captured_frame, median_ms  # this folder, first on the path


def busy(until: float) -> None:
    """Small torch operations and some Python until ``until`` (time.time())."""
    torch.set_num_threads(1)
    a, b = torch.randn(25_600), torch.randn(25_600)
    while time.time() < until:
        for _ in range(50):
            (a * b + a).clamp(0, 1).sum()
        [i * i for i in range(2_000)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    advance, rec, frame_args, kwargs = captured_frame([])

    def frame_ms(repeat: int = 5) -> float:
        return median_ms(lambda: advance(rec, *frame_args, **kwargs), repeat)

    results: dict[str, list[float]] = {"alone": [], "beside a thread": [],
                                       "beside a process": []}
    with torch.no_grad():
        frame_ms(2)
        for _ in range(args.rounds):
            results["alone"].append(frame_ms())
            thread = threading.Thread(target=busy, args=(time.time() + 3.0,))
            thread.start()
            time.sleep(0.2)
            results["beside a thread"].append(frame_ms())
            thread.join()
            process = multiprocessing.get_context("spawn").Process(
                target=busy, args=(time.time() + 6.0,))
            process.start()
            time.sleep(2.5)  # past the child's imports
            results["beside a process"].append(frame_ms())
            process.join()
    alone = statistics.median(results["alone"])
    for name, values in results.items():
        median = statistics.median(values)
        rounds = " / ".join(f"{v:.1f}" for v in values)
        print(f"{name:18s} {rounds} ms  (median {median:.1f} ms, {median / alone:.2f}x)")


if __name__ == "__main__":
    main()
