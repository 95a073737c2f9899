"""``gcs sitl identify``: fly one vehicle through the test references and fit the autopilot model.

The vehicle is started (ArduPilot SITL or the embedded simulator), connected with MAVSDK, armed
and taken off; then, for every reference of :func:`core.autopilot.maneuvers` (the fitted set and
the held-out set), it holds the maneuver's start point for ``settle_s`` and is sent the
reference's position+velocity setpoints at their own times (10 Hz, as the agents send them),
while every telemetry update (LOCAL_POSITION_NED, as the agents get it) is recorded. It lands,
every process is stopped, and :func:`core.autopilot.fit_model` fits the model, held towards the
prior that the vehicle's own parameters imply (:data:`PRIOR_PARAMS`, read from it before it
flies). The run folder gets the model (``autopilot-model.json``: the model, the prior, the
parameters, the per-maneuver errors) and the data (``responses.csv``). ``in_process`` flies the
embedded copter in this process instead (:func:`sitl.builtin.model.record_maneuvers`: no
MAVLink, no clock, no link delay); ``data`` fits recorded responses again without flying.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from core.autopilot import PRIOR_WEIGHT_M, FitResult, Recording, Reference, fit_model, maneuvers, prior_model
from core.errors import ConfigError, InputError, SitlError
from gcs.link.base import LinkConfig
from gcs.link.fleet import Fleet, FleetError
from gcs.sitlctl.smoke import install_sigterm, new_run_dir
from gcs.sitlctl.supervisor import plan_fleet
from sitl.backend import VehicleBackend, VehicleExit

Progress = Callable[[str], None]
MODEL_FILE = "autopilot-model.json"
DATA_FILE = "responses.csv"
#: the parameters the prior is made of (core.autopilot.prior_model), read from the vehicle
PRIOR_PARAMS = ("PSC_JERK_XY", "PSC_JERK_Z", "WPNAV_ACCEL", "WPNAV_ACCEL_Z", "PSC_POSXY_P", "PSC_VELXY_P",
                "PSC_POSZ_P", "PSC_VELZ_P")


@dataclass(frozen=True)
class IdentifyResult:
    backend: str
    run_dir: str
    model_path: str
    data_path: str
    fit: FitResult
    flight_s: float


async def _fly(link, refs: Sequence[Reference], start_enu_m: np.ndarray, *, accel_ff: bool, settle_s: float,
               progress: Progress, speedup: float = 1.0) -> list[Recording]:
    """Hold, then stream each reference and record every telemetry update, on the vehicle's
    clock: wall time × ``speedup`` (the simulator's)."""
    out: list[Recording] = []
    start = np.asarray(start_enu_m, float).copy()
    for i, ref in enumerate(refs):
        progress(f"maneuver {i + 1}/{len(refs)}: {ref.name}")
        t_hold = time.monotonic()
        while (time.monotonic() - t_hold) * speedup < settle_s:
            await link.set_position_velocity_enu(start, (0.0, 0.0, 0.0))
            await asyncio.sleep(0.1 / speedup)
        ts, ps, vs = [], [], []
        t0 = time.monotonic()
        last_t = link.telemetry().t_s
        k = 0
        while True:
            now = (time.monotonic() - t0) * speedup
            if now > ref.duration_s:
                break
            while k < ref.t_s.size and now >= ref.t_s[k]:
                acc = ref.accel_enu_mps2[k] if accel_ff else None
                await link.set_position_velocity_enu(start + ref.pos_enu_m[k], ref.vel_enu_mps[k], accel_enu_mps2=acc)
                k += 1
            tel = link.telemetry()
            if tel.t_s != last_t and tel.t_s >= t0:
                last_t = tel.t_s
                ts.append((tel.t_s - t0) * speedup)
                ps.append(np.asarray(tel.pos_enu_m, float) - start)
                vs.append(np.asarray(tel.vel_enu_mps, float))
            await asyncio.sleep(0.004 / speedup)
        if not ts or not np.all(np.isfinite(ps)):
            raise SitlError(f"identify: no telemetry during maneuver {ref.name!r}")
        out.append(Recording(ref, np.array(ts), np.array(ps), np.array(vs)))
        start = start + ref.pos_enu_m[-1]
    await link.set_position_velocity_enu(start, (0.0, 0.0, 0.0))
    return out


async def _descend(link, to_enu_m: np.ndarray, timeout_s: float, speedup: float = 1.0) -> None:  # noqa: ANN001
    """Fly down to ``to_enu_m`` [m, fleet ENU] with a GUIDED position target (ArduCopter shapes
    it at WPNAV_SPEED_DN): LAND descends at LAND_SPEED (0.5 m/s) below 10 m, three times slower."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        await link.set_position_velocity_enu(to_enu_m, (0.0, 0.0, 0.0))
        tel = link.telemetry()
        if np.linalg.norm(np.asarray(tel.pos_enu_m, float) - to_enu_m) < 0.3 and np.linalg.norm(tel.vel_enu_mps) < 0.3:
            return
        await asyncio.sleep(0.1 / speedup)


async def read_prior_params(link, progress: Progress) -> dict[str, float]:  # noqa: ANN001
    """The vehicle's values of :data:`PRIOR_PARAMS` (those it answers; the others keep
    ArduCopter's defaults, said through ``progress``)."""
    got: dict[str, float] = {}
    for name in PRIOR_PARAMS:
        try:
            got[name] = await link.get_param_float(name, 5.0)
        except Exception:  # noqa: BLE001 - VehicleError, or a link without parameters
            continue
    missing = [n for n in PRIOR_PARAMS if n not in got]
    if missing:
        progress(f"the vehicle did not give {', '.join(missing)}: the prior takes ArduCopter's defaults for them")
    return got


async def _identify_live(backend: VehicleBackend, plan, run_dir: Path, refs: Sequence[Reference], *, alt_m: float,
                         accel_ff: bool, settle_s: float, telemetry_hz: float, progress: Progress,
                         speedup: float = 1.0, params: dict[str, float] | None = None) -> list[Recording]:
    """Fly ``refs`` on the backend's one vehicle and record them; the vehicle's prior
    parameters go into ``params`` (read_prior_params)."""
    params = params if params is not None else {}
    install_sigterm(asyncio.current_task())  # type: ignore[arg-type]
    specs = plan.specs
    fleet: Fleet | None = None
    died: list[str] = []

    def on_exit(ex: VehicleExit) -> None:  # watcher thread
        died.append(ex.message())
        if fleet is not None:
            fleet.mark_lost(ex.spec.index, ex.message())

    progress(f"starting 1 vehicle ({backend.describe()})")
    backend.start(specs, run_dir)
    backend.watch(on_exit)
    try:
        fleet = await Fleet.connect([s.port for s in specs], plan.frame, names=[s.name for s in specs], timeout_s=60.0,
                                    config=LinkConfig(rate_local_hz=telemetry_hz))
        await fleet.wait_healthy(120.0)
        params.update(await read_prior_params(fleet.links[0], progress))
        await fleet.set_guided(10.0)
        await fleet.arm(60.0)
        progress(f"take-off to {alt_m:g} m")
        await fleet.takeoff(alt_m, alt_m / 1.0 + 30.0)
        home = np.asarray(plan.frame.enu_from_geodetic(specs[0].home), float)
        start = np.array([home[0], home[1], home[2] + alt_m])
        recs = await _fly(fleet.links[0], refs, start, accel_ff=accel_ff, settle_s=settle_s, progress=progress,
                          speedup=speedup)
        here = np.asarray(fleet.links[0].telemetry().pos_enu_m, float)
        low = np.array([here[0], here[1], home[2] + 2.0])
        progress("down to 2 m, then landing")
        await _descend(fleet.links[0], low, abs(here[2] - low[2]) / 1.0 + 10.0, speedup)
        await fleet.land(120.0)
        return recs
    except FleetError as exc:
        if fleet is not None:
            await fleet.land_all(60.0)
        raise SitlError(f"identify: {exc}{' (' + died[0] + ')' if died else ''}") from None
    finally:
        if fleet is not None:
            await fleet.close()


SP_COLUMNS = ("sp_x_m", "sp_y_m", "sp_z_m", "sp_vx_mps", "sp_vy_mps", "sp_vz_mps")


def write_data(path: Path, recs: Sequence[Recording], held_out: Sequence[bool], accel_ff: bool = False) -> None:
    """The recorded responses, one row per telemetry sample, with the guided target's setpoint
    and whether its acceleration was sent."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["maneuver", "held_out", "t_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", *SP_COLUMNS,
                    "accel_ff"])
        for rec, ho in zip(recs, held_out):
            for t, p, v, i in zip(rec.t_s, rec.pos_enu_m, rec.vel_enu_mps, rec.ref.index_at(rec.t_s)):
                w.writerow([rec.ref.name, int(ho), f"{t:.4f}", *(f"{x:.4f}" for x in p), *(f"{x:.4f}" for x in v),
                            *(f"{x:.4f}" for x in rec.ref.pos_enu_m[i]), *(f"{x:.4f}" for x in rec.ref.vel_enu_mps[i]),
                            int(accel_ff)])


def read_data(path: Path) -> tuple[list[Recording], list[bool], bool | None]:
    """The responses :func:`write_data` wrote (``responses.csv``), in their order, with which
    were held out and whether the acceleration was sent (None: the file does not say). The
    recorded setpoints, where the file has them, must be this version's references. InputError
    in one line naming the file and what is wrong."""
    refs = {r.name: r for r in maneuvers("train") + maneuvers("test")}
    need = ("maneuver", "held_out", "t_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps")
    rows: dict[tuple[str, bool], list[list[float]]] = {}
    sps: dict[tuple[str, bool], list[list[float]]] = {}
    ffs: set[str] = set()
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:  # utf-8-sig: a file saved with a BOM
            reader = csv.DictReader(f)
            missing = [c for c in need if c not in (reader.fieldnames or [])]
            if missing:
                raise InputError(f"{path}: not a responses file of `gcs sitl identify` (no column {missing[0]})")
            has_sp = all(c in (reader.fieldnames or []) for c in SP_COLUMNS)
            has_ff = "accel_ff" in (reader.fieldnames or [])
            for line, row in enumerate(reader, start=2):
                name = row["maneuver"]
                if name not in refs:
                    raise InputError(f"{path}: line {line}: unknown maneuver {name!r}")
                ho = (row["held_out"] or "").strip()
                if ho not in ("0", "1"):
                    raise InputError(f"{path}: line {line}: held_out must be 0 or 1, got {ho!r}")
                try:
                    vals = [float(row[c]) for c in need[2:]]  # type: ignore[arg-type]
                except (TypeError, ValueError):
                    raise InputError(f"{path}: line {line}: a value is not a number") from None
                samples = rows.setdefault((name, ho == "1"), [])
                if vals[0] < 0.0 or (samples and vals[0] <= samples[-1][0]):
                    raise InputError(f"{path}: line {line}: maneuver {name!r}: t_s must start at 0 or later and "
                                     f"increase, got {vals[0]:g} s")
                samples.append(vals)
                if has_sp:
                    try:
                        sps.setdefault((name, ho == "1"), []).append([float(row[c]) for c in SP_COLUMNS])  # type: ignore[arg-type]
                    except (TypeError, ValueError):
                        raise InputError(f"{path}: line {line}: a setpoint value is not a number") from None
                if has_ff:
                    ffs.add((row["accel_ff"] or "").strip())
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: not a CSV file ({exc})") from None
    if not any(not ho for _, ho in rows):
        raise InputError(f"{path}: no fitted (held_out = 0) maneuver in it")
    if len(ffs) > 1 or not ffs <= {"0", "1"}:
        raise InputError(f"{path}: accel_ff must be one of 0 or 1 for the whole file, got {sorted(ffs)}")
    recorded_ff = None if not ffs else ffs == {"1"}
    recs, held = [], []
    for (name, ho), vals in rows.items():
        arr = np.array(vals)
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{path}: maneuver {name!r} has a non-finite value")
        try:
            recs.append(Recording(refs[name], arr[:, 0], arr[:, 1:4], arr[:, 4:7]))
        except InputError as exc:  # too few samples
            raise InputError(f"{path}: {exc}") from None
        held.append(ho)
        if (name, ho) in sps:
            ref = refs[name]
            got = np.array(sps[(name, ho)])
            # the file keeps t_s to 0.1 ms: a sample on a setpoint's instant may fall either side
            off = float(np.max(np.min([np.max(np.abs(got - np.hstack([ref.pos_enu_m[i], ref.vel_enu_mps[i]])), axis=1)
                                       for i in (ref.index_at(arr[:, 0] - 2e-4),
                                                 ref.index_at(arr[:, 0] + 2e-4))], axis=0)))
            if not off <= 2e-3:  # the file keeps 0.1 mm
                raise InputError(f"{path}: maneuver {name!r}: its recorded setpoints are {off:.3f} off this "
                                 "version's reference (recorded by another version?)")
    return recs, held, recorded_ff


def run_identify(*, backend: str = "auto", ardupilot_path: str | None = None, out: Path | None = None,
                 accel_ff: bool = False, in_process: bool = False, alt_m: float = 10.0, settle_s: float = 2.0,
                 telemetry_hz: float = 10.0, which: str = "all", first_instance: int = 0, speedup: float = 1.0,
                 prior_weight_m: float = PRIOR_WEIGHT_M, data: Path | None = None,
                 progress: Progress = lambda s: None) -> IdentifyResult:
    """Record the responses, fit, write the model and the data (module docstring). ``speedup``:
    the simulator's (the flight takes that much less wall time; the link's latency then counts
    that much more in the fitted delay, so plan with a model fitted at 1). ``prior_weight_m``
    [m]: how strongly the fit is held to the vehicle's parameters (core.autopilot._fit_group; 0:
    not at all). ``data``: fit these recorded responses (a ``responses.csv``) instead of flying;
    the prior's parameters then come from the ``autopilot-model.json`` beside it, if any."""
    if not (math.isfinite(prior_weight_m) and 0.0 <= prior_weight_m <= 1.0):
        raise ConfigError(f"--prior-weight must be in [0, 1] m, got {prior_weight_m:g}")
    if data is not None:
        flight = [name for name, given in (("--backend", backend != "auto"), ("--ardupilot", ardupilot_path is not None),
                                           ("--in-process", in_process), ("--alt", alt_m != 10.0),
                                           ("--settle", settle_s != 2.0), ("--maneuvers", which != "all"),
                                           ("--first-instance", first_instance != 0), ("--speedup", speedup != 1.0))
                  if given]
        if flight:
            raise ConfigError(f"--data fits recorded responses without flying: {', '.join(flight)} play no part")
        return _refit(Path(data), out, accel_ff=accel_ff, prior_weight_m=prior_weight_m, progress=progress)
    if not (math.isfinite(speedup) and 1.0 <= speedup <= 10.0):
        raise ConfigError(f"--speedup must be in [1, 10], got {speedup:g}")
    if not (2.0 <= alt_m <= 100.0):
        raise ConfigError(f"--alt must be in [2, 100] m, got {alt_m:g}")
    if not (0.5 <= settle_s <= 30.0):
        raise ConfigError(f"--settle must be in [0.5, 30] s, got {settle_s:g}")
    if which not in ("all", "quick"):
        raise ConfigError(f"--maneuvers must be 'all' or 'quick', got {which!r}")
    train, test = maneuvers("train"), maneuvers("test")
    if which == "quick":  # the plan-like moves only: a short run (tests)
        train, test = [train[3], train[4]], [test[2]]
    t0 = time.monotonic()
    params: dict[str, float] = {}
    if in_process:
        if backend not in ("auto", "builtin"):
            raise ConfigError("--in-process flies the embedded simulator only (--backend builtin)")
        from sitl.builtin.model import GCS_PARAMS, record_maneuvers
        from sitl.builtin.params import ParamStore

        kind = "builtin (in process)"
        store = ParamStore()
        store.load_defaults_file(GCS_PARAMS)  # the parameters record_maneuvers flies with
        params.update({n: float(store.get(n)) for n in PRIOR_PARAMS if n in store})
        run_dir = Path(out) if out is not None else new_run_dir("identify")
        run_dir.mkdir(parents=True, exist_ok=True)
        progress(f"flying {len(train) + len(test)} maneuvers in process")
        recs = record_maneuvers(train + test, accel_ff=accel_ff, settle_s=settle_s, alt_m=alt_m,
                                telemetry_hz=telemetry_hz)
    else:
        plan, be, message = plan_fleet(1, backend=backend, speedup=speedup, ardupilot_path=ardupilot_path,
                                       first_instance=first_instance)
        progress(message)
        be.preflight(plan.specs)
        kind = be.kind
        run_dir = Path(out) if out is not None else new_run_dir("identify")
        run_dir.mkdir(parents=True, exist_ok=True)
        try:
            recs = asyncio.run(_identify_live(be, plan, run_dir, train + test, alt_m=alt_m, accel_ff=accel_ff,
                                              settle_s=settle_s, telemetry_hz=telemetry_hz, progress=progress,
                                              speedup=speedup, params=params))
        except (KeyboardInterrupt, asyncio.CancelledError):
            raise KeyboardInterrupt from None
        finally:
            be.stop()
    flight_s = time.monotonic() - t0
    held = [False] * len(train) + [True] * len(test)
    data_path = run_dir / DATA_FILE
    write_data(data_path, recs, held, accel_ff)
    return _fit_and_write(recs, held, run_dir, data_path, kind=kind, accel_ff=accel_ff, params=params,
                          prior_weight_m=prior_weight_m, telemetry_hz=telemetry_hz,
                          speedup=1.0 if in_process else speedup, flight_s=flight_s, progress=progress)


