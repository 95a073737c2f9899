"""Run log: one MCAP file per run (JSON messages, JSON-schema schemas), opens in Foxglove.

Usage (``gcs plan --log``, ``gcs transform``)::

    from gcs.runlog.writer import RunLogger, default_log_path

    with RunLogger(default_log_path("transform"), {
        "mission": {"start": "M", "goal": "A", "n": 13},
        "config": {"dmpc": dataclasses.asdict(dmpc_cfg), "fleet": {...}},   # any JSON-able dict
        "backend": {"name": "builtin", "speedup": 1},
        # "versions" is filled in automatically (python, numpy, piqp, mavsdk, mcap, gcs)
    }) as log:
        log.log_phase("takeoff", t_ns)       # event "phase takeoff" (foxglove.Log on /fleet/events)
        log.log_event("warning", "vehicle 3 lost", t_ns)
        log.log_assignment(t_ns, result, start_enu_m=start, goal_enu_m=goal)  # result: AssignmentResult or dict
        # every telemetry sample of vehicle i (t_ns = the vehicle's telemetry time [ns]):
        log.log_pose(i, t_ns, pos_enu_m)                      # foxglove.PoseInFrame, frame "fleet_enu"
        log.log_location(i, t_ns, lat_deg, lon_deg, alt_m)    # foxglove.LocationFix
        log.log_state(i, t_ns, vel_enu_mps, mode="GUIDED", armed=True)
        # every control tick:
        log.log_setpoint(i, t_ns, pos_enu_m, vel_enu_mps)
        log.log_dmpc_step(i, t_ns, step)                      # core.dmpc.MpcStep or its to_dict()
        log.log_prediction(i, t_ns, t0_s, h_s, pred_pos_enu_m)
        log.log_udp_stats(i, t_ns, received=..., dropped={"stale": 2}, age_ms={peer: [ms, ...]})
        log.log_scene(t_ns, {i: pos}, r_min_m, pred_pos_enu_m={i: (K,3)})   # e.g. at 2 Hz
        log.log_tf(t_ns, {i: pos})
        log.log_phase("transform", t_ns)     # the analysis window runs from here to the next
        log.log_phase("landing", t_ns)       #   phase event: arrival / final error are measured in it
        log.add_metadata("summary", {...})   # e.g. the run's own closing figures
    # close() (or leaving the with-block) writes the summary and footer.

    # the same messages, live: RunLogger(path, meta, sink=LiveView.start(8765))  (gcs.runlog.live)

Guarantees:

* Chunked (small chunks, lz4) and flushed to the OS every ``flush_interval_s`` (0.5 s) or
  ``flush_every`` messages, so a killed writer leaves a file readable up to the last flush
  (``gcs log recover`` makes it whole). ``close()`` is idempotent and installs nothing global:
  the caller's Ctrl-C/SIGTERM handler just calls it. After close, log calls are ignored.
* Thread-safe: one internal (re-entrant) lock; call it from one or several threads of one
  process. Not for several processes (agents send their results to the orchestrator, which
  logs). Prefer calling ``close()`` from normal code (e.g. an asyncio signal callback or a
  ``finally``) rather than from inside a raw signal handler.
* Message ``log_time`` = the ``t_ns`` passed in (vehicle telemetry time, ns); Foxglove
  ``timestamp`` fields carry the same time as ``{sec, nsec}``.
* Cheap: one ``json.dumps`` + one buffered append per message (~15–40 µs; a 13-vehicle
  fleet at ~50 messages/s per vehicle costs ~2 % of a core).
* NaN/inf (not JSON) are written as null; numpy arrays/scalars, tuples and dataclasses are
  converted.
* A :class:`LogSink` (``sink=``, e.g. the live view) gets every channel and message the file
  gets, as the same bytes. A failing sink never stops the log: its errors are counted
  (``sink_errors``) and the first is reported once (``on_sink_error``).

Topic names (``TOPIC_*``) are a stable contract: :mod:`gcs.analysis.analyze` reads them.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import orjson

from core.errors import LogError
from gcs.runlog import schemas

_log = logging.getLogger(__name__)
# --- topics (stable: the analysis reads these) ---------------------------------------------
TOPIC_POSE = "/vehicle/{i}/pose"  #: foxglove.PoseInFrame, fleet ENU [m]
TOPIC_GPS = "/vehicle/{i}/gps"  #: foxglove.LocationFix
TOPIC_STATE = "/vehicle/{i}/state"  #: gcs.VehicleState
TOPIC_SETPOINT = "/vehicle/{i}/setpoint"  #: gcs.Setpoint
TOPIC_DMPC = "/vehicle/{i}/dmpc"  #: gcs.DmpcStep
TOPIC_PREDICTION = "/vehicle/{i}/prediction"  #: gcs.Prediction
TOPIC_UDP = "/vehicle/{i}/udp"  #: gcs.UdpStats
TOPIC_ASSIGNMENT = "/fleet/assignment"  #: gcs.Assignment
TOPIC_GOALS = "/fleet/goals"  #: gcs.Goals
TOPIC_EVENTS = "/fleet/events"  #: foxglove.Log
TOPIC_TF = "/tf"  #: foxglove.FrameTransforms
TOPIC_SCENE = "/fleet/scene"  #: foxglove.SceneUpdate
TOPIC_LEG = "/mission/leg"  #: gcs.Leg

#: per-vehicle topic template -> schema name
VEHICLE_TOPICS: dict[str, str] = {
    TOPIC_POSE: "foxglove.PoseInFrame",
    TOPIC_GPS: "foxglove.LocationFix",
    TOPIC_STATE: "gcs.VehicleState",
    TOPIC_SETPOINT: "gcs.Setpoint",
    TOPIC_DMPC: "gcs.DmpcStep",
    TOPIC_PREDICTION: "gcs.Prediction",
    TOPIC_UDP: "gcs.UdpStats",
}
#: fleet topic -> schema name
FLEET_TOPICS: dict[str, str] = {
    TOPIC_ASSIGNMENT: "gcs.Assignment",
    TOPIC_GOALS: "gcs.Goals",
    TOPIC_EVENTS: "foxglove.Log",
    TOPIC_TF: "foxglove.FrameTransforms",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_LEG: "gcs.Leg",
}

#: events ``"phase <name>"`` mark the run's phases; the analysis takes the transform window
#: from ``phase transform`` to the next phase event (e.g. ``phase landing``)
PHASE_PREFIX = "phase "
FLEET_FRAME = "fleet_enu"  #: frame_id of every position (x east, y north, z up, metres)
#: name of the MCAP metadata record that marks a log of this tool
FORMAT_METADATA = "formation-gcs"
FORMAT_VERSION = "1"
#: metadata key holding the whole record as one JSON document (the other keys are flattened
#: ``a.b.c`` strings for display in Foxglove)
JSON_KEY = "_json"

_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fatal": 5}


def vehicle_topic(template: str, vehicle_id: int) -> str:
    """``vehicle_topic(TOPIC_POSE, 3) == "/vehicle/3/pose"``."""
    return template.format(i=int(vehicle_id))


def default_log_path(kind: str = "run", directory: str | os.PathLike = "logs") -> Path:
    """``logs/<kind>-YYYYmmdd-HHMMSS.mcap`` (UTC), with ``-2``, ``-3`` ... if it exists."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path(directory) / f"{kind}-{stamp}"
    path, k = base.with_suffix(".mcap"), 2
    while path.exists():
        path, k = Path(f"{base}-{k}.mcap"), k + 1
    return path


