"""The run's shared mission clock (see :mod:`gcs.live.agent` for how agents use it)."""

from __future__ import annotations

import time


def host_wall_s(skew_s: float = 0.0) -> float:
    """This host's wall clock [s, Unix time], ``skew_s`` off (fault injection: a host whose clock
    is not synchronised)."""
    return time.time() + skew_s


class MissionClock:
    """``(time.time() − epoch_wall_s) · speedup`` [s]: the run's shared clock (see module doc)."""

    def __init__(self, epoch_wall_s: float, speedup: float, skew_s: float = 0.0) -> None:
        self.epoch_wall_s = float(epoch_wall_s)
        self.speedup = float(speedup)
        #: fault injection: this host's wall clock is off by this much [s] (see host_wall_s)
        self.skew_s = float(skew_s)

    def __call__(self) -> float:
        return (host_wall_s(self.skew_s) - self.epoch_wall_s) * self.speedup

    def wall_period(self, mission_s: float) -> float:
        """Wall-clock seconds of a mission-time interval [s]."""
        return mission_s / self.speedup
