"""Post-flight analysis of a run log (issue 6): metrics as a JSON-able summary + time series.

    run = load_run("logs/transform-....mcap")      # LogFormatError if not ours
    result = analyze(run)                          # Analysis(summary: dict, series: dict)
    result.summary["min_separation_m"]

Times in the summary are seconds since the **log start** (first vehicle pose) unless the key
says otherwise; ``arrival_time_s`` is measured from the **transform start** (the logged
assignment, else the first DMPC step, else the log start). Positions are fleet ENU [m].

Pairwise metrics use every vehicle's pose resampled onto one common grid (``dt_s``, default
0.05 s) by linear interpolation; a vehicle contributes only inside its own first..last sample.
The ellipsoid metric is the DMPC's ``||M⁻¹ Δ||_n`` with M = diag(1, 1, c) (paper eqs. 34–35),
c, n and r_min read from the logged configuration (defaults c = 2, n = 2, r_min = 1.5 m).

Top-level summary keys are stable (scripts read them; ``format`` names the version):
``min_separation_m``, ``min_pair``, ``min_time_s``, ``min_separation_ellipsoid_m``,
``time_below_r_min_s``, ``near_misses``, ``max_final_error_m``, ``arrival_time_s``,
``arrived``, ``lost_vehicles``, ``formation_error_final_rms_m``, ``solve_ms_p50``,
``solve_ms_p99``, ``late_steps``, ``late_fraction``, ``fallback_steps``,
``dropped_datagrams``, ``received_datagrams``, ``ok`` and ``checks`` (the run's targets);
detail sections ``log``, ``config``, ``separation``, ``vehicles``, ``formation``, ``solver``,
``exchange``, ``assignment``, ``events``.

Per-vehicle metrics (arrival, final error, path, tracking, speed) cover the **transform
window**: from the ``phase transform`` event to the next phase event (see
``RunLogger.log_phase``); separation covers the whole log. A vehicle whose poses stop more
than 2 s before the others' is *lost*, and so is one the run declared lost (its event "vehicle N
lost: ..."): listed, and left out of the fleet's final figures.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.config import ARRIVAL, SAFETY, TIMING, RunConfig, SafetyConfig
from core.errors import InputError
from core.frames import GeoPoint
from core.separation import unobserved_intervals, verdict_from_minima
from gcs.runlog import writer
from gcs.runlog.reader import LogContents, check_ours, decode, read_log

#: per-vehicle topic suffixes the analysis decodes (the others are skipped unread)
_NEEDED = ("pose", "state", "setpoint", "dmpc", "udp", "prediction")
_FLEET_NEEDED = (writer.TOPIC_ASSIGNMENT, writer.TOPIC_GOALS, writer.TOPIC_EVENTS, writer.TOPIC_LEG)

#: Logs without a logged configuration are read with the tool's defaults (core.config).
DEFAULT_R_MIN_M = SAFETY.r_min_m
DEFAULT_SCALE_Z_C = SAFETY.scale_z_c
DEFAULT_NORM_N = SAFETY.norm_n
DEFAULT_H_S = TIMING.h_s
#: arrival tolerance for logs that do not say theirs: the final-error target
DEFAULT_ARRIVE_TOL_M = ARRIVAL.final_tol_m
#: at most this many samples on the common grid (0.05 s covers 83 min; longer → coarser)
MAX_GRID_STEPS = 100_000
#: ``summary["format"]``: bumped when a key changes meaning or disappears
ANALYSIS_FORMAT = "formation-gcs-analysis/1"


#: the orchestrator's event when it declares a vehicle lost (gcs.live.orchestrator.mark_lost)
_LOST_EVENT = re.compile(r"^vehicle (\d+) lost: ")


def _wanted(topic: str) -> bool:
    if topic in _FLEET_NEEDED:
        return True
    if topic.startswith("/vehicle/"):
        return topic.rsplit("/", 1)[-1] in _NEEDED
    return False


@dataclass(frozen=True)
class AnalysisConfig:
    """Analysis settings. Distances [m], times [s]."""

    dt_s: float = 0.05  #: common resampling grid step for pairwise metrics
    arrive_tol_m: float | None = None  #: arrived = within this of the slot from then on;
    #: None → the logged ``arrive_tol_m`` of the run's config, else 0.5 m
    near_miss_factor: float = 1.5  #: near miss = a pair closer than this × r_min (an episode)
    late_ms: float | None = None  #: a DMPC step is late beyond this lateness; None → h_s/2
    r_min_m: float | None = None  #: override the logged r_min
    scale_z_c: float | None = None  #: override the logged ellipsoid c
    baselines: bool = True  #: recompute assignment baselines (needs core.assign)
    lost_gap_s: float = 2.0  #: lost = poses end this long before the fleet's (within the window)
    max_pose_gap_s: float = 1.0  #: poses further apart than this [s]: unobserved in between
    max_final_error_m: float = 0.5  #: check: every vehicle ends within this of its slot
    max_late_fraction: float = 0.01  #: check: at most this fraction of DMPC steps late
    #: also judge separation by the vehicles' own trajectories in this directory: the embedded
    #: simulator's truth log or a real ArduPilot run's dataflash logs (gcs.analysis.truth)
    truth_dir: str | Path | None = None

    def __post_init__(self) -> None:
        if not self.dt_s > 0:
            raise InputError(f"dt_s must be > 0, got {self.dt_s}")
        if self.arrive_tol_m is not None and not self.arrive_tol_m > 0:
            raise InputError(f"arrive_tol_m must be > 0, got {self.arrive_tol_m}")
        if not self.near_miss_factor >= 1:
            raise InputError(f"near_miss_factor must be >= 1, got {self.near_miss_factor}")


@dataclass
class Track:
    """Samples of one quantity: ``t_s`` (n,) [s since log start] and ``v`` (n, 3)."""

    t_s: np.ndarray
    v: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class RunData:
    """The decoded contents of one log that the metrics need."""

    path: Path
    log: LogContents
    t0_ns: int
    vehicle_ids: list[int]
    pose: dict[int, Track]
    vel: dict[int, Track]
    #: setpoint positions; ``t_s`` is the plan time each samples (the log's ``plan_t_s``), or its
    #: stamp in logs without it
    setpoint: dict[int, Track]
    dmpc: dict[int, dict[str, Any]]
    udp: dict[int, list[dict[str, Any]]]
    assignment: dict[str, Any] | None
    assignment_t_s: float | None
    goals_enu_m: np.ndarray | None  #: (n_ids, 3) row per vehicle id order of ``vehicle_ids``
    events: list[dict[str, Any]]
    metadata: dict[str, Any]
    r_min_m: float
    scale_z_c: float
    norm_n: int
    h_s: float
    arrive_tol_m: float | None = None  #: as logged by the run (None if absent)
    #: mission legs (``/mission/leg``): ``index``, ``name``, ``fixed``, ``t_start_s``, ``t_end_s``
    #: [s since log start; end None while unfinished] and ``goals_enu_m`` (row per vehicle id)
    legs: list[dict[str, Any]] = field(default_factory=list)
    #: published predictions per vehicle: first-sample times (P,) [s since log start], steps
    #: (P,) [s] and positions (P, K, 3) [m, fleet ENU] (all predictions share K)
    prediction: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)


def _predictions(log: LogContents, topic: str, t0: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A vehicle's logged predictions (see RunData.prediction); the ones of another length
    than the first (a re-configured horizon) are left out."""
    t0s, hs, pos = [], [], []
    for _t, m in decode(log, topic):
        p = m.get("pos_enu_m")
        if not isinstance(p, list) or not p:
            continue
        a = np.asarray(p, float)
        if a.ndim != 2 or a.shape[1] != 3 or (pos and a.shape != pos[0].shape):
            continue
        t0s.append(_num(m.get("t0_s")) - t0 / 1e9)
        hs.append(_num(m.get("h_s")))
        pos.append(a)
    if not pos:
        return np.zeros(0), np.zeros(0), np.zeros((0, 1, 3))
    return np.array(t0s), np.array(hs), np.stack(pos)


