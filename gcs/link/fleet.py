"""Fleet operations: one operation run over N :class:`~gcs.link.base.VehicleLink` in parallel;
a timeout or refusal names the vehicle and its last STATUSTEXT (:class:`FleetError` carries every
per-vehicle failure). Targets in the fleet ENU frame [m]."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Awaitable, Callable, Iterable, Sequence, TypeVar

import numpy as np

from core.errors import ConfigError, VehicleError, VehicleTimeout
from core.frames import FleetFrame, GeoPoint
from gcs.link.base import LinkConfig, Telemetry, VehicleLink, statustext_suffix
from gcs.link.mavsdk import MavsdkLink

T = TypeVar("T")

# --------------------------------------------------------------------------------------------
# Fleet operations
# --------------------------------------------------------------------------------------------
class FleetError(VehicleError):
    """An operation failed on some vehicles: ``failures`` maps vehicle index → exception."""

    def __init__(self, op: str, failures: dict[int, BaseException], n: int) -> None:
        self.op = op
        self.failures = failures
        first = "; ".join(str(e) for e in list(failures.values())[:3])
        more = f" (+{len(failures) - 3} more)" if len(failures) > 3 else ""
        super().__init__(f"{op} failed on {len(failures)} of {n} vehicles: {first}{more}")


@dataclass(frozen=True)
class ArrivalReport:
    """How close a vehicle got to its ENU target: error [m], speed at the end [m/s], time [s]."""

    name: str
    target_enu_m: tuple[float, float, float]
    error_m: float
    speed_mps: float
    elapsed_s: float
    arrived: bool


class Fleet:
    """N vehicle links, operations run on all of them in parallel."""

    def __init__(self, links: Sequence[VehicleLink]) -> None:
        if not links:
            raise ConfigError("a fleet needs at least 1 vehicle link")
        self.links = list(links)
        #: vehicle index → why it is lost (its process died, ...); ops on it fail at once.
        self.lost: dict[int, str] = {}
        self._lost_events: dict[int, asyncio.Event] = {}
        self._loop: asyncio.AbstractEventLoop | None = None

    def _lost_event(self, i: int) -> asyncio.Event:
        if i not in self._lost_events:
            self._lost_events[i] = asyncio.Event()
            if i in self.lost:
                self._lost_events[i].set()
        return self._lost_events[i]

    def mark_lost(self, i: int, reason: str) -> None:
        """Declare vehicle ``i`` lost (thread-safe): its running and future operations fail with
        ``reason`` at once instead of waiting for their timeouts. Used by the process watcher."""
        def apply() -> None:
            self.lost[i] = reason
            self._lost_event(i).set()

        loop = self._loop
        if loop is not None and loop.is_running():
            try:
                if asyncio.get_running_loop() is loop:
                    apply()
                    return
            except RuntimeError:
                pass
            loop.call_soon_threadsafe(apply)
        else:
            self.lost[i] = reason

    @property
    def n(self) -> int:
        return len(self.links)

    @classmethod
    async def connect(cls, ports: Sequence[int], fleet_origin: GeoPoint | FleetFrame, *,
                      names: Sequence[str] | None = None, timeout_s: float = 30.0,
                      config: LinkConfig | None = None) -> "Fleet":
        """Connect MAVSDK links to every port in parallel; on any failure closes all and raises."""
        names = list(names) if names else [f"vehicle {i} (port {p})" for i, p in enumerate(ports)]
        results = await asyncio.gather(
            *(MavsdkLink.connect(p, fleet_origin, name=nm, timeout_s=timeout_s, config=config)
              for p, nm in zip(ports, names)), return_exceptions=True)
        failures = {i: r for i, r in enumerate(results) if isinstance(r, BaseException)}
        if failures:
            await asyncio.gather(*(r.close() for r in results if isinstance(r, MavsdkLink)), return_exceptions=True)
            for exc in failures.values():
                if not isinstance(exc, Exception):
                    raise exc
            raise FleetError("connect", failures, len(ports))
        return cls(results)  # type: ignore[arg-type]

    async def each(self, op: str, fn: Callable[[int, VehicleLink], Awaitable[T]], timeout_s: float,
                   indices: Iterable[int] | None = None) -> list[T | None]:
        """Run ``fn(i, link)`` on the selected vehicles in parallel, each within ``timeout_s``.

        Raises FleetError listing every vehicle that failed or timed out (a timeout names the
        vehicle and its last STATUSTEXT); the others' work is complete when it is raised.
        """
        idx = list(range(self.n)) if indices is None else list(indices)
        self._loop = asyncio.get_running_loop()

        async def one(i: int):
            link = self.links[i]
            if i in self.lost:
                raise VehicleError(f"{link.name}: lost ({self.lost[i]})")
            work = asyncio.ensure_future(asyncio.wait_for(fn(i, link), timeout_s))
            lost = asyncio.ensure_future(self._lost_event(i).wait())
            try:
                await asyncio.wait({work, lost}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                lost.cancel()
                if not work.done():
                    work.cancel()
                    await asyncio.gather(work, return_exceptions=True)
            if work.cancelled() or not work.done():
                raise VehicleError(f"{link.name}: lost during {op} ({self.lost.get(i, 'unknown')})")
            try:
                return work.result()
            except VehicleTimeout:
                raise  # the link's own, more precise timeout (TimeoutError is asyncio's too)
            except asyncio.TimeoutError:
                raise VehicleTimeout(f"{link.name}: {op} did not finish within {timeout_s:g} s"
                                     + statustext_suffix(link)) from None

        results = await asyncio.gather(*(one(i) for i in idx), return_exceptions=True)
        out: list[T | None] = [None] * self.n
        failures: dict[int, BaseException] = {}
        for i, r in zip(idx, results):
            if isinstance(r, BaseException):
                if not isinstance(r, Exception):  # CancelledError/KeyboardInterrupt: propagate
                    raise r
                failures[i] = r
            else:
                out[i] = r
        if failures:
            raise FleetError(op, failures, len(idx))
        return out

    def telemetry(self) -> list[Telemetry]:
        return [link.telemetry() for link in self.links]

    async def wait_healthy(self, timeout_s: float = 90.0) -> None:
        await self.each("wait for health", lambda i, l: l.wait_healthy(timeout_s), timeout_s + 5.0)

    async def set_guided(self, timeout_s: float = 10.0) -> None:
        await self.each("set GUIDED", lambda i, l: l.set_guided(timeout_s), timeout_s + 2.0)

    async def arm(self, timeout_s: float = 30.0) -> None:
        await self.each("arm", lambda i, l: l.arm(timeout_s), timeout_s + 2.0)

    async def takeoff(self, alt_m: float | Sequence[float], timeout_s: float = 45.0) -> None:
        alts = [float(alt_m)] * self.n if np.isscalar(alt_m) else [float(a) for a in alt_m]  # type: ignore[arg-type]
        await self.each("takeoff", lambda i, l: l.takeoff(alts[i], timeout_s), timeout_s + 2.0)

    async def goto_enu(self, targets_enu_m, *, speed_mps: float = 2.0, tolerance_m: float = 0.5,
                       settle_speed_mps: float = 0.3, timeout_s: float = 60.0,
                       rate_hz: float = 10.0, time_scale: float = 1.0) -> list[ArrivalReport]:
        """Fly every vehicle in a straight line to its ENU target with position+velocity setpoints.

        The setpoint moves along the line at ``speed_mps`` carrying that velocity as feed-forward;
        the final setpoint is the target with velocity 0 (feed-forward velocity at a fixed
        target would overshoot it). Arrival: within ``tolerance_m`` and slower than
        ``settle_speed_mps``. ``time_scale`` is vehicle seconds per wall second (a simulator's
        speedup): speeds are in the vehicle's time, the setpoint ramp advances that much faster.
        ``timeout_s`` is wall time. Returns one report per vehicle; raises FleetError on timeouts.
        """
        if not 0.0 < time_scale <= 100.0:
            raise ConfigError(f"time_scale must be in (0, 100], got {time_scale}")
        targets = np.asarray(targets_enu_m, dtype=float)
        if targets.shape != (self.n, 3) or not np.all(np.isfinite(targets)):
            raise ConfigError(f"targets must be ({self.n}, 3) finite ENU metres, got shape {targets.shape}")
        if not 0.1 <= speed_mps <= 20.0:
            raise ConfigError(f"speed must be in 0.1..20 m/s, got {speed_mps}")
        period_s = 1.0 / rate_hz

        async def fly(i: int, link: VehicleLink) -> ArrivalReport:
            t0 = time.monotonic()
            start = link.telemetry().pos_enu_m
            if not np.all(np.isfinite(start)):
                raise VehicleError(f"{link.name}: position unknown, cannot fly" + statustext_suffix(link))
            goal = targets[i]
            delta = goal - start
            dist = float(np.linalg.norm(delta))
            direction = delta / dist if dist > 1e-9 else np.zeros(3)
            duration = dist / speed_mps
            while True:
                t = (time.monotonic() - t0) * time_scale
                if t < duration:
                    await link.set_position_velocity_enu(start + direction * speed_mps * t, direction * speed_mps)
                else:
                    await link.set_position_velocity_enu(goal, (0.0, 0.0, 0.0))
                    tel = link.telemetry()
                    err = float(np.linalg.norm(tel.pos_enu_m - goal))
                    spd = float(np.linalg.norm(tel.vel_enu_mps))
                    if err <= tolerance_m and spd <= settle_speed_mps:
                        return ArrivalReport(link.name, tuple(goal), err, spd, time.monotonic() - t0, True)
                    if time.monotonic() - t0 > timeout_s:
                        raise VehicleTimeout(f"{link.name}: not at {np.round(goal, 2).tolist()} within "
                                             f"{timeout_s:g} s (off by {err:.2f} m, moving {spd:.2f} m/s)"
                                             + statustext_suffix(link))
                await asyncio.sleep(period_s)

        return await self.each("go to ENU targets", fly, timeout_s + 5.0)  # type: ignore[return-value]

    async def hold(self) -> None:
        await self.each("hold", lambda i, l: l.hold(), 10.0)

    async def land(self, timeout_s: float = 90.0) -> None:
        await self.each("land", lambda i, l: l.land(timeout_s), timeout_s + 2.0)

    async def disarm(self) -> None:
        await self.each("disarm", lambda i, l: l.disarm(), 10.0)

    async def land_all(self, timeout_s: float = 90.0, indices: Iterable[int] | None = None) -> dict[int, BaseException]:
        """Best effort: land every armed vehicle (used after a failure); returns what failed."""
        idx = list(range(self.n)) if indices is None else list(indices)
        armed = [i for i in idx if i not in self.lost and self.links[i].telemetry().armed]
        try:
            await self.each("land", lambda i, l: l.land(timeout_s), timeout_s + 2.0, indices=armed)
        except FleetError as exc:
            return exc.failures
        return {}

    async def close(self) -> None:
        await asyncio.gather(*(link.close() for link in self.links), return_exceptions=True)
