"""Work off the frame loop: a run's frames finished and written in order on one thread.

A frame's finishing (its mesh, metrics, views, PLY files, images and TensorBoard events), its
metrics.json and its checkpoint go to :class:`BackgroundWriter` in the order the loop would have
done them, and the loop goes on with the next frame meanwhile. One thread keeps that order, so a
checkpoint is never on disk before its frames' files; every file is written under a temporary
name and renamed, so a killed run leaves whole files only. The queue holds at most ``depth``
jobs: a slow writer holds the loop back instead of piling frames up in memory. A job's error is
raised in the loop's thread, at the next :meth:`~BackgroundWriter.submit`,
:meth:`~BackgroundWriter.flush` or :meth:`~BackgroundWriter.close`, and every job after the
failed one is skipped.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

#: Jobs that may wait for the writer: three to four frames (a frame's finishing, its metrics.json
#: and, when due, its checkpoint), so the frame loop runs at most that far ahead of it.
QUEUE_DEPTH = 8


class BackgroundWriter:
    """Runs writing jobs on one thread, in the order submitted (or in place when disabled).

    Args:
        depth: how many jobs may wait before :meth:`submit` blocks.
        enabled: False runs every job at once in the caller's thread (the same files).

    Example:
        >>> done = []
        >>> with BackgroundWriter() as writer:
        ...     for k in range(3):
        ...         writer.submit(done.append, k)
        >>> done
        [0, 1, 2]
    """

    def __init__(self, depth: int = QUEUE_DEPTH, enabled: bool = True) -> None:
        self.enabled = enabled
        self._jobs: queue.Queue[tuple[Callable[..., Any], tuple, dict] | None] = queue.Queue(depth)
        self._error: BaseException | None = None
        # set at a job's failure or by close(discard=True): every later job is skipped
        self._stopped = False
        self._thread: threading.Thread | None = None
        if enabled:
            self._thread = threading.Thread(target=self._work, name="torchfluid-writer",
                                            daemon=True)
            self._thread.start()

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                fn, args, kwargs = job
                if not self._stopped:  # after a failure the rest would write a broken run
                    fn(*args, **kwargs)
            except BaseException as exc:  # noqa: BLE001 - handed to the loop's thread
                self._error, self._stopped = exc, True
            finally:
                self._jobs.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        """Run ``fn(*args, **kwargs)`` after the jobs before it. Its arguments must not change
        afterwards (pass copies of what the loop goes on changing)."""
        self._raise()
        if self._thread is None:
            fn(*args, **kwargs)
        else:
            self._jobs.put((fn, args, kwargs))

    def flush(self) -> None:
        """Wait until every submitted job has run; raise the first error of one."""
        if self._thread is not None:
            self._jobs.join()
        self._raise()

    def close(self, discard: bool = False) -> None:
        """Run what is queued (``discard``: only the job running now), stop the thread, and
        raise the first error of a job."""
        if self._thread is not None:
            if discard:
                self._stopped = True
            self._jobs.put(None)
            self._thread.join()
            self._thread = None
        self._raise()

    def __enter__(self) -> BackgroundWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
            return
        try:  # an error is on its way already: do not raise a job's over it
            self.close()
        except Exception:  # noqa: BLE001
            pass