def prediction_errors(pred: tuple[np.ndarray, np.ndarray, np.ndarray], t_s: np.ndarray, p_enu_m: np.ndarray,
                      t_lo: float, t_hi: float, max_gap_s: float = 0.3) -> np.ndarray:
    """|published − flown| [m] at equal times: each prediction's samples from its first until the
    next prediction's first (while it is the newest one its neighbours hold; on time that is one
    sample, a step ahead), against the track (``t_s``, ``p_enu_m``) interpolated there (within
    ``max_gap_s`` of a sample on both sides), inside [t_lo, t_hi]."""
    t0, h, pos = pred
    if len(t0) == 0 or len(t_s) < 2:
        return np.zeros(0)
    order = np.argsort(t0, kind="stable")
    t0, h, pos = t0[order], h[order], pos[order]
    k_n = pos.shape[1]
    times = t0[:, None] + h[:, None] * np.arange(k_n)[None, :]  # (P, K)
    nxt = np.append(t0[1:], np.inf)
    keep = (times <= nxt[:, None] + 1e-6) & (times >= t_lo) & (times <= t_hi)
    tq = times[keep]
    pq = pos[keep]
    if tq.size == 0:
        return np.zeros(0)
    j = np.clip(np.searchsorted(t_s, tq), 1, len(t_s) - 1)
    ok = (tq >= t_s[0]) & (tq <= t_s[-1]) & (tq - t_s[j - 1] <= max_gap_s) & (t_s[j] - tq <= max_gap_s)
    flown = np.stack([np.interp(tq, t_s, p_enu_m[:, ax]) for ax in range(3)], axis=1)
    return np.linalg.norm(pq[ok] - flown[ok], axis=1)


@dataclass
class Analysis:
    summary: dict[str, Any]
    series: dict[str, Any] = field(default_factory=dict)
    run: RunData | None = None


def _find_key(obj: Any, key: str, depth: int = 0) -> Any:
    """First value of ``key`` anywhere in nested dicts (breadth first), or None."""
    if depth > 6 or not isinstance(obj, Mapping):
        return None
    if key in obj:
        return obj[key]
    for v in obj.values():
        r = _find_key(v, key, depth + 1)
        if r is not None:
            return r
    return None


def _config_value(meta: dict[str, Any], key: str, default: Any) -> Any:
    for name in ("config", "dmpc", "mission", *meta.keys()):
        v = _find_key(meta.get(name), key)
        if v is not None:
            return v
    return default


def _track(samples: list[tuple[float, list[float]]]) -> Track:
    if not samples:
        return Track(np.zeros(0), np.zeros((0, 3)))
    samples.sort(key=lambda s: s[0])
    t = np.fromiter((s[0] for s in samples), float, len(samples))
    v = np.array([s[1] for s in samples], float).reshape(-1, 3)
    return Track(t, v)


_NUMX = rb"(-?[0-9][0-9.eE+-]*)"
_POSE_RE = re.compile(rb'"position":\{"x":' + _NUMX + rb',"y":' + _NUMX + rb',"z":' + _NUMX + rb"\}")


def _vec_re(key: str) -> re.Pattern[bytes]:
    return re.compile(b'"' + key.encode() + rb'":\[' + _NUMX + b"," + _NUMX + b"," + _NUMX + rb"\]")


_VEL_RE = _vec_re("vel_enu_mps")
_SP_RE = _vec_re("pos_enu_m")
_PLAN_T_RE = re.compile(rb'"plan_t_s":' + _NUMX)


def _rel_s(times_ns: list[int], t0_ns: int) -> np.ndarray:
    """Times [ns] → seconds since ``t0_ns`` (exact in int64; float64 beyond its range)."""
    try:
        return (np.array(times_ns, dtype=np.int64) - t0_ns) / 1e9
    except OverflowError:  # u64 log times past 2^63 (a corrupt or exotic clock)
        return (np.array(times_ns, dtype=np.float64) - float(t0_ns)) / 1e9


def _fast_track(log: LogContents, topic: str, pattern: re.Pattern[bytes], t0: int,
                times: re.Pattern[bytes] | None = None) -> Track | None:
    """Fast path: pull one 3-vector per message out of the raw JSON with a regex (the writer's
    compact layout); None if any message does not match (then the caller parses JSON).
    ``times``: a regex for each message's time [s, the log's clock] instead of its stamp."""
    td = log.messages.get(topic)
    if not td:
        return Track(np.zeros(0), np.zeros((0, 3)))
    blob = b"\n".join(td.datas)
    found = pattern.findall(blob)
    stamps = times.findall(blob) if times is not None else None
    if len(found) != len(td) or (stamps is not None and len(stamps) != len(td)):
        return None
    try:
        v = np.array(found, dtype=np.bytes_).astype(float).reshape(-1, 3)
        t = (_rel_s(td.times, t0) if stamps is None
             else np.array(stamps, dtype=np.bytes_).astype(float) - t0 / 1e9)
    except ValueError:
        return None
    order = np.argsort(t, kind="stable")
    return Track(t[order], v[order])


def load_run(path: str | Path) -> RunData:
    """Read and decode ``path`` (complete or truncated). Raises LogFormatError / InputError."""
    log = read_log(path, topics=_wanted)
    check_ours(log)
    ids = log.vehicle_ids
    pose, vel, sp, dmpc, udp, preds = {}, {}, {}, {}, {}, {}
    firsts = [min(td.times) for i in ids
              if (td := log.messages.get(writer.vehicle_topic(writer.TOPIC_POSE, i)))]
    if not firsts:
        raise InputError(f"{log.path} has no vehicle pose messages: nothing to analyse")
    t0 = min(firsts)

    def ts(t_ns: int) -> float:
        return (t_ns - t0) / 1e9

    for i in ids:
        topic = writer.vehicle_topic(writer.TOPIC_POSE, i)
        pose[i] = _fast_track(log, topic, _POSE_RE, t0) or _track(
            [(ts(t), _p3(m["pose"]["position"])) for t, m in decode(log, topic)
             if _is_pose(m)])
        topic = writer.vehicle_topic(writer.TOPIC_STATE, i)
        vel[i] = _fast_track(log, topic, _VEL_RE, t0) or _track(
            [(ts(t), m["vel_enu_mps"]) for t, m in decode(log, topic)
             if _is3(m.get("vel_enu_mps"))])
        topic = writer.vehicle_topic(writer.TOPIC_SETPOINT, i)
        # at the plan times they sample (plan_t_s, mission time like the stamps), so that the
        # tracking error compares plan and flight at equal times; older logs: at their stamps
        sp[i] = _fast_track(log, topic, _SP_RE, t0, times=_PLAN_T_RE) or _fast_track(log, topic, _SP_RE, t0) or _track(
            [(ts(t), m["pos_enu_m"]) for t, m in decode(log, topic)
             if _is3(m.get("pos_enu_m"))])
        topic = writer.vehicle_topic(writer.TOPIC_DMPC, i)
        dmpc[i] = _dmpc_fast(log, topic, t0) or _dmpc_arrays(
            decode(log, topic, drop_matrices=True), ts)
        udp[i] = [dict(m, t_s=ts(t)) for t, m in
                  decode(log, writer.vehicle_topic(writer.TOPIC_UDP, i))]
        preds[i] = _predictions(log, writer.vehicle_topic(writer.TOPIC_PREDICTION, i), t0)

    if not any(len(tr) for tr in pose.values()):
        raise InputError(f"{log.path} has no readable vehicle pose messages: nothing to analyse")
    assignment, a_t = None, None
    amsgs = decode(log, writer.TOPIC_ASSIGNMENT)
    if amsgs:
        a_tns, assignment = amsgs[-1]
        a_t = ts(a_tns)
    goals = None
    gmsgs = decode(log, writer.TOPIC_GOALS)
    try:
        if gmsgs:
            goals = np.asarray(gmsgs[-1][1].get("goal_enu_m"), float)
        elif assignment and assignment.get("goal_enu_m") and assignment.get("assignment"):
            g = np.asarray(assignment["goal_enu_m"], float)
            goals = g[np.asarray(assignment["assignment"], int)]
    except (ValueError, TypeError, IndexError):
        goals = None  # malformed: report no goal rather than fail
    if goals is not None:
        if goals.ndim != 2 or goals.shape[1] != 3 or len(goals) <= max(ids):
            goals = None  # inconsistent: report no goal rather than wrong numbers
        else:
            goals = goals[np.asarray(ids)]
    events = [{"t_s": ts(t), "level": int(_num(m.get("level")) if math.isfinite(_num(m.get("level")))
                                          else 0), "message": str(m.get("message", "")),
               "name": m.get("name", "")} for t, m in decode(log, writer.TOPIC_EVENTS)]

    meta = {name: log.meta(name) for name in log.metadata}
    legs = _legs(log, ts, gmsgs, ids)
    formation_legs = [leg for leg in legs if not leg["fixed"] and leg["goals_enu_m"] is not None]
    if formation_legs:  # the fleet's goals: the last formation's (not the return over the homes)
        goals = formation_legs[-1]["goals_enu_m"]
    return RunData(
        path=log.path, log=log, t0_ns=t0, vehicle_ids=ids, pose=pose, vel=vel, setpoint=sp,
        dmpc=dmpc, udp=udp, assignment=assignment, assignment_t_s=a_t, goals_enu_m=goals,
        events=events, metadata=meta, legs=legs, prediction=preds,
        **_logged_config(meta))


