"""The simulators' truth log as tracks and a separation verdict (validation of a run).

With ``GCS_SIM_TRUTH_DIR=DIR`` each embedded simulator writes ``DIR/truth-<I>.csv``: wall time
[s, Unix], simulated time [s], lat, lon [deg], alt AMSL [m] of the vehicle's true position
(sitl/builtin/README.md). A run's own record holds only what its agents reported: a frozen
agent's vehicle, still flying its last setpoint, is a gap there. The truth log has no such gap,
so it is how stall runs are judged. A real ArduPilot vehicle's truth is its own dataflash log
(:func:`dataflash_tracks`); ``gcs analyze --truth DIR`` judges a run by either.
"""

from __future__ import annotations

import math
from pathlib import Path

from typing import Any, Callable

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


def dataflash_tracks(run_dir: str | Path, origin: GeoPoint, record: dict[int, tuple[np.ndarray, np.ndarray]], *,
                     airborne_above_m: float = 1.0, max_fit_error_m: float = 0.5,
                     ) -> tuple[list[int], list[np.ndarray], list[np.ndarray], dict[int, float]]:
    """Real ArduPilot's own trajectories: the POS messages (lat, lon, alt AMSL) of the newest
    dataflash log of each ``run_dir/vehicle-<I>/logs/*.BIN``, the vehicle whose id is I. Each
    log's clock is its boot time, so it is put on the record's clock by the offset that best
    fits the vehicle's own recorded positions ``record[I]`` = (times [s since log start],
    positions (n, 3) [m, fleet ENU about ``origin``]). Returns (ids, times [s, the record's],
    positions [m, fleet ENU], mean fit error per id [m]), only samples more than
    ``airborne_above_m`` above the vehicle's lowest. InputError when no log is found or one
    fits its record worse than ``max_fit_error_m``, naming it."""
    from pymavlink import DFReader

    frame = FleetFrame(origin)
    dirs = sorted((d for d in Path(run_dir).glob("vehicle-*") if d.name.split("-", 1)[1].isdigit()),
                  key=lambda d: int(d.name.split("-", 1)[1]))
    ids, tt, pp, fits = [], [], [], {}
    for d in dirs:
        vid = int(d.name.split("-", 1)[1])
        bins = sorted((d / "logs").glob("*.BIN"))
        if not bins or vid not in record or len(record[vid][0]) < 2:
            continue
        try:
            log = DFReader.DFReader_binary(str(bins[-1]))
        except Exception as exc:  # a truncated or foreign file: pymavlink raises anything
            raise InputError(f"{bins[-1]}: not a readable dataflash log ({type(exc).__name__})") from None
        t_l, p_l = [], []
        while (m := log.recv_match(type="POS")) is not None:
            t_l.append(m.TimeUS * 1e-6)
            p_l.append(frame.enu_from_geodetic(GeoPoint(m.Lat, m.Lng, m.Alt)))
        if len(t_l) < 2:
            continue
        t_b, p_b = np.asarray(t_l), np.asarray(p_l, float).reshape(-1, 3)
        offset, err = _fit_clock(t_b, p_b, *record[vid])
        if not err <= max_fit_error_m:
            raise InputError(f"{bins[-1]}: its positions fit vehicle {vid}'s record no better than "
                             f"{err:.2f} m at any clock offset (another run's log?)")
        air = p_b[:, 2] > p_b[:, 2].min() + airborne_above_m
        ids.append(vid)
        tt.append(t_b[air] + offset)
        pp.append(p_b[air])
        fits[vid] = err
    if not ids:
        raise InputError(f"no dataflash log (vehicle-<I>/logs/*.BIN with POS) of a recorded vehicle in {run_dir}")
    return ids, tt, pp, fits


