"""The one call into splashsurf, and the child process that makes meshes beside the frame loop.

pysplashsurf holds Python's interpreter lock while it meshes (0.03 s a Quickstart frame), so a
thread that meshes stops every other thread of the process meanwhile. This file, run as a
script, is the child :class:`torchfluid.mesh.MeshProcess` starts: it reads ``(points,
arguments)`` requests pickled on its stdin and answers each with the mesh's arrays (or the
error) pickled on its stdout, through :func:`splashsurf_mesh`, the same call an in-process mesh
makes. It imports numpy and pysplashsurf only (no torchfluid module), so it starts in a fraction
of a second and cannot pick up another torchfluid than its parent's.
"""

from __future__ import annotations

import os
import pickle
import sys
from typing import Any

import numpy as np
import pysplashsurf


def splashsurf_mesh(points: np.ndarray, arguments: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``pysplashsurf.reconstruction_pipeline(points, **arguments)``'s mesh as (V, 3) float32
    vertices and (F, 3) int64 triangles."""
    mesh = pysplashsurf.reconstruction_pipeline(points, **arguments)[0].mesh
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.triangles, dtype=np.int64)


def serve(requests, replies) -> None:
    """Answer pickled requests until the input ends: ``("mesh", vertices, triangles)`` or
    ``("error", text)`` for each."""
    while True:
        try:
            points, arguments = pickle.load(requests)
        except EOFError:
            return
        try:
            reply: tuple = ("mesh", *splashsurf_mesh(points, arguments))
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001 - handed back (a Rust panic is a BaseException)
            reply = ("error", f"{type(exc).__name__}: {exc}")
        pickle.dump(reply, replies, protocol=pickle.HIGHEST_PROTOCOL)
        replies.flush()


if __name__ == "__main__":
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # whatever else is printed goes to stderr, not into the replies
    serve(sys.stdin.buffer, replies)
