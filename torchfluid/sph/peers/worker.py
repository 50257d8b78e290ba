"""The line protocol between ``bench peers`` and a peer's script (standard library only).

A peer script runs in the peers' own virtual environment, where torchfluid is not installed; it
imports this file from its own folder. It sets its scene up, takes the warm-up steps, then
answers on stdout, one line per request read on stdin:

* ``steps N``: take N steps; answer ``{"seconds": wall time of the N steps, "steps": N,
  "max_speed": the fastest fluid particle's speed after them, m/s}`` (a check that the fluid
  stayed physical: a dam break of height H runs at about sqrt(2 g H) at most);
* ``quit``: exit.

Answers are JSON after :data:`MARKER`, so that whatever the peer itself prints (a timer, a log)
is told apart from them. The first answer, once set up and warmed up, is ``{"ready": true, ...}``
with what the script reports about its scene (particle counts, threads).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from typing import Any

#: Prefix of every protocol line on stdout.
MARKER = "@peer "


def answer(data: dict[str, Any]) -> None:
    """Write one protocol line."""
    sys.stdout.write(MARKER + json.dumps(data) + "\n")
    sys.stdout.flush()


def serve(
    step: Callable[[int], None], max_speed: Callable[[], float], info: dict[str, Any]
) -> None:
    """Announce ``info`` as ready, then time ``step(n)`` (which takes n steps and returns once
    they are done) for every ``steps N`` request until ``quit`` or end of input; ``max_speed()``
    is read after the timing."""
    answer({"ready": True, **info})
    for line in sys.stdin:
        words = line.split()
        if not words or words[0] == "quit":
            return
        n = int(words[1])
        start = time.perf_counter()
        step(n)
        seconds = time.perf_counter() - start
        answer({"seconds": seconds, "steps": n, "max_speed": float(max_speed())})