def _fit_clock(t_b: np.ndarray, p_b: np.ndarray, t_r: np.ndarray, p_r: np.ndarray) -> tuple[float, float]:
    """The offset [s] to add to the log's times ``t_b`` so that its positions ``p_b`` best match
    the record's (``t_r``, ``p_r``), and the mean distance then [m]: a 0.5 s grid over every
    overlap, refined to 5 ms."""
    pick = np.linspace(0, len(t_r) - 1, min(len(t_r), 400)).astype(int)
    t_r, p_r = t_r[pick], p_r[pick]

    def err(o: float) -> float:
        q = np.stack([np.interp(t_r - o, t_b, p_b[:, k]) for k in range(3)], axis=1)
        inside = (t_r - o >= t_b[0]) & (t_r - o <= t_b[-1])
        if inside.sum() < max(2, len(t_r) // 2):
            return math.inf
        return float(np.linalg.norm(q[inside] - p_r[inside], axis=1).mean())

    best = min(np.arange(t_r[0] - t_b[-1], t_r[-1] - t_b[0] + 0.5, 0.5), key=err)
    for step in (0.05, 0.005):
        best = min(np.arange(best - 10 * step, best + 10.5 * step, step), key=err)
    return float(best), err(float(best))


def truth_summary(path: str | Path, origin: GeoPoint, record: dict[int, tuple[np.ndarray, np.ndarray]],
                  safety: SafetyConfig = SAFETY, first_instance: int = 0, *,
                  prediction_error: Callable[[int, np.ndarray, np.ndarray], np.ndarray] | None = None,
                  record_s_of_wall: Callable[[np.ndarray], np.ndarray] | None = None) -> dict:
    """The separation verdict over the vehicles' own trajectories in ``path``: the embedded
    simulator's truth log (``truth-<instance>.csv``, ``GCS_SIM_TRUTH_DIR``; vehicle id =
    instance − ``first_instance``) or a real ArduPilot run's directory
    (``vehicle-<id>/logs/*.BIN``, :func:`dataflash_tracks`). Pairs are vehicle ids.

    ``prediction_error(id, times, positions)``: the vehicle's published-prediction errors [m]
    against a track on the record's clock; given, the summary also has them against the
    vehicles' own trajectories (``prediction_error``): the simulator's wall clock goes on the
    record's by ``record_s_of_wall`` (the run's mission clock: exact); a dataflash log's clock
    is the one fitted to the record, which carries the telemetry's delay."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"--truth {path}: not a directory")
    if any(path.glob("truth-*.csv")):
        inst, tt, pp = truth_tracks(path, origin)
        ids = [i - int(first_instance) for i in inst]
        source, fits = "simulator truth log", {}
    else:
        ids, tt, pp, fits = dataflash_tracks(path, origin, record)
        source = "ArduPilot dataflash logs"
    v = verdict_from_tracks(safety, tt, pp, max_gap_s=0.5)
    pair = (lambda p: None if p is None else [ids[p[0]], ids[p[1]]])
    pred: dict[str, Any] | None = None
    if prediction_error is not None and (record_s_of_wall is not None or source != "simulator truth log"):
        per = {}
        for vid, t, p in zip(ids, tt, pp):
            t_r = record_s_of_wall(t) if source == "simulator truth log" else t  # type: ignore[misc]
            e = prediction_error(vid, t_r, p)
            if e.size:
                per[str(vid)] = {"rms_m": round(float(np.sqrt(np.mean(e ** 2))), 4), "max_m": round(float(e.max()), 4),
                                 "samples": int(e.size)}
        pred = {"clock": "mission clock" if source == "simulator truth log" else "fitted to the record",
                "worst_rms_m": max((r["rms_m"] for r in per.values()), default=None),
                "max_m": max((r["max_m"] for r in per.values()), default=None), "vehicles": per}
    return {"source": source, "path": str(path), "vehicles": ids,
            "min_separation_m": round(v.min_euclidean_m, 4) if math.isfinite(v.min_euclidean_m) else None,
            "min_pair": pair(v.pair_euclidean),
            "min_separation_ellipsoid_m": round(v.min_scaled_m, 4) if math.isfinite(v.min_scaled_m) else None,
            "min_pair_ellipsoid": pair(v.pair_scaled),
            "collision_free": v.collision_free,
            "clock_fit_error_m_max": round(max(fits.values()), 4) if fits else None,
            "prediction_error": pred}