def _legs(log: LogContents, ts, goal_msgs: list, ids: list[int]) -> list[dict[str, Any]]:
    """The mission's legs from ``/mission/leg`` marks, each with the goals sent at its start."""
    legs: dict[int, dict[str, Any]] = {}
    for t_ns, m in decode(log, writer.TOPIC_LEG):
        try:
            k = int(m["index"])
        except (KeyError, TypeError, ValueError):
            continue
        leg = legs.setdefault(k, {"index": k, "name": str(m.get("name", k)), "fixed": bool(m.get("fixed", False)),
                                  "t_start_s": None, "t_end_s": None, "goals_enu_m": None})
        if m.get("edge") == "start":
            leg["t_start_s"] = ts(t_ns)
        elif m.get("edge") == "end":
            leg["t_end_s"] = ts(t_ns)
            leg["fixed"] = bool(m.get("fixed", leg["fixed"]))
    out = sorted((leg for leg in legs.values() if leg["t_start_s"] is not None), key=lambda x: x["t_start_s"])
    for leg in out:
        # the goals logged at the leg's start (with its assignment), row per vehicle id
        at = [g for t_ns, g in goal_msgs if abs(ts(t_ns) - leg["t_start_s"]) < 1.0]
        try:
            g = np.asarray(at[-1].get("goal_enu_m"), float) if at else None
            if g is not None and g.ndim == 2 and g.shape[1] == 3 and len(g) > max(ids):
                leg["goals_enu_m"] = g[np.asarray(ids)]
        except (ValueError, TypeError, IndexError):
            pass
    return out


def _logged_config(meta: dict[str, Any]) -> dict[str, Any]:
    """r_min, c, n, h and the arrival tolerance of the run: from its logged ``RunConfig``
    (``config.run``, core.config) when present, else searched in older logs' metadata."""
    run_d = (meta.get("config") or {}).get("run") if isinstance(meta.get("config"), dict) else None
    if isinstance(run_d, dict):
        rc = RunConfig.from_dict(run_d)
        return {"r_min_m": rc.safety.r_min_m, "scale_z_c": rc.safety.scale_z_c, "norm_n": rc.safety.norm_n,
                "h_s": rc.timing.h_s, "arrive_tol_m": rc.arrival.tol_m}
    return {"r_min_m": float(_config_value(meta, "r_min_m", DEFAULT_R_MIN_M)),
            "scale_z_c": float(_config_value(meta, "scale_z_c", DEFAULT_SCALE_Z_C)),
            "norm_n": int(_config_value(meta, "norm_n", DEFAULT_NORM_N)),
            "h_s": float(_config_value(meta, "h_s", DEFAULT_H_S)),
            "arrive_tol_m": _opt_float(_config_value(meta, "arrive_tol_m", None))}


def _opt_float(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) and f > 0 else None


def _p3(p: Mapping[str, float]) -> list[float]:
    return [p["x"], p["y"], p["z"]]


def _is_pose(m: dict) -> bool:
    try:
        return all(isinstance(m["pose"]["position"][k], (int, float)) for k in "xyz")
    except (KeyError, TypeError):
        return False


def _is3(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v)


def _num(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


_NUM_OR_NULL = rb"(-?[0-9][0-9.eE+-]*|null)"
_DMPC_NUM_RE = {k: re.compile(b'"' + k.encode() + b'":' + _NUM_OR_NULL)
                for k in ("solve_ms", "build_ms", "iterations", "lateness_ms", "missed_steps")}
_DMPC_STATUS_RE = re.compile(rb'"status":"([^"\\]*)"')
_DMPC_LATE_RE = re.compile(rb'"late":(true|false|null)')
_DMPC_ACTIVE_RE = re.compile(rb'"active_constraints":\[([-0-9, ]*)\]')


def _dmpc_fast(log: LogContents, topic: str, t0: int) -> dict[str, Any] | None:
    """Fast path for DMPC steps: the few scalar fields the metrics use, pulled out of the raw
    JSON by regex. A field found in every message is used, one found in none is missing
    (NaN); anything else (a field in some messages only, or nested twice) → None, and the
    caller parses the JSON."""
    td = log.messages.get(topic)
    if not td:
        return None
    n = len(td)
    blob = b"\n".join(td.datas)

    def column(pattern: re.Pattern[bytes]) -> list[bytes] | None:
        found = pattern.findall(blob)
        if len(found) == n:
            return found
        return [] if not found else None

    out: dict[str, Any] = {"t_s": _rel_s(td.times, t0)}
    for key, pattern in _DMPC_NUM_RE.items():
        col = column(pattern)
        if col is None:
            return None
        if not col:
            out[key] = np.full(n, np.nan)
            continue
        try:
            out[key] = np.array([b"nan" if c == b"null" else c for c in col],
                                dtype=np.bytes_).astype(float)
        except ValueError:
            return None
    status = column(_DMPC_STATUS_RE)
    late = column(_DMPC_LATE_RE)
    active = column(_DMPC_ACTIVE_RE)
    if status is None or late is None or active is None or not status:
        return None
    out["status"] = [s.decode("utf-8", "replace") for s in status]
    out["late_flag"] = [None if x == b"null" else x == b"true" for x in late] if late else [None] * n
    out["n_active"] = (np.array([0.0 if not a.strip() else a.count(b",") + 1.0 for a in active])
                       if active else np.zeros(n))
    return out


def _dmpc_arrays(steps: list[tuple[int, dict]], ts) -> dict[str, Any]:
    n = len(steps)
    out = {
        "t_s": np.fromiter((ts(t) for t, _ in steps), float, n),
        "solve_ms": np.fromiter((_num(m.get("solve_ms")) for _, m in steps), float, n),
        "build_ms": np.fromiter((_num(m.get("build_ms")) for _, m in steps), float, n),
        "iterations": np.fromiter((_num(m.get("iterations")) for _, m in steps), float, n),
        "lateness_ms": np.fromiter((_num(m.get("lateness_ms")) for _, m in steps), float, n),
        "missed_steps": np.fromiter((_num(m.get("missed_steps")) for _, m in steps), float, n),
        "late_flag": [m.get("late") for _, m in steps],
        "n_active": np.fromiter((len(m.get("active_constraints") or ()) for _, m in steps),
                                float, n),
        "status": [str(m.get("status", "unknown")) for _, m in steps],
    }
    return out


# --- metrics -------------------------------------------------------------------------------

def _floats(values: list) -> np.ndarray:
    """Finite floats of a list (non-numbers and non-finite values dropped)."""
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        a = np.asarray([v for v in values if isinstance(v, (int, float))], dtype=float)
    return a[np.isfinite(a)]


def _pct(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else None


def _r(x: float | None, nd: int = 3) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), nd)


