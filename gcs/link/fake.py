"""An in-process :class:`~gcs.link.base.VehicleLink` for tests: a kinematic point mass that
keeps ArduCopter's rules (arm only when healthy and in GUIDED, land disarms). Fleet ENU frame."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.errors import VehicleError, VehicleTimeout
from gcs.link.base import Telemetry, statustext_suffix, vec3

# --------------------------------------------------------------------------------------------
# Fake implementation for tests
# --------------------------------------------------------------------------------------------
@dataclass
class FakeVehicleModel:
    """Behaviour knobs of a FakeLink (times in [s] of the fake's clock, speeds in [m/s])."""

    ready_after_s: float = 0.5
    arm_refusal: str | None = None      # e.g. "PreArm: Need Position Estimate": never arms
    climb_mps: float = 3.0
    speed_mps: float = 5.0
    land_mps: float = 1.5
    unresponsive: bool = False          # operations never complete (for timeout tests)


class FakeLink:
    """A VehicleLink with a kinematic point mass, ArduCopter-like rules, no MAVLink.

    Rules kept from the real thing: arming refused (with a PreArm STATUSTEXT) until healthy;
    arming only in GUIDED; takeoff only when armed; setpoints ignored on the ground; land
    disarms on touchdown. Time runs at ``speedup`` x wall time.
    """

    def __init__(self, name: str, sysid: int, home_enu_m=(0.0, 0.0, 0.0), *,
                 model: FakeVehicleModel | None = None, speedup: float = 10.0) -> None:
        self.name = name
        self.sysid = sysid
        self.model = model or FakeVehicleModel()
        self.speedup = speedup
        self.home_enu_m = vec3(home_enu_m, "home_enu_m")
        self.pos_enu_m = self.home_enu_m.copy()
        self.vel_enu_mps = np.zeros(3)
        self.mode = "STABILIZE"
        self.armed = False
        self.target_enu_m: np.ndarray | None = None
        self.target_vel_enu_mps = np.zeros(3)
        self.landing = False
        self.statustexts: list[str] = []
        self.setpoints: list[tuple[np.ndarray, np.ndarray]] = []
        self.calls: list[str] = []
        self._t0 = time.monotonic()
        self._t_last = self._t0
        self.closed = False

    def _now(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup

    def _step(self) -> None:
        t = time.monotonic()
        dt = (t - self._t_last) * self.speedup
        self._t_last = t
        if not self.armed or dt <= 0:
            self.vel_enu_mps = np.zeros(3)
            return
        if self.landing:
            z = max(self.home_enu_m[2], self.pos_enu_m[2] - self.model.land_mps * dt)
            self.vel_enu_mps = np.array([0.0, 0.0, -self.model.land_mps])
            self.pos_enu_m[2] = z
            if z <= self.home_enu_m[2] + 1e-6:
                self.armed, self.landing, self.mode = False, False, "LAND"
                self.vel_enu_mps = np.zeros(3)
                self.statustexts.append("Disarming motors")
            return
        if self.target_enu_m is not None:
            err = self.target_enu_m - self.pos_enu_m
            dist = float(np.linalg.norm(err))
            speed = self.model.climb_mps if abs(err[2]) > np.linalg.norm(err[:2]) else self.model.speed_mps
            step = min(dist, speed * dt)
            if dist > 1e-9:
                self.pos_enu_m = self.pos_enu_m + err / dist * step
                self.vel_enu_mps = err / dist * (step / dt)
            else:
                self.vel_enu_mps = np.zeros(3)

    def telemetry(self) -> Telemetry:
        self._step()
        healthy = self._now() >= self.model.ready_after_s
        return Telemetry(self.name, self.sysid, self.pos_enu_m.copy(), self.vel_enu_mps.copy(),
                         mode=self.mode, armed=self.armed,
                         in_air=bool(self.armed and self.pos_enu_m[2] > self.home_enu_m[2] + 0.2),
                         health_local_ok=healthy, health_global_ok=healthy, health_home_ok=healthy,
                         armable=healthy and self.model.arm_refusal is None,
                         rel_alt_m=float(self.pos_enu_m[2] - self.home_enu_m[2]),
                         last_statustext=self.statustexts[-1] if self.statustexts else "",
                         t_s=time.monotonic())

    async def _until(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            self._step()
            if not self.model.unresponsive and cond():
                return
            if time.monotonic() > deadline:
                raise VehicleTimeout(f"{self.name}: {what} not reached within {timeout_s:g} s"
                                     + statustext_suffix(self))
            await asyncio.sleep(0.01)

    async def wait_healthy(self, timeout_s: float = 60.0) -> None:
        self.calls.append("wait_healthy")
        await self._until(lambda: self.telemetry().healthy, timeout_s, "health (position estimate and home)")

    async def set_guided(self, timeout_s: float = 5.0) -> None:
        self.calls.append("set_guided")
        await self._until(lambda: True, timeout_s, "mode GUIDED")
        self.mode = "GUIDED"

    async def arm(self, timeout_s: float = 30.0) -> None:
        self.calls.append("arm")
        deadline = time.monotonic() + timeout_s
        while True:
            tel = self.telemetry()
            if self.model.arm_refusal:
                self.statustexts.append(self.model.arm_refusal)
            elif not tel.healthy:
                self.statustexts.append("PreArm: Need Position Estimate")
            elif self.mode == "BRAKE":
                self.statustexts.append("Arm: BRAKE mode not armable")
            elif not self.model.unresponsive:
                self.armed = True
                return
            if time.monotonic() > deadline:
                raise VehicleTimeout(f"{self.name}: not armed within {timeout_s:g} s (COMMAND_DENIED)"
                                     + statustext_suffix(self))
            await asyncio.sleep(0.02)

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        self.calls.append("takeoff")
        if not self.armed:
            raise VehicleError(f"{self.name}: takeoff refused (COMMAND_DENIED)" + statustext_suffix(self))
        self.mode = "GUIDED"
        self.target_enu_m = self.home_enu_m + np.array([0.0, 0.0, alt_m])
        await self._until(lambda: self.pos_enu_m[2] >= self.home_enu_m[2] + alt_m - 0.5, timeout_s,
                          f"takeoff altitude {alt_m:.1f} m")

    async def set_position_velocity_enu(self, pos_enu_m, vel_enu_mps=(0.0, 0.0, 0.0),
                                        yaw_deg: float | None = None, accel_enu_mps2=None) -> None:
        pos, vel = vec3(pos_enu_m, "pos_enu_m"), vec3(vel_enu_mps, "vel_enu_mps")
        self.setpoints.append((pos, vel))
        self._step()
        # ArduCopter: position targets do nothing while landed, and only act in GUIDED.
        if self.armed and self.mode == "GUIDED" and self.pos_enu_m[2] > self.home_enu_m[2] + 0.2:
            self.target_enu_m, self.target_vel_enu_mps = pos, vel

    async def hold(self) -> None:
        self.calls.append("hold")
        await self.set_position_velocity_enu(self.pos_enu_m.copy())

    async def land(self, timeout_s: float = 60.0) -> None:
        self.calls.append("land")
        if self.armed:
            self.mode, self.landing = "LAND", True
        await self._until(lambda: not self.armed, timeout_s, "landed and disarmed")

    async def disarm(self, timeout_s: float = 5.0) -> None:
        self.calls.append("disarm")
        self.armed = False

    async def close(self) -> None:
        self.closed = True
