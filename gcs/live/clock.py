"""The run's shared mission clock (see :mod:`gcs.live.agent` for how agents use it)."""

from __future__ import annotations

import time


class MissionClock:
    """``(time.time() − epoch_wall_s) · speedup`` [s]: the run's shared clock (see module doc)."""

    def __init__(self, epoch_wall_s: float, speedup: float) -> None:
        self.epoch_wall_s = float(epoch_wall_s)
        self.speedup = float(speedup)

    def __call__(self) -> float:
        return (time.time() - self.epoch_wall_s) * self.speedup

    def wall_period(self, mission_s: float) -> float:
        """Wall-clock seconds of a mission-time interval [s]."""
        return mission_s / self.speedup