def resample(tracks: Mapping[int, Track], ids: list[int], t_grid: np.ndarray,
             max_gap_s: float | None = None) -> np.ndarray:
    """Positions (T, N, 3) of vehicles ``ids`` at ``t_grid`` by linear interpolation; NaN
    outside each vehicle's own sample range, and inside gaps longer than ``max_gap_s`` [s]
    (the vehicle was unobserved: a straight line between two samples is no track)."""
    out = np.full((len(t_grid), len(ids), 3), np.nan)
    for k, i in enumerate(ids):
        tr = tracks[i]
        if len(tr) == 0:
            continue
        if len(tr) == 1:
            sel = np.isclose(t_grid, tr.t_s[0], atol=1e-9)
            out[sel, k] = tr.v[0]
            continue
        inside = (t_grid >= tr.t_s[0]) & (t_grid <= tr.t_s[-1])
        tg = t_grid[inside]
        for ax in range(3):
            out[inside, k, ax] = np.interp(tg, tr.t_s, tr.v[:, ax])
        if max_gap_s is not None:
            for a, b in unobserved_intervals(tr.t_s, max_gap_s):
                out[(t_grid > a) & (t_grid < b), k] = np.nan
    return out


def pair_distances(pos: np.ndarray, scale_z_c: float = 1.0, norm_n: int = 2
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For (T, N, 3) positions: (iu, ju, D) with D (T, P) the distance of each pair
    ``(iu[p], ju[p])``, ``||M⁻¹(p_i − p_j)||_n`` with M = diag(1, 1, c) (eq. 34); c = 1, n = 2 is
    the Euclidean distance."""
    n = pos.shape[1]
    iu, ju = np.triu_indices(n, 1)
    d = pos[:, iu, :] - pos[:, ju, :]
    if scale_z_c != 1.0:
        d[..., 2] /= scale_z_c
    if norm_n == 2:
        dist = np.sqrt(np.einsum("tpk,tpk->tp", d, d))
    else:
        dist = np.sum(np.abs(d) ** norm_n, axis=2) ** (1.0 / norm_n)
    return iu, ju, dist


def _episodes(below: np.ndarray) -> int:
    """Number of separate episodes (runs of True along axis 0), summed over columns."""
    if below.size == 0:
        return 0
    b = below.astype(np.int8)
    starts = (b[0] == 1).sum() + (np.diff(b, axis=0) == 1).sum()
    return int(starts)


def _separation(run: RunData, cfg: AnalysisConfig, r_min: float, c: float
                ) -> tuple[dict[str, Any], dict[str, Any]]:
    ids = run.vehicle_ids
    # a vehicle whose poses stop for longer than max_pose_gap_s was unobserved then (e.g. its
    # agent was frozen): separation is not judged for it in those intervals, and they are listed
    unobserved = {str(i): [[_r(a, 3), _r(b, 3)] for a, b in unobserved_intervals(run.pose[i].t_s, cfg.max_pose_gap_s)]
                  for i in ids if len(run.pose[i]) > 1}
    unobserved = {k: v for k, v in unobserved.items() if v}
    starts = [run.pose[i].t_s[0] for i in ids if len(run.pose[i])]
    ends = [run.pose[i].t_s[-1] for i in ids if len(run.pose[i])]
    t_lo, t_hi = min(starts), max(ends)
    # bounded memory: a very long log (or a corrupt timestamp) gets a coarser grid, said so
    dt = max(cfg.dt_s, (t_hi - t_lo) / (MAX_GRID_STEPS - 1))
    n_steps = int(math.floor((t_hi - t_lo) / dt + 1e-9)) + 1
    grid = t_lo + dt * np.arange(n_steps)
    pos = resample(run.pose, ids, grid, cfg.max_pose_gap_s)
    series: dict[str, Any] = {"t_s": grid, "pos_enu_m": pos, "ids": ids, "dt_s": dt}
    empty = {"min_separation_m": None, "min_pair": None, "min_time_s": None,
             "min_separation_ellipsoid_m": None, "min_pair_ellipsoid": None,
             "min_time_ellipsoid_s": None, "time_below_r_min_s": 0.0,
             "time_below_r_min_ellipsoid_s": 0.0, "violations": 0, "near_misses": 0,
             "near_miss_threshold_m": r_min * cfg.near_miss_factor, "grid_dt_s": dt,
             "unobserved": unobserved}
    if len(ids) < 2:
        return empty, series
    iu, ju, de = pair_distances(pos)
    _, _, dm = pair_distances(pos, c, run.norm_n)
    series.update(pairs=(iu, ju), dist_m=de, dist_ellipsoid_m=dm)
    out = dict(empty)
    for key, d, pair_key, time_key in (("min_separation_m", de, "min_pair", "min_time_s"),
                                       ("min_separation_ellipsoid_m", dm, "min_pair_ellipsoid",
                                        "min_time_ellipsoid_s")):
        if np.all(np.isnan(d)):
            continue
        flat = int(np.nanargmin(d))
        tk, pk = divmod(flat, d.shape[1])
        out[key] = _r(d[tk, pk], 4)
        out[pair_key] = [ids[iu[pk]], ids[ju[pk]]]
        out[time_key] = _r(grid[tk], 3)
    with np.errstate(invalid="ignore"):
        below_e = de < r_min
        below_m = dm < r_min
        near = de < r_min * cfg.near_miss_factor
    out["time_below_r_min_s"] = _r(float(below_e.any(axis=1).sum()) * dt, 3)
    out["time_below_r_min_ellipsoid_s"] = _r(float(below_m.any(axis=1).sum()) * dt, 3)
    out["violations"] = _episodes(below_e)
    out["near_misses"] = _episodes(near)
    series["fleet_min_dist_m"] = np.nanmin(np.where(np.isnan(de), np.inf, de), axis=1)
    return out, series


def _transform_window(run: RunData) -> tuple[float, float]:
    """(start, end) of the transform phase [s since log start].

    A mission (``/mission/leg`` marks): from the first leg's start to the end of its last
    formation leg (the return over the homes is not part of it). Otherwise start: the ``phase
    transform`` event (see :func:`gcs.runlog.writer.RunLogger.log_phase`), else the logged
    assignment, else the first DMPC step, else the log start. End: the next ``phase ...`` event
    after the start (e.g. ``phase landing``), else the end of the log."""
    formation_legs = [leg for leg in run.legs if not leg["fixed"]]
    if formation_legs:
        end = formation_legs[-1]["t_end_s"]
        return run.legs[0]["t_start_s"], (math.inf if end is None else end)
    phases = [(e["t_s"], str(e["message"])[len(writer.PHASE_PREFIX):].strip())
              for e in run.events if str(e.get("message", "")).startswith(writer.PHASE_PREFIX)]
    t_start = next((t for t, name in phases if name == "transform"), None)
    if t_start is None:
        if run.assignment_t_s is not None:
            t_start = run.assignment_t_s
        else:
            firsts = [d["t_s"][0] for d in run.dmpc.values() if len(d["t_s"])]
            t_start = min(firsts) if firsts else 0.0
    t_end = next((t for t, name in phases if t > t_start and name != "transform"), math.inf)
    return t_start, t_end


def _arrival_s(t_s: np.ndarray, err_m: np.ndarray, tol_m: float, t0_s: float) -> float | None:
    """When a vehicle came within ``tol_m`` of its slot for good [s after ``t0_s``]: 0 when it
    always was, None when it was not (yet) at the last sample. ``err_m``: its distance at ``t_s``."""
    outside = np.nonzero(err_m > tol_m)[0]
    if len(outside) == 0:
        return 0.0
    if outside[-1] + 1 < len(err_m):
        return float(t_s[outside[-1] + 1] - t0_s)
    return None


def _final_pose(tr: Track, t_end: float) -> np.ndarray | None:
    """Last pose at or before ``t_end`` (the end of the transform), None if there is none."""
    k = int(np.searchsorted(tr.t_s, t_end, side="right"))
    return tr.v[k - 1] if k > 0 else None


def _vehicles(run: RunData, tol_m: float, t_start: float, t_end: float) -> list[dict[str, Any]]:
    """Per-vehicle metrics over the transform window [t_start, t_end]."""
    out = []
    for k, i in enumerate(run.vehicle_ids):
        tr = run.pose[i]
        row: dict[str, Any] = {"id": i, "pose_samples": len(tr)}
        if len(tr) == 0:
            out.append(row)
            continue
        w = (tr.t_s >= t_start) & (tr.t_s <= t_end)
        if w.sum() < 1:  # no sample inside the window: use the whole track
            w = np.ones(len(tr), bool)
        p = tr.v[w]
        tw = tr.t_s[w]
        final = p[-1]
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
        path = float(seg.sum())
        goal = None if run.goals_enu_m is None else run.goals_enu_m[k]
        straight = float(np.linalg.norm((goal if goal is not None else p[-1]) - p[0]))
        row.update(start_enu_m=[_r(x) for x in p[0]], final_enu_m=[_r(x) for x in final],
                   path_length_m=_r(path), straight_line_m=_r(straight),
                   path_ratio=_r(path / straight) if straight > 1e-6 else None,
                   last_pose_s=_r(tr.t_s[-1]))
        if goal is not None:
            err = np.linalg.norm(p - goal, axis=1)
            row["goal_enu_m"] = [_r(x) for x in goal]
            row["final_error_m"] = _r(float(np.linalg.norm(final - goal)), 4)
            arrival = _arrival_s(tw, err, tol_m, t_start)
            row["arrival_time_s"] = None if arrival is None else _r(arrival)
        else:
            row["goal_enu_m"] = row["final_error_m"] = row["arrival_time_s"] = None
        # tracking error: the plan (as setpoints sampled it) vs the pose at the same times
        s = run.setpoint[i]
        sw = ((s.t_s >= max(tr.t_s[0], t_start)) & (s.t_s <= min(tr.t_s[-1], t_end))
              if len(s) else None)
        if sw is not None and sw.any():
            at = np.stack([np.interp(s.t_s[sw], tr.t_s, tr.v[:, ax]) for ax in range(3)], 1)
            e = np.linalg.norm(s.v[sw] - at, axis=1)
            row["rms_tracking_error_m"] = _r(float(np.sqrt(np.mean(e ** 2))))
            row["max_tracking_error_m"] = _r(float(e.max()))
        else:
            row["rms_tracking_error_m"] = row["max_tracking_error_m"] = None
        # prediction error: what it published (its neighbours avoid that) vs the pose then
        e = prediction_errors(run.prediction.get(i, (np.zeros(0),) * 3), tr.t_s, tr.v, t_start, t_end)
        row["rms_prediction_error_m"] = _r(float(np.sqrt(np.mean(e ** 2)))) if e.size else None
        row["max_prediction_error_m"] = _r(float(e.max())) if e.size else None
        # speed and acceleration: from the logged velocity, else from the poses
        v = run.vel[i]
        vw = (v.t_s >= t_start) & (v.t_s <= t_end) if len(v) else np.zeros(0, bool)
        if vw.sum() >= 2:
            tv, vv = v.t_s[vw], v.v[vw]
        elif len(tw) >= 2:
            dt = np.diff(tw)
            ok = dt > 1e-6
            tv = (tw[1:] + tw[:-1])[ok] / 2
            vv = (np.diff(p, axis=0)[ok] / dt[ok, None])
        else:
            tv, vv = np.zeros(0), np.zeros((0, 3))
        if len(tv):
            row["max_speed_mps"] = _r(float(np.linalg.norm(vv, axis=1).max()))
            # per axis, as the planner bounds them (issue 10: at most 1.05 × each bound)
            row["max_speed_xy_mps"] = _r(float(np.linalg.norm(vv[:, :2], axis=1).max()))
            row["max_climb_mps"] = _r(max(float(vv[:, 2].max()), 0.0))
            row["max_descent_mps"] = _r(max(float(-vv[:, 2].min()), 0.0))
            dt = np.diff(tv)
            ok = dt > 1e-3
            if ok.any():
                acc = np.linalg.norm(np.diff(vv, axis=0)[ok], axis=1) / dt[ok]
                row["max_accel_mps2"] = _r(float(acc.max()))
            else:
                row["max_accel_mps2"] = None
        else:
            row["max_speed_mps"] = row["max_accel_mps2"] = None
            row["max_speed_xy_mps"] = row["max_climb_mps"] = row["max_descent_mps"] = None
        out.append(row)
    return out


def _formation(run: RunData, sep_series: dict[str, Any], t_start: float, t_end: float,
               lost: set[int] = frozenset()) -> tuple[dict[str, Any], dict[str, Any]]:
    """Distance of each vehicle to its slot over the window; the final figures leave out the
    ``lost`` vehicles."""
    if run.goals_enu_m is None:
        return {"available": False}, {}
    grid, pos = sep_series["t_s"], sep_series["pos_enu_m"]
    w = (grid >= t_start) & (grid <= t_end)
    err = np.linalg.norm(pos[w] - run.goals_enu_m[None, :, :], axis=2)  # (T, N), NaN = no data
    valid = ~np.isnan(err)
    cnt = valid.sum(axis=1)
    has = cnt > 0
    rms = np.full(len(err), np.nan)
    mx = np.full(len(err), np.nan)
    rms[has] = np.sqrt(np.nansum(err[has] ** 2, axis=1) / cnt[has])
    mx[has] = np.nanmax(err[has], axis=1)
    finals = [None if i in lost else _final_pose(run.pose[i], t_end) for i in run.vehicle_ids]
    have = [f is not None for f in finals]
    if not any(have):
        return {"available": False}, {}
    fe = np.linalg.norm(np.array([f for f in finals if f is not None])
                        - run.goals_enu_m[np.array(have)], axis=1)
    summ = {"available": True,
            "final_rms_m": _r(float(np.sqrt(np.mean(fe ** 2))), 4),
            "final_max_m": _r(float(fe.max()), 4),
            "rms_peak_m": _r(float(np.nanmax(rms))) if has.any() else None,
            "max_peak_m": _r(float(np.nanmax(mx))) if has.any() else None}
    return summ, {"t_s": grid[w], "rms_m": rms, "max_m": mx}


def _solver(run: RunData, cfg: AnalysisConfig) -> dict[str, Any]:
    late_ms = cfg.late_ms if cfg.late_ms is not None else run.h_s * 1000.0 / 2
    all_solve = np.concatenate([d["solve_ms"] for d in run.dmpc.values()] or [np.zeros(0)])
    fin = all_solve[np.isfinite(all_solve)]
    edges = np.linspace(0.0, float(fin.max()) * 1.0001 if len(fin) else 1.0, 21)
    per: dict[str, Any] = {}
    tot_steps = tot_late = tot_fb = 0
    statuses: dict[str, int] = {}
    iters_all = []
    for i, d in run.dmpc.items():
        n = len(d["t_s"])
        if n == 0:
            continue
        lat = d["lateness_ms"]
        flags = d["late_flag"]
        late = np.array([bool(f) if f is not None else (bool(x > late_ms) if math.isfinite(x)
                                                         else False)
                         for f, x in zip(flags, lat)])
        fb = sum(1 for s in d["status"] if s != "solved")
        for s in d["status"]:
            statuses[s] = statuses.get(s, 0) + 1
        # periods that passed with no step at all (the agent stalled) count as late steps
        missed_col = d.get("missed_steps")
        missed = int(np.nansum(missed_col)) if missed_col is not None and len(missed_col) else 0
        tot_steps += n + missed
        tot_late += int(late.sum()) + missed
        tot_fb += fb
        iters_all.append(d["iterations"])
        s = d["solve_ms"]
        hist, _ = np.histogram(s[np.isfinite(s)], bins=edges)
        per[str(i)] = {"steps": n, "missed_steps": missed, "solve_ms_p50": _r(_pct(s, 50)), "solve_ms_p99": _r(_pct(s, 99)),
                       "solve_ms_max": _r(_pct(s, 100)), "fallback_steps": fb,
                       "late_steps": int(late.sum()) + missed,
                       "iterations_mean": _r(float(np.nanmean(d["iterations"])))
                       if np.isfinite(d["iterations"]).any() else None,
                       "histogram_counts": hist.tolist()}
    it = np.concatenate(iters_all) if iters_all else np.zeros(0)
    build = np.concatenate([d["build_ms"] for d in run.dmpc.values()] or [np.zeros(0)])
    total = all_solve + np.where(np.isfinite(build), build, 0.0) if len(build) == len(all_solve) \
        else all_solve
    lat_all = np.concatenate([d["lateness_ms"] for d in run.dmpc.values()] or [np.zeros(0)])
    return {
        "steps": tot_steps, "late_threshold_ms": late_ms,
        "solve_ms_p50": _r(_pct(all_solve, 50)), "solve_ms_p90": _r(_pct(all_solve, 90)),
        "solve_ms_p99": _r(_pct(all_solve, 99)), "solve_ms_max": _r(_pct(all_solve, 100)),
        "build_ms_p50": _r(_pct(build, 50)), "build_ms_p99": _r(_pct(build, 99)),
        "step_ms_p50": _r(_pct(total, 50)), "step_ms_p99": _r(_pct(total, 99)),
        "lateness_ms_p99": _r(_pct(lat_all, 99)),
        "iterations_mean": _r(float(np.nanmean(it))) if np.isfinite(it).any() else None,
        "iterations_max": int(np.nanmax(it)) if np.isfinite(it).any() else None,
        "fallback_steps": tot_fb, "late_steps": tot_late,
        "late_fraction": _r(tot_late / tot_steps, 5) if tot_steps else None,
        "status_counts": statuses, "histogram_edges_ms": [_r(e, 4) for e in edges],
        "per_vehicle": per,
    }


def _exchange(run: RunData) -> dict[str, Any]:
    """UDP counters are cumulative per agent: the last report of each agent counts. Ages come
    per link (``age_ms: {peer: [ms, ...]}``) or as per-agent summaries (``age_s_mean``,
    ``age_s_p95``, ``age_s_max``); losses injected by a lossy test transport
    (``injected: {"lost": n, ...}``) count as dropped with reason ``injected-lost``."""
    received = dropped = 0
    reasons: dict[str, int] = {}
    injected: dict[str, int] = {}
    per: dict[str, Any] = {}
    links: dict[str, list[float]] = {}
    agent_p95: list[float] = []
    agent_max: list[float] = []
    for i, msgs in run.udp.items():
        if not msgs:
            continue
        last = max(msgs, key=lambda m: m.get("t_s", 0))  # counters are cumulative
        rec = int(last.get("received") or 0)
        drops = {str(k): int(v) for k, v in (last.get("dropped") or {}).items()
                 if isinstance(v, (int, float))}
        dtot = int(last.get("dropped_total") or sum(drops.values()))
        inj = last.get("injected")
        if isinstance(inj, dict):
            for k, v in inj.items():
                if isinstance(v, (int, float)):
                    injected[str(k)] = injected.get(str(k), 0) + int(v)
            lost = int(inj.get("lost") or 0)
            if lost:
                drops["injected-lost"] = lost
                dtot += lost
        received += rec
        dropped += dtot
        for k, v in drops.items():
            reasons[k] = reasons.get(k, 0) + v
        row: dict[str, Any] = {"received": rec, "dropped": dtot,
                               "dropped_by_reason": {k: v for k, v in drops.items() if v}}
        for key in ("age_s_mean", "age_s_p95", "age_s_max"):
            v = last.get(key)
            if isinstance(v, (int, float)) and math.isfinite(v):
                row[key.replace("_s_", "_ms_")] = _r(1e3 * v)
        if "age_ms_p95" in row:
            agent_p95.append(row["age_ms_p95"])
        if "age_ms_max" in row:
            agent_max.append(row["age_ms_max"])
        per[str(i)] = row
        for m in msgs:
            ages_by_peer = m.get("age_ms")
            if not isinstance(ages_by_peer, dict):
                continue
            for peer, ages in ages_by_peer.items():
                lst = links.setdefault(f"{peer}->{i}", [])
                if isinstance(ages, list):
                    lst.extend(ages)
                else:
                    lst.append(ages)
    arrays = {k: _floats(v) for k, v in links.items()}
    all_ages = np.concatenate(list(arrays.values())) if arrays else np.zeros(0)
    link_stats = {}
    for k in sorted(arrays, key=lambda k: tuple(int(x) for x in k.split("->")
                                               if x.lstrip("-").isdigit())):
        a = arrays[k]
        p50, p95, pmax = np.percentile(a, [50, 95, 100]) if len(a) else (None,) * 3
        link_stats[k] = {"n": len(a), "p50_ms": _r(p50), "p95_ms": _r(p95), "max_ms": _r(pmax)}
    out = {"available": bool(per), "received_datagrams": received, "dropped_datagrams": dropped,
           "dropped_by_reason": {k: v for k, v in reasons.items() if v}, "injected": injected,
           "per_vehicle": per, "links": link_stats}
    if len(all_ages):
        out.update(age_source="per-link samples", age_ms_p50=_r(_pct(all_ages, 50)),
                   age_ms_p95=_r(_pct(all_ages, 95)), age_ms_p99=_r(_pct(all_ages, 99)),
                   age_ms_max=_r(_pct(all_ages, 100)))
    else:
        # only per-agent summaries: report the worst agent's figures (no fleet percentile)
        out.update(age_source="per-agent summaries" if agent_p95 else None, age_ms_p50=None,
                   age_ms_p95=max(agent_p95) if agent_p95 else None, age_ms_p99=None,
                   age_ms_max=max(agent_max) if agent_max else None)
    return out


_A_KEYS = ("method", "assignment", "d_sum_m", "t_max_s", "crossings", "cost", "min_sync_sep_m",
           "solve_ms")


def _assignment(run: RunData, cfg: AnalysisConfig) -> dict[str, Any]:
    a = run.assignment
    if not a:
        return {"available": False}
    out: dict[str, Any] = {"available": True, "t_s": _r(run.assignment_t_s),
                           "logged": {k: a.get(k) for k in _A_KEYS if k in a}, "baselines": {}}
    start, goal = a.get("start_enu_m"), a.get("goal_enu_m")
    if not cfg.baselines:
        out["baselines_note"] = "not computed (--no-baselines)"
        return out
    if start is None or goal is None:
        out["baselines_note"] = "no start/goal positions in the log"
        return out
    try:
        from core import assign as core_assign
    except ImportError as exc:  # the assignment module is optional for the analysis
        out["baselines_note"] = f"core.assign unavailable ({exc})"
        return out
    start_a, goal_a = np.asarray(start, float), np.asarray(goal, float)
    perm = a.get("assignment")
    if hasattr(core_assign, "cost_model") and perm and len(perm) == len(start_a):
        try:  # the logged mapping scored on the same cost model as the baselines
            model = core_assign.cost_model(start_a, goal_a)
            d_sum, t_max, cross, cost = model.evaluate(np.asarray(perm, np.int64)[None, :])
            out["logged_rescored"] = {"assignment": list(perm), "d_sum_m": float(d_sum[0]),
                                      "t_max_s": float(t_max[0]), "crossings": int(cross[0]),
                                      "cost": float(cost[0])}
        except Exception as exc:  # report, do not fail the whole analysis
            out["logged_rescored"] = {"error": str(exc)}
    for method in ("hungarian", "capt", "bottleneck"):
        if method not in getattr(core_assign, "METHODS", (method,)):
            continue
        try:
            r = core_assign.assign(start_a, goal_a, method=method)
        except Exception as exc:  # report, do not fail the whole analysis
            out["baselines"][method] = {"error": str(exc)}
            continue
        d = r.to_dict() if hasattr(r, "to_dict") else dict(r.__dict__)
        out["baselines"][method] = {k: d.get(k) for k in _A_KEYS if k in d}
    return out


def analyze(run: RunData, cfg: AnalysisConfig | None = None) -> Analysis:
    """All metrics of issue 6 for one run."""
    cfg = cfg or AnalysisConfig()
    r_min = cfg.r_min_m if cfg.r_min_m is not None else run.r_min_m
    c = cfg.scale_z_c if cfg.scale_z_c is not None else run.scale_z_c
    t_start, t_end = _transform_window(run)
    sep, sep_series = _separation(run, cfg, r_min, c)
    tol_m = (cfg.arrive_tol_m if cfg.arrive_tol_m is not None else
             run.arrive_tol_m if run.arrive_tol_m is not None else DEFAULT_ARRIVE_TOL_M)
    vehicles = _vehicles(run, tol_m, t_start, t_end)
    solver = _solver(run, cfg)
    exchange = _exchange(run)
    assignment = _assignment(run, cfg)
    # a vehicle whose poses stop well before the others' (within the transform) was lost: its
    # final error and arrival are reported per vehicle but left out of the fleet figures
    lasts = [v["last_pose_s"] for v in vehicles if v.get("last_pose_s") is not None]
    horizon = min(max(lasts), t_end) if lasts else 0.0
    # ... and so was one the run itself declared lost (its poses may go on: a frozen agent that
    # came back holds where it is)
    declared = {int(m.group(1)) for e in run.events
                if (m := _LOST_EVENT.match(str(e.get("message", "")))) is not None}
    for v in vehicles:
        v["lost"] = bool(v.get("last_pose_s") is None or v["last_pose_s"] < horizon - cfg.lost_gap_s
                         or v["id"] in declared)
    lost = [v["id"] for v in vehicles if v["lost"]]
    formation, form_series = _formation(run, sep_series, t_start, t_end, set(lost))
    alive = [v for v in vehicles if not v["lost"]]
    final_errs = [v["final_error_m"] for v in alive if v.get("final_error_m") is not None]
    arrivals = [v.get("arrival_time_s") for v in alive]
    have_goal = [v for v in alive if v.get("goal_enu_m") is not None]
    arrival = (None if not have_goal or any(v.get("arrival_time_s") is None for v in have_goal)
               else max(v["arrival_time_s"] for v in have_goal))
    legs = _leg_figures(run, sep_series, r_min, set(lost), tol_m)
    log = run.log
    n_warn = sum(1 for e in run.events if int(e.get("level", 0)) >= 3)
    summary: dict[str, Any] = {
        "format": ANALYSIS_FORMAT,
        "min_separation_m": sep["min_separation_m"],
        "min_pair": sep["min_pair"],
        "min_time_s": sep["min_time_s"],
        "min_separation_ellipsoid_m": sep["min_separation_ellipsoid_m"],
        "time_below_r_min_s": sep["time_below_r_min_s"],
        "near_misses": sep["near_misses"],
        "unobserved": sep["unobserved"],
        "max_final_error_m": max(final_errs) if final_errs else None,
        "arrival_time_s": arrival,
        "arrived": sum(1 for a in arrivals if a is not None),
        "lost_vehicles": lost,
        "formation_error_final_rms_m": formation.get("final_rms_m"),
        "solve_ms_p50": solver["solve_ms_p50"],
        "solve_ms_p99": solver["solve_ms_p99"],
        "late_steps": solver["late_steps"],
        "late_fraction": solver["late_fraction"],
        "fallback_steps": solver["fallback_steps"],
        "dropped_datagrams": exchange["dropped_datagrams"],
        "received_datagrams": exchange["received_datagrams"],
        "log": {"path": str(run.path), "complete": log.complete,
                "recovery_note": log.recovery_note() or None,
                "messages": log.message_count, "chunks": log.chunks,
                "duration_s": _r(log.duration_s), "n_vehicles": len(run.vehicle_ids),
                "vehicle_ids": run.vehicle_ids, "transform_start_s": _r(t_start),
                "transform_end_s": _r(t_end) if math.isfinite(t_end) else None,
                "mission": run.metadata.get("mission"), "backend": run.metadata.get("backend")},
        "config": {"r_min_m": r_min, "scale_z_c": c, "norm_n": run.norm_n, "h_s": run.h_s,
                   "dt_s": sep["grid_dt_s"], "arrive_tol_m": tol_m,
                   "near_miss_factor": cfg.near_miss_factor},
        "separation": sep,
        "speed": _speed_summary(run, vehicles),
        "vehicles": vehicles,
        "formation": formation,
        "solver": solver,
        "exchange": exchange,
        "assignment": assignment,
        "legs": legs,
        "events": {"count": len(run.events), "warnings_or_worse": n_warn,
                   "messages": [{"t_s": _r(e["t_s"]), "level": e["level"],
                                 "message": e["message"]} for e in run.events[:200]]},
    }
    if cfg.truth_dir is not None:
        from gcs.analysis.truth import truth_summary

        cfg_md = run.metadata.get("config")
        clock = cfg_md.get("clock") if isinstance(cfg_md, dict) else None
        epoch = _num(clock.get("epoch_wall_s")) if isinstance(clock, dict) else math.nan
        speedup = _num(clock.get("speedup")) if isinstance(clock, dict) else math.nan
        of_wall = ((lambda w: (w - epoch) * speedup - run.t0_ns / 1e9)
                   if math.isfinite(epoch) and math.isfinite(speedup) else None)
        summary["truth"] = truth_summary(
            cfg.truth_dir, _fleet_origin(run),
            {i: (run.pose[i].t_s, run.pose[i].v) for i in run.vehicle_ids if len(run.pose[i])},
            SafetyConfig(r_min, c), _first_instance(run),
            prediction_error=lambda vid, t, p: prediction_errors(run.prediction.get(vid, (np.zeros(0),) * 3), t, p,
                                                               t_start, t_end),
            record_s_of_wall=of_wall)
    summary["checks"] = checks(summary, cfg)
    summary["ok"] = all(c["ok"] for c in summary["checks"].values())
    series = {"separation": sep_series, "formation": form_series, "t_start_s": t_start,
              "t_end_s": t_end,
              "r_min_m": r_min}
    return Analysis(summary=summary, series=series, run=run)


#: the per-vehicle speed figures and the logged DMPC bound each is held against
_SPEED_AXES = (("xy", "max_speed_xy_mps", "vel_max_xy_mps"), ("up", "max_climb_mps", "vel_max_up_mps"),
               ("down", "max_descent_mps", "vel_max_down_mps"))


def _speed_summary(run: RunData, vehicles: list[dict[str, Any]]) -> dict[str, Any]:
    """The fleet's fastest horizontal speed, climb and descent over the transform [m/s, ENU],
    each with the planner's bound from the logged DMPC config and their ratio (None where the
    log has no such figure or bound)."""
    cfg = run.metadata.get("config")
    dmpc = cfg.get("dmpc") if isinstance(cfg, dict) else None
    out: dict[str, Any] = {}
    for axis, key, bound_key in _SPEED_AXES:
        vals = [(v[key], v["id"]) for v in vehicles if v.get(key) is not None]
        top, who = max(vals) if vals else (None, None)
        bound = _num(dmpc.get(bound_key)) if isinstance(dmpc, dict) else math.nan
        bound_v = bound if math.isfinite(bound) and bound > 0 else None
        out[axis] = {"max_mps": top, "vehicle": who, "bound_mps": bound_v,
                     "ratio": _r(top / bound_v, 3) if top is not None and bound_v is not None else None}
    return out


def _logged_floor_z_m(run: RunData) -> float | None:
    """The live planner's floor [m, fleet ENU z] from the run's logged DMPC config, else None."""
    cfg = run.metadata.get("config")
    dmpc = cfg.get("dmpc") if isinstance(cfg, dict) else None
    lo = dmpc.get("workspace_min_enu_m") if isinstance(dmpc, dict) else None
    try:
        return float(lo[2])
    except (TypeError, IndexError, ValueError):
        return None


def _logged_transform(run: RunData) -> dict[str, Any]:
    """The run's logged transform config (the orchestrator writes it for transforms and
    missions alike); empty if not logged."""
    cfg = run.metadata.get("config")
    part = cfg.get("transform") if isinstance(cfg, dict) else None
    return part if isinstance(part, dict) else {}


def _fleet_origin(run: RunData) -> GeoPoint:
    """The fleet frame's origin the run flew in (its logged config); InputError if not logged."""
    o = _logged_transform(run).get("origin")
    if not (isinstance(o, (list, tuple)) and len(o) == 3):
        raise InputError(f"{run.path}: the log names no fleet origin (config.transform.origin), so --truth "
                         "cannot place the vehicles' own positions")
    return GeoPoint(*(float(x) for x in o))


