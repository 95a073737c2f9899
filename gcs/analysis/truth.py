"""The simulators' truth log as tracks and a separation verdict (validation of a run).

With ``GCS_SIM_TRUTH_DIR=DIR`` each embedded simulator writes ``DIR/truth-<I>.csv``: wall time
[s, Unix], simulated time [s], lat, lon [deg], alt AMSL [m] of the vehicle's true position
(sitl/builtin/README.md). A run's own record holds only what its agents reported: a frozen
agent's vehicle, still flying its last setpoint, is a gap there. The truth log has no such gap,
so it is how stall runs are judged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.config import SAFETY, SafetyConfig
from core.errors import InputError
from core.frames import FleetFrame, GeoPoint
from core.separation import SeparationVerdict, verdict_from_tracks


def truth_tracks(truth_dir: str | Path, origin: GeoPoint, *, airborne_above_m: float = 1.0,
                 ) -> tuple[list[int], list[np.ndarray], list[np.ndarray]]:
    """(instances, wall times [s], positions [m, fleet ENU about ``origin``]) of every
    ``truth-<I>.csv`` in ``truth_dir``, in instance order; only samples more than
    ``airborne_above_m`` above the lowest one of that vehicle (on the ground, vehicles stand
    where their homes are)."""
    files = sorted(Path(truth_dir).glob("truth-*.csv"), key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        raise InputError(f"no truth-<I>.csv in {truth_dir} (was GCS_SIM_TRUTH_DIR set for the run?)")
    frame = FleetFrame(origin)
    ids, tt, pp = [], [], []
    for f in files:
        rows = np.loadtxt(f, delimiter=",", ndmin=2)
        if rows.size == 0:
            continue
        rows = rows[rows[:, 4] > rows[:, 4].min() + airborne_above_m]
        enu = np.array([frame.enu_from_geodetic(GeoPoint(a, b, h)) for a, b, h in rows[:, 2:5]]).reshape(-1, 3)
        ids.append(int(f.stem.split("-")[1]))
        tt.append(rows[:, 0])
        pp.append(enu)
    return ids, tt, pp


def truth_verdict(truth_dir: str | Path, origin: GeoPoint, safety: SafetyConfig = SAFETY) -> SeparationVerdict:
    """Separation in both metrics over the true, airborne trajectories (gaps over 0.5 s of wall
    time, a stalled simulator, are not interpolated). Pairs are indices in instance order."""
    _ids, tt, pp = truth_tracks(truth_dir, origin)
    return verdict_from_tracks(safety, tt, pp, max_gap_s=0.5)
