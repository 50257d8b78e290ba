"""The frame schedule of Sec. 4: settle unguided, then Psi guided steps per video frame.

The paper writes ``Psi = Delta T / Delta t = 40`` for 25 fps and ``Delta t = 0.001 s`` (its
"0.04 ms" is a typo for 0.04 s). Psi is rounded to a whole number of steps and the guided step is
set to ``T / Psi`` exactly, so that the simulation clock meets every frame time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from torchfluid.errors import ConfigError

#: The most guided steps a video frame may take: frames so far apart (more than 36 s at the
#: Quickstart's 3.64 ms step) are no guide to the water between them, and each would take hours.
MAX_STEPS_PER_FRAME = 10_000


@dataclass(frozen=True)
class FrameSchedule:
    """Steps of the guided phase.

    Attributes:
        frame_interval: T = 1 / fps, seconds.
        steps_per_frame: Psi, guided SPH steps per video frame.
        dt: the guided step T / Psi, seconds.
        interpolate: targets move linearly from one frame's to the next over the Psi steps
            (else they jump once per frame, as in the paper).
    """

    frame_interval: float
    steps_per_frame: int
    dt: float
    interpolate: bool = False

    @classmethod
    def from_rates(cls, fps: float, dt: float, interpolate: bool = False) -> FrameSchedule:
        """The schedule for a video at ``fps`` and a requested guided step ``dt``.

        >>> FrameSchedule.from_rates(25.0, 0.001).steps_per_frame
        40
        """
        if fps <= 0:
            raise ConfigError(f"video frame rate must be > 0, got {fps}")
        if dt <= 0:
            raise ConfigError(f"guidance.dt must be > 0, got {dt}")
        interval = 1.0 / fps
        if dt > interval:
            raise ConfigError(
                f"guidance.dt = {dt} s is longer than the frame interval {interval:g} s; "
                "it must be at most 1/fps"
            )
        steps = max(1, round(interval / dt))
        return cls(interval, _bounded(steps, fps), interval / steps, interpolate)

    @classmethod
    def within(cls, fps: float, dt_max: float, interpolate: bool = False) -> FrameSchedule:
        """The schedule with the fewest guided steps per frame whose step is at most ``dt_max``.

        >>> FrameSchedule.within(25.0, 0.0028).steps_per_frame  # 0.04 s / 15 = 2.67 ms
        15
        """
        if fps <= 0:
            raise ConfigError(f"video frame rate must be > 0, got {fps}")
        interval = 1.0 / fps
        steps = steps_within(interval, dt_max)
        return cls(interval, _bounded(steps, fps), interval / steps, interpolate)

    def target_weight(self, elapsed: float) -> float:
        """Interpolation weight of the next frame's targets ``elapsed`` seconds into the frame."""
        if not self.interpolate:
            return 1.0
        return min(1.0, elapsed / self.frame_interval)


def _bounded(steps: int, fps: float) -> int:
    if steps > MAX_STEPS_PER_FRAME:
        raise ConfigError(
            f"a frame rate of {fps:g} fps ({1.0 / fps:g} s between frames) needs {steps:,} "
            f"guided steps a frame, more than {MAX_STEPS_PER_FRAME:,}: give the video's real "
            "frame rate (video.fps)"
        )
    return steps


def steps_within(duration: float, dt_max: float) -> int:
    """The fewest equal steps of at most ``dt_max`` that cover ``duration`` seconds.

    >>> steps_within(0.04, 0.001), steps_within(0.25, 0.00275)  # a frame; a settle
    (40, 91)
    """
    return max(1, math.ceil(duration / dt_max - 1e-9))