def _first_instance(run: RunData) -> int:
    """The simulator instance of vehicle 0 in the run's logged config (0 if not logged)."""
    try:
        return int(_logged_transform(run).get("first_instance") or 0)
    except (TypeError, ValueError):
        return 0


def _leg_figures(run: RunData, sep_series: dict[str, Any], r_min: float, lost: set[int],
                 tol_m: float) -> list[dict[str, Any]]:
    """Per mission leg: its window, the minimum separation in both metrics inside it, the lowest
    height any vehicle came to in it (fleet ENU z [m]; beside the planner's floor, when logged:
    separation alone does not see a vehicle that dodges towards the ground), when every vehicle
    had arrived, and the final error at its end (``lost`` vehicles left out)."""
    out = []
    grid = sep_series.get("t_s")
    floor_z = _logged_floor_z_m(run)
    for k, leg in enumerate(run.legs):
        t0 = leg["t_start_s"]
        t1 = leg["t_end_s"] if leg["t_end_s"] is not None else (
            run.legs[k + 1]["t_start_s"] if k + 1 < len(run.legs) else math.inf)
        row: dict[str, Any] = {"index": leg["index"], "name": leg["name"], "fixed": leg["fixed"],
                               "t_start_s": _r(t0), "t_end_s": _r(t1) if math.isfinite(t1) else None,
                               "completed": leg["t_end_s"] is not None}
        if grid is not None and "dist_m" in sep_series:
            w = (grid >= t0) & (grid <= t1)
            for key, name in (("dist_m", "min_separation_m"), ("dist_ellipsoid_m", "min_separation_ellipsoid_m")):
                d = sep_series[key][w]
                row[name] = None if d.size == 0 or np.all(np.isnan(d)) else _r(float(np.nanmin(d)), 4)
            row["collision_free"] = (None if row["min_separation_m"] is None else
                                     bool(row["min_separation_m"] >= r_min and row["min_separation_ellipsoid_m"] >= r_min))
        low: tuple[float, int] | None = None
        for i in run.vehicle_ids:
            tr = run.pose[i]
            w = (tr.t_s >= t0) & (tr.t_s <= t1) if len(tr) else None
            if w is not None and w.any():
                z = float(tr.v[w][:, 2].min())
                if low is None or z < low[0]:
                    low = (z, i)
        row["min_z_enu_m"] = None if low is None else _r(low[0], 3)
        row["min_z_vehicle"] = None if low is None else low[1]
        row["floor_z_enu_m"] = floor_z
        goals = leg["goals_enu_m"]
        if goals is not None:
            errs, arrivals = [], []
            for j, i in enumerate(run.vehicle_ids):
                tr = run.pose[i]
                if i in lost or len(tr) == 0:
                    continue
                fin = _final_pose(tr, t1)
                if fin is not None:
                    errs.append(float(np.linalg.norm(fin - goals[j])))
                w = (tr.t_s >= t0) & (tr.t_s <= t1)
                arrivals.append(_arrival_s(tr.t_s[w], np.linalg.norm(tr.v[w] - goals[j], axis=1), tol_m, t0))
            row["max_final_error_m"] = _r(max(errs), 4) if errs else None
            row["arrival_time_s"] = (None if not arrivals or any(a is None for a in arrivals)
                                     else _r(max(arrivals)))
        out.append(row)
    return out