def _fit_and_write(recs: Sequence[Recording], held: Sequence[bool], run_dir: Path, data_path: Path, *, kind: str,
                   accel_ff: bool, params: dict[str, float], prior_weight_m: float, telemetry_hz: float,
                   speedup: float, flight_s: float, progress: Progress,
                   model_name: str = MODEL_FILE) -> IdentifyResult:
    train = [r for r, h in zip(recs, held) if not h]
    test = [r for r, h in zip(recs, held) if h]
    progress(f"fitting the model to {len(train)} maneuvers ({len(test)} held out)")
    fit = fit_model(train, test, prior=prior_model(params), accel_ff=accel_ff, source=f"fit: {kind}",
                    prior_weight_m=prior_weight_m)
    model_path = run_dir / model_name
    beside = data_path.resolve().parent == run_dir.resolve()
    doc = {"backend": kind, "accel_ff": accel_ff, "telemetry_hz": telemetry_hz, "speedup": speedup,
           "data": data_path.name if beside else str(data_path.resolve()),
           "prior_params": {k: params[k] for k in PRIOR_PARAMS if k in params}, **fit.to_dict()}
    try:
        model_path.write_text(json.dumps(doc, indent=2) + "\n")
    except OSError as exc:
        raise InputError(f"cannot write {model_path}: {exc.strerror or exc}") from None
    return IdentifyResult(kind, str(run_dir), str(model_path), str(data_path), fit, flight_s)