def collect_versions() -> dict[str, str]:
    """Versions of Python and the packages a run depends on (missing ones omitted)."""
    import platform
    from importlib import metadata as md

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("formation-gcs", "numpy", "scipy", "piqp", "mavsdk", "pymavlink", "mcap"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def stamp(t_ns: int) -> dict[str, int]:
    """Foxglove ``time`` from nanoseconds (clamped at 0: Foxglove times are unsigned)."""
    t = max(int(t_ns), 0)
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


def _xyz(v: Any) -> dict[str, float]:
    x, y, z = (float(c) for c in v)
    return {"x": x, "y": y, "z": z}


_IDENTITY_Q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _quat(q: Any) -> dict[str, float]:
    """Quaternion (x, y, z, w) → dict; None → identity."""
    if q is None:
        return _IDENTITY_Q
    x, y, z, w = (float(c) for c in q)
    return {"x": x, "y": y, "z": z, "w": w}


def _vec(v: Any) -> list[float]:
    return [float(c) for c in v]


def _jsonable(o: Any) -> Any:
    """``json.dumps`` default: numpy, dataclasses, tuples-of-numpy, non-finite floats."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return _as_dict(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _as_dict(obj: Any) -> dict[str, Any]:
    """A result object as a dict: its ``to_dict()``, a dataclass's fields, or a Mapping."""
    if isinstance(obj, Mapping):
        return dict(obj)
    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict):
        return dict(to_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    raise TypeError(f"cannot log a {type(obj).__name__} (need a dict, to_dict() or dataclass)")


def _flatten(prefix: str, value: Any, out: dict[str, str]) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(value, str):
        out[prefix or "value"] = value
    else:
        out[prefix or "value"] = json.dumps(value, default=_jsonable)


def metadata_record(value: Any) -> dict[str, str]:
    """The MCAP metadata map (str → str) for one metadata entry: flattened keys for display
    plus the whole value as JSON under :data:`JSON_KEY` (what readers use)."""
    out: dict[str, str] = {}
    _flatten("", value, out)
    out[JSON_KEY] = json.dumps(value, default=_jsonable, allow_nan=True)
    return out


def _dumps(msg: Any) -> bytes:
    """Compact JSON (orjson); NaN/inf (not JSON) become null rather than failing a live run."""
    return orjson.dumps(msg, default=_jsonable, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS)


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_finite(v) for v in o]
    return o