def checks(summary: dict[str, Any], cfg: AnalysisConfig) -> dict[str, dict[str, Any]]:
    """The run's targets (issue 5) as ``{name: {"ok", "value", "limit"}}``: no pair closer than
    r_min in either metric (Euclidean and the planner's ellipsoid), every vehicle within ``max_final_error_m`` of its slot, all arrived,
    none lost, at most ``max_late_fraction`` of DMPC steps late. A check without data is
    ``ok: None`` (not failed)."""
    r_min = summary["config"]["r_min_m"]

    def chk(value: Any, ok: bool | None, limit: Any) -> dict[str, Any]:
        return {"ok": ok, "value": value, "limit": limit}

    sep = summary["min_separation_m"]
    sep_e = summary["min_separation_ellipsoid_m"]
    fe = summary["max_final_error_m"]
    late = summary["late_fraction"]
    n = summary["log"]["n_vehicles"]
    lost = summary["lost_vehicles"]
    have_goals = summary["formation"].get("available", False)
    out = {
        # both metrics (core.separation); with two or more vehicles, no data is no pass
        "separation": chk({"euclidean_m": sep, "ellipsoid_m": sep_e},
                          (n < 2) if sep is None or sep_e is None else verdict_from_minima(
                              SafetyConfig(r_min, summary["config"]["scale_z_c"]), sep, sep_e, samples=1,
                              vehicles=n).collision_free,
                          f">= {r_min:g} m in both metrics"),
        "final_error": chk(fe, None if fe is None else fe <= cfg.max_final_error_m,
                           f"<= {cfg.max_final_error_m:g} m"),
        "arrived": chk(f"{summary['arrived']}/{n - len(lost)}",
                       None if not have_goals else summary["arrival_time_s"] is not None,
                       "all"),
        "lost": chk(lost, not lost, "none"),
        "late_steps": chk(late, None if late is None else late <= cfg.max_late_fraction,
                          f"<= {100 * cfg.max_late_fraction:g} %"),
    }
    truth = summary.get("truth")
    if truth is not None:  # the vehicles' own trajectories (--truth), both metrics
        out["truth_separation"] = chk({"euclidean_m": truth["min_separation_m"],
                                       "ellipsoid_m": truth["min_separation_ellipsoid_m"]},
                                      bool(truth["collision_free"]), f">= {r_min:g} m in both metrics")
    return out


def analyze_file(path: str | Path, cfg: AnalysisConfig | None = None) -> Analysis:
    """``load_run`` + ``analyze``."""
    return analyze(load_run(path), cfg)
