"""``gcs sitl identify``: fly one vehicle through the test references and fit the autopilot model.

The vehicle is started (ArduPilot SITL or the embedded simulator), connected with MAVSDK, armed
and taken off; then, for every reference of :func:`core.autopilot.maneuvers` (the fitted set and
the held-out set), it holds the maneuver's start point for ``settle_s`` and is sent the
reference's position+velocity setpoints at their own times (10 Hz, as the agents send them),
while every telemetry update (LOCAL_POSITION_NED, as the agents get it) is recorded. It lands,
every process is stopped, and :func:`core.autopilot.fit_model` fits the model. The run folder
gets the model (``autopilot-model.json``: the model, the prior, the per-maneuver errors) and the
data (``responses.csv``). ``in_process`` flies the embedded copter in this process instead
(:func:`sitl.builtin.model.record_maneuvers`: no MAVLink, no clock, no link delay).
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

from core.autopilot import FitResult, Recording, Reference, fit_model, maneuvers, prior_model
from core.errors import ConfigError, SitlError
from gcs.link.base import LinkConfig
from gcs.link.fleet import Fleet, FleetError
from gcs.sitlctl.smoke import install_sigterm, new_run_dir
from gcs.sitlctl.supervisor import plan_fleet
from sitl.backend import VehicleBackend, VehicleExit

Progress = Callable[[str], None]
MODEL_FILE = "autopilot-model.json"
DATA_FILE = "responses.csv"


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


async def _identify_live(backend: VehicleBackend, plan, run_dir: Path, refs: Sequence[Reference], *, alt_m: float,
                         accel_ff: bool, settle_s: float, telemetry_hz: float, progress: Progress,
                         speedup: float = 1.0) -> list[Recording]:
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


def write_data(path: Path, recs: Sequence[Recording], held_out: Sequence[bool]) -> None:
    """The recorded responses, one row per telemetry sample, with the guided target's setpoint."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["maneuver", "held_out", "t_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
                    "sp_x_m", "sp_y_m", "sp_z_m", "sp_vx_mps", "sp_vy_mps", "sp_vz_mps"])
        for rec, ho in zip(recs, held_out):
            idx = np.clip(np.searchsorted(rec.ref.t_s, rec.t_s, side="right") - 1, 0, rec.ref.t_s.size - 1)
            for t, p, v, i in zip(rec.t_s, rec.pos_enu_m, rec.vel_enu_mps, idx):
                w.writerow([rec.ref.name, int(ho), f"{t:.4f}", *(f"{x:.4f}" for x in p), *(f"{x:.4f}" for x in v),
                            *(f"{x:.4f}" for x in rec.ref.pos_enu_m[i]), *(f"{x:.4f}" for x in rec.ref.vel_enu_mps[i])])


def run_identify(*, backend: str = "auto", ardupilot_path: str | None = None, out: Path | None = None,
                 accel_ff: bool = False, in_process: bool = False, alt_m: float = 10.0, settle_s: float = 2.0,
                 telemetry_hz: float = 10.0, which: str = "all", first_instance: int = 0, speedup: float = 1.0,
                 progress: Progress = lambda s: None) -> IdentifyResult:
    """Record the responses, fit, write the model and the data (module docstring). ``speedup``:
    the simulator's (the flight takes that much less wall time; the link's latency then counts
    that much more in the fitted delay, so plan with a model fitted at 1)."""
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
    if in_process:
        if backend not in ("auto", "builtin"):
            raise ConfigError("--in-process flies the embedded simulator only (--backend builtin)")
        from sitl.builtin.model import record_maneuvers

        kind = "builtin (in process)"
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
                                              speedup=speedup))
        except (KeyboardInterrupt, asyncio.CancelledError):
            raise KeyboardInterrupt from None
        finally:
            be.stop()
    flight_s = time.monotonic() - t0
    held = [False] * len(train) + [True] * len(test)
    data_path = run_dir / DATA_FILE
    write_data(data_path, recs, held)
    progress(f"fitting the model to {len(train)} maneuvers ({len(test)} held out)")
    fit = fit_model(recs[: len(train)], recs[len(train):], prior=prior_model(), accel_ff=accel_ff, source=f"fit: {kind}")
    model_path = run_dir / MODEL_FILE
    doc = {"backend": kind, "accel_ff": accel_ff, "telemetry_hz": telemetry_hz,
           "speedup": 1.0 if in_process else speedup, "data": DATA_FILE, **fit.to_dict()}
    model_path.write_text(json.dumps(doc, indent=2) + "\n")
    return IdentifyResult(kind, str(run_dir), str(model_path), str(data_path), fit, flight_s)