def _refit(data: Path, out: Path | None, *, accel_ff: bool, prior_weight_m: float, progress: Progress) -> IdentifyResult:
    """Fit recorded responses again (run_identify's ``data``), into ``out`` (default: beside
    them, as ``autopilot-model.refit.json`` when a model is there already)."""
    recs, held, recorded_ff = read_data(data)
    beside = data.parent / MODEL_FILE
    params: dict[str, float] = {}
    kind, telemetry_hz, speedup = "recorded responses", 10.0, 1.0
    if beside.is_file():
        try:
            doc = json.loads(beside.read_text())
            got = ({k: float(v) for k, v in (doc.get("prior_params") or {}).items() if k in PRIOR_PARAMS},
                   str(doc.get("backend", kind)), float(doc.get("telemetry_hz", 10.0)), float(doc.get("speedup", 1.0)),
                   bool(doc.get("accel_ff", False)))
            params, kind, telemetry_hz, speedup, model_ff = got  # all of it, or none
            recorded_ff = model_ff if recorded_ff is None else recorded_ff  # a file of an earlier version
        except (OSError, ValueError, TypeError, AttributeError):
            progress(f"{beside} is not readable: the prior takes ArduCopter's defaults")
    if recorded_ff is not None and recorded_ff != accel_ff:
        raise InputError(f"{data}: recorded {'with' if recorded_ff else 'without'} the acceleration sent; "
                         f"{'pass' if recorded_ff else 'leave out'} --accel-ff to match")
    if not params:
        progress("no recorded parameters: the prior takes ArduCopter's defaults")
    run_dir = Path(out) if out is not None else data.parent
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot make {run_dir}: {exc.strerror or exc}") from None
    name = MODEL_FILE if not (run_dir / MODEL_FILE).exists() else MODEL_FILE.replace(".json", ".refit.json")
    return _fit_and_write(recs, held, run_dir, data, kind=kind, accel_ff=accel_ff, params=params,
                          prior_weight_m=prior_weight_m, telemetry_hz=telemetry_hz, speedup=speedup, flight_s=0.0,
                          progress=progress, model_name=name)