class LogSink(Protocol):
    """A second destination for what a :class:`RunLogger` writes (the live view,
    :class:`gcs.runlog.live.LiveView`). Called under the logger's lock in log order, from the
    logging thread: it must return at once and never block."""

    def on_channel(self, topic: str, schema_name: str, schema_json: bytes) -> None:
        """A new topic: its schema's name and JSON schema (the MCAP's ``jsonschema`` bytes);
        its messages are JSON."""

    def on_message(self, topic: str, data: bytes, t_ns: int) -> None:
        """One message: the JSON bytes written to the file, at log time ``t_ns`` [ns, mission
        clock]."""


class RunLogger:
    """Writes one run's MCAP log. See the module docstring for the API and guarantees.

    Parameters
    ----------
    path
        Output file (parent directories are created; an existing file is replaced).
    metadata
        ``{record_name: JSON-able value}``; conventional names: ``mission``, ``config``
        (full configuration, incl. ``dmpc`` with ``r_min_m``), ``versions`` (added if absent),
        ``backend``. Written at the start so a truncated file keeps it; more with
        :meth:`add_metadata`.
    flush_interval_s, flush_every
        Flush (finish the chunk and hand it to the OS) after this many seconds of wall time or
        messages, whichever comes first.
    chunk_size
        Target uncompressed chunk size [bytes].
    sink
        Also hands every channel and message to this :class:`LogSink` (e.g. the live view).
    on_sink_error
        Called once, with one line, at the sink's first failure (default: ``logging`` warning);
        later failures are only counted in ``sink_errors``.
    """

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, Any] | None = None, *,
                 flush_interval_s: float = 0.5, flush_every: int = 2000,
                 chunk_size: int = 256 * 1024, compression: str = "lz4",
                 profile: str = "", sink: LogSink | None = None,
                 on_sink_error: Callable[[str], None] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise LogError(f"cannot create log {self.path}: {exc.strerror or exc}") from None
        comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD,
                "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise LogError(f"unknown compression {compression!r} (lz4, zstd, none)")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._lock = threading.RLock()  # re-entrant: close() from a signal handler must not deadlock
        self._schema_ids: dict[str, int] = {}
        self._schema_data: dict[str, bytes] = {}
        self._channel_ids: dict[str, int] = {}
        self._sink = sink
        self._on_sink_error = on_sink_error
        self.sink_errors = 0  #: calls of the sink that raised (the log went on)
        self._flush_interval_s = float(flush_interval_s)
        self._flush_every = int(flush_every)
        self._since_flush = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self.message_count = 0
        import gcs

        self._writer.start(profile=profile, library=f"formation-gcs/{gcs.__version__}")
        meta = dict(metadata or {})
        meta.setdefault("versions", collect_versions())
        self._writer.add_metadata(FORMAT_METADATA, {
            "format_version": FORMAT_VERSION, "tool": f"formation-gcs {gcs.__version__}",
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "frame_id": FLEET_FRAME})
        for name, value in meta.items():
            self._writer.add_metadata(str(name), metadata_record(value))
        self._writer.flush()

    # --- plumbing ---------------------------------------------------------------------------

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _channel(self, topic: str, schema_name: str) -> int:
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = self._schema_ids.get(schema_name)
            if sid is None:
                schema = schemas.SCHEMAS.get(schema_name, {"type": "object"})
                data = json.dumps(schema, separators=(",", ":")).encode()
                sid = self._writer.register_schema(name=schema_name, encoding="jsonschema",
                                                   data=data)
                self._schema_ids[schema_name] = sid
                self._schema_data[schema_name] = data
            cid = self._writer.register_channel(topic=topic, message_encoding="json",
                                                schema_id=sid)
            self._channel_ids[topic] = cid
            if self._sink is not None:
                try:
                    self._sink.on_channel(topic, schema_name, self._schema_data[schema_name])
                except Exception as exc:  # noqa: BLE001 - a sink never stops the log
                    self._sink_failed(exc)
        return cid

    def _sink_failed(self, exc: Exception) -> None:
        self.sink_errors += 1
        if self.sink_errors == 1:
            text = (f"{type(self._sink).__name__} failed ({type(exc).__name__}: {exc}); the MCAP "
                    "log goes on (later failures are counted, not shown)")
            try:
                (self._on_sink_error or _log.warning)(text)
            except Exception:  # noqa: BLE001 - nor does the report of it
                pass

    def log(self, topic: str, msg: Mapping[str, Any], t_ns: int,
            schema_name: str | None = None) -> None:
        """Write ``msg`` (JSON-able dict) on ``topic`` at log time ``t_ns`` [ns].

        ``schema_name`` defaults to the schema of a known topic, else ``gcs.Json`` (no schema).
        """
        if schema_name is None:
            schema_name = _schema_for(topic)
        try:
            data = _dumps(msg)
        except (TypeError, ValueError) as exc:
            raise LogError(f"cannot log message on {topic}: {exc}") from None
        t = max(int(t_ns), 0)
        with self._lock:
            if self._closed:
                return
            try:
                cid = self._channel(topic, schema_name)
                self._writer.add_message(channel_id=cid, log_time=t, publish_time=t, data=data)
                self.message_count += 1
                if self._sink is not None:
                    try:
                        self._sink.on_message(topic, data, t)
                    except Exception as exc:  # noqa: BLE001 - a sink never stops the log
                        self._sink_failed(exc)
                self._since_flush += 1
                if self._since_flush >= self._flush_every or (
                        time.monotonic() - self._last_flush >= self._flush_interval_s):
                    self._flush_locked()
            except OSError as exc:
                raise LogError(f"cannot write log {self.path}: {exc.strerror or exc}") from None

    def _flush_locked(self) -> None:
        self._writer.flush()  # finishes the chunk, writes it and flushes the file object
        self._since_flush = 0
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        """Write everything buffered to the OS now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def add_metadata(self, name: str, value: Any) -> None:
        """Add one more metadata record (e.g. the final config or a summary)."""
        with self._lock:
            if self._closed:
                return
            self._writer.add_metadata(str(name), metadata_record(value))
            self._flush_locked()

    def close(self) -> None:
        """Finish the file (summary, index, footer). Idempotent; safe from a signal handler's
        follow-up code (not from inside a handler that interrupted a log call)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            except OSError as exc:
                raise LogError(f"cannot finish log {self.path}: {exc.strerror or exc}") from None
            finally:
                self._file.close()

    # --- per vehicle ------------------------------------------------------------------------

    def log_pose(self, vehicle_id: int, t_ns: int, pos_enu_m: Sequence[float],
                 quat_xyzw: Sequence[float] | None = None) -> None:
        """Position [m, fleet ENU] (+ orientation quaternion x,y,z,w; default identity)."""
        self.log(vehicle_topic(TOPIC_POSE, vehicle_id), {
            "timestamp": stamp(t_ns), "frame_id": FLEET_FRAME,
            "pose": {"position": _xyz(pos_enu_m), "orientation": _quat(quat_xyzw)}}, t_ns,
            "foxglove.PoseInFrame")

    def log_location(self, vehicle_id: int, t_ns: int, lat_deg: float, lon_deg: float,
                     alt_m: float, vel_enu_mps: Sequence[float] | None = None) -> None:
        """GPS/global position: latitude, longitude [deg], altitude AMSL [m], velocity ENU."""
        msg: dict[str, Any] = {
            "timestamp": stamp(t_ns), "frame_id": f"vehicle_{int(vehicle_id)}",
            "latitude": float(lat_deg), "longitude": float(lon_deg), "altitude": float(alt_m),
            "position_covariance": [0.0] * 9, "position_covariance_type": 0}
        if vel_enu_mps is not None:
            msg["velocity"] = _xyz(vel_enu_mps)
        self.log(vehicle_topic(TOPIC_GPS, vehicle_id), msg, t_ns, "foxglove.LocationFix")

    def log_state(self, vehicle_id: int, t_ns: int, vel_enu_mps: Sequence[float], mode: str,
                  armed: bool, **extra: Any) -> None:
        """Velocity [m/s, fleet ENU], flight mode, armed; ``extra`` fields logged as given."""
        msg = {"timestamp": stamp(t_ns), "vehicle_id": int(vehicle_id),
               "vel_enu_mps": _vec(vel_enu_mps), "mode": str(mode), "armed": bool(armed)}
        msg.update(extra)
        self.log(vehicle_topic(TOPIC_STATE, vehicle_id), msg, t_ns, "gcs.VehicleState")

    def log_setpoint(self, vehicle_id: int, t_ns: int, pos_enu_m: Sequence[float],
                     vel_enu_mps: Sequence[float], accel_enu_mps2: Sequence[float] | None = None,
                     plan_t_s: float | None = None) -> None:
        """Setpoint sent: position [m] + velocity [m/s] (+ acceleration feed-forward [m/s²]),
        fleet ENU; ``plan_t_s``: the mission time of the plan it samples (the setpoint lead ahead
        of when it was sent)."""
        msg = {"timestamp": stamp(t_ns), "vehicle_id": int(vehicle_id),
               "pos_enu_m": _vec(pos_enu_m), "vel_enu_mps": _vec(vel_enu_mps)}
        if accel_enu_mps2 is not None:
            msg["accel_enu_mps2"] = _vec(accel_enu_mps2)
        if plan_t_s is not None:
            msg["plan_t_s"] = float(plan_t_s)
        self.log(vehicle_topic(TOPIC_SETPOINT, vehicle_id), msg, t_ns, "gcs.Setpoint")

    def log_dmpc_step(self, vehicle_id: int, t_ns: int, step: Any, **extra: Any) -> None:
        """One DMPC step: a ``core.dmpc.MpcStep`` (or its ``to_dict()``), logged as it is, plus
        ``extra`` (e.g. ``lateness_ms=``). Known keys: status, solve_ms, build_ms, iterations,
        active_constraints, slack, lateness_ms, t0_s, pred_pos_enu_m."""
        msg = {"timestamp": stamp(t_ns), "vehicle_id": int(vehicle_id)}
        msg.update(_as_dict(step))
        msg.update(extra)
        msg.setdefault("status", "unknown")
        self.log(vehicle_topic(TOPIC_DMPC, vehicle_id), msg, t_ns, "gcs.DmpcStep")

    def log_prediction(self, vehicle_id: int, t_ns: int, t0_s: float, h_s: float,
                       pos_enu_m: Any, vel_enu_mps: Any = None) -> None:
        """Predicted trajectory: positions [m, fleet ENU] at ``t0_s + k*h_s`` [s]."""
        self.log(vehicle_topic(TOPIC_PREDICTION, vehicle_id), {
            "timestamp": stamp(t_ns), "vehicle_id": int(vehicle_id), "t0_s": float(t0_s),
            "h_s": float(h_s), "pos_enu_m": np.asarray(pos_enu_m, float).tolist(),
            "vel_enu_mps": None if vel_enu_mps is None else np.asarray(vel_enu_mps, float).tolist()},
            t_ns, "gcs.Prediction")

    def log_udp_stats(self, vehicle_id: int, t_ns: int, received: int,
                      dropped: Mapping[str, int] | None = None,
                      age_ms: Mapping[int, Any] | None = None, **extra: Any) -> None:
        """Prediction-exchange counters of one agent, **cumulative** since the start.

        ``dropped``: reason → count (e.g. ``{"stale": 3, "corrupt": 1, "injected": 40}``);
        ``age_ms``: sending peer id → age [ms] of the predictions received from it since the
        previous report (a number or a list of numbers).
        """
        drops = {str(k): int(v) for k, v in (dropped or {}).items()}
        ages: dict[str, list[float]] = {}
        for peer, v in (age_ms or {}).items():
            vals = v if isinstance(v, (list, tuple, np.ndarray)) else [v]
            ages[str(int(peer))] = [float(a) for a in vals if math.isfinite(float(a))]
        msg = {"timestamp": stamp(t_ns), "vehicle_id": int(vehicle_id),
               "received": int(received), "dropped": drops,
               "dropped_total": int(sum(drops.values())), "age_ms": ages}
        msg.update(extra)
        self.log(vehicle_topic(TOPIC_UDP, vehicle_id), msg, t_ns, "gcs.UdpStats")

    # --- fleet ------------------------------------------------------------------------------

    def log_event(self, level: str | int, text: str, t_ns: int, name: str = "gcs") -> None:
        """Phase change / warning / error (foxglove.Log). ``level``: debug, info, warning,
        error, fatal (or 0..5)."""
        lvl = level if isinstance(level, int) else _LEVELS.get(str(level).lower(), 0)
        self.log(TOPIC_EVENTS, {"timestamp": stamp(t_ns), "level": int(lvl),
                                "message": str(text), "name": str(name), "file": "", "line": 0},
                 t_ns, "foxglove.Log")

    def log_phase(self, name: str, t_ns: int) -> None:
        """Phase change of the run (``takeoff``, ``assign``, ``transform``, ``landing`` ...), as
        the event ``"phase <name>"``: :mod:`gcs.analysis.analyze` takes the transform window from it."""
        self.log_event("info", f"{PHASE_PREFIX}{name}", t_ns)

    def log_assignment(self, t_ns: int, result: Any, start_enu_m: Any = None,
                       goal_enu_m: Any = None, **extra: Any) -> None:
        """The target assignment: a ``core.assign.AssignmentResult`` (or dict) with the live
        start positions (n,3) it was computed on and the goal formation points (n,3) [m, ENU].
        Also logs ``/fleet/goals`` (each vehicle's slot) when both are known."""
        msg: dict[str, Any] = {"timestamp": stamp(t_ns)}
        msg.update(_as_dict(result))
        if start_enu_m is not None:
            msg["start_enu_m"] = np.asarray(start_enu_m, float).tolist()
        if goal_enu_m is not None:
            msg["goal_enu_m"] = np.asarray(goal_enu_m, float).tolist()
        msg.update(extra)
        msg["assignment"] = [int(a) for a in msg.get("assignment", ())]
        msg.setdefault("method", "unknown")
        self.log(TOPIC_ASSIGNMENT, msg, t_ns, "gcs.Assignment")
        if goal_enu_m is not None and msg["assignment"]:
            goal = np.asarray(goal_enu_m, float)
            self.log_goals(t_ns, goal[np.asarray(msg["assignment"])])

    def log_leg(self, t_ns: int, index: int, name: str, edge: str, t_start_s: float,
                figures: Mapping[str, Any] | None = None) -> None:
        """Mark mission leg ``index`` (``name``): ``edge`` "start" (goals sent at ``t_start_s``
        [s, mission]) or "end" (every vehicle held its goal), with the leg's ``figures``."""
        msg: dict[str, Any] = {"timestamp": stamp(t_ns), "index": int(index), "name": str(name), "edge": edge,
                               "t_start_s": float(t_start_s)}
        if figures:
            msg.update({k: v for k, v in figures.items() if k not in msg})
        self.log(TOPIC_LEG, msg, t_ns, "gcs.Leg")

    def log_goals(self, t_ns: int, goal_enu_m: Any) -> None:
        """Each vehicle's goal (row i = vehicle i) [m, fleet ENU]."""
        self.log(TOPIC_GOALS, {"timestamp": stamp(t_ns),
                               "goal_enu_m": np.asarray(goal_enu_m, float).tolist()},
                 t_ns, "gcs.Goals")

    def log_tf(self, t_ns: int, pos_enu_m: Mapping[int, Any],
               quat_xyzw: Mapping[int, Any] | None = None) -> None:
        """One transform ``fleet_enu`` → ``vehicle_<i>`` per vehicle (foxglove.FrameTransforms)."""
        ts = stamp(t_ns)
        quat_xyzw = quat_xyzw or {}
        self.log(TOPIC_TF, {"transforms": [
            {"timestamp": ts, "parent_frame_id": FLEET_FRAME, "child_frame_id": f"vehicle_{int(i)}",
             "translation": _xyz(p), "rotation": _quat(quat_xyzw.get(i))}
            for i, p in pos_enu_m.items()]}, t_ns, "foxglove.FrameTransforms")

    def log_scene(self, t_ns: int, pos_enu_m: Mapping[int, Any], r_min_m: float,
                  pred_pos_enu_m: Mapping[int, Any] | None = None,
                  ellipsoid_c: float = 1.0, lifetime_s: float = 1.0) -> None:
        """Vehicles as spheres of radius ``r_min_m`` (z semi-axis ``ellipsoid_c * r_min_m``,
        the DMPC's M = diag(1, 1, c), eq. 35) with their predicted paths as line strips."""
        ts = stamp(t_ns)
        life = {"sec": int(lifetime_s), "nsec": int((lifetime_s % 1) * 1e9)}
        d = 2.0 * float(r_min_m)
        entities = []
        for i, p in pos_enu_m.items():
            i = int(i)
            col = _colour(i)
            lines = []
            path = (pred_pos_enu_m or {}).get(i)
            if path is not None and len(path):
                lines.append({
                    "type": 0, "pose": {"position": _xyz((0, 0, 0)), "orientation": _IDENTITY_Q},
                    "thickness": 0.1, "scale_invariant": False,
                    "points": [_xyz(q) for q in np.asarray(path, float)], "color": col,
                    "colors": [], "indices": []})
            entities.append({
                "timestamp": ts, "frame_id": FLEET_FRAME, "id": f"vehicle_{i}", "lifetime": life,
                "frame_locked": False, "metadata": [{"key": "vehicle_id", "value": str(i)}],
                "arrows": [], "cubes": [],
                "spheres": [{"pose": {"position": _xyz(p), "orientation": _IDENTITY_Q},
                             "size": {"x": d, "y": d, "z": d * float(ellipsoid_c)},
                             "color": {**col, "a": 0.35}}],
                "cylinders": [], "lines": lines, "triangles": [],
                "texts": [{"pose": {"position": _xyz(np.asarray(p, float) + (0, 0, d)),
                                    "orientation": _IDENTITY_Q}, "billboard": True,
                           "font_size": 14.0, "scale_invariant": True,
                           "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "text": str(i)}],
                "models": []})
        self.log(TOPIC_SCENE, {"deletions": [], "entities": entities}, t_ns,
                 "foxglove.SceneUpdate")


def _schema_for(topic: str) -> str:
    if topic in FLEET_TOPICS:
        return FLEET_TOPICS[topic]
    parts = topic.split("/")
    if len(parts) == 4 and parts[1] == "vehicle":
        return VEHICLE_TOPICS.get(f"/vehicle/{{i}}/{parts[3]}", "gcs.Json")
    return "gcs.Json"


_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
            (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]


def _colour(i: int) -> dict[str, float]:
    r, g, b = _PALETTE[i % len(_PALETTE)]
    return {"r": r, "g": g, "b": b, "a": 1.0}
