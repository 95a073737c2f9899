"""The agent's vehicle link: :class:`MavsdkAgentLink` over ``gcs.link.mavsdk`` (MAVSDK), and
:class:`FakeAgentLink`, a point-mass vehicle for tests (``fake://x,y,z`` URLs).

Both implement :class:`gcs.live.agent.AgentLink`. Positions and velocities are in the fleet ENU frame
([m], [m/s]); the MAVSDK link converts to the vehicle's own local NED in ``core.frames`` (through
``gcs.link.mavsdk``). Telemetry is stamped with the mission clock on arrival.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from core.config import LIVE
from core.errors import GcsError
from gcs.live.agent_config import AgentConfig
from gcs.live.clock import MissionClock


@dataclass
class Telemetry:
    """Latest own telemetry in the fleet frame, stamped with the mission clock [s]."""

    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    mode: str = ""
    armed: bool = False
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_m: float = math.nan
    time_boot_ms: int | None = None


class AgentLink(Protocol):
    """What the agent needs from a vehicle link (``gcs.link.base.VehicleLink`` adapted by
    :func:`make_link`)."""

    async def start(self, timeout_wall_s: float) -> None: ...
    async def takeoff(self, alt_m: float) -> None: ...
    async def take_over(self) -> None: ...
    async def start_offboard(self, pos_enu_m: np.ndarray) -> None: ...
    async def setpoint(self, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray,
                       accel_enu_mps2: np.ndarray | None = None) -> None: ...
    async def hold(self) -> None: ...
    async def land(self) -> None: ...
    def telemetry(self) -> Telemetry | None: ...
    def last_wall_s(self) -> float: ...
    def caught_up(self) -> bool: ...
    async def close(self) -> None: ...


def make_link(cfg: AgentConfig, clock: MissionClock):
    """The link for ``cfg.link_url``: ``fake://X,Y`` → :class:`FakeAgentLink` at ENU (X, Y, 0),
    anything else → :class:`MavsdkAgentLink`."""
    if cfg.link_url.startswith("fake://"):
        x, y = (float(v) for v in cfg.link_url[len("fake://"):].split(",")[:2])
        return FakeAgentLink(np.array([x, y, 0.0]), clock, origin=cfg.origin)
    return MavsdkAgentLink(cfg, clock)


class FakeAgentLink:
    """A point mass that behaves like ArduCopter in GUIDED on the subset the agent uses:
    takeoff climbs vertically at 2.5 m/s; position+velocity setpoints are tracked with velocity
    feed-forward and a P gain, speed and acceleration limited; landing descends at 1 m/s.
    ``kill()`` makes it fall silent (telemetry stops), like a dead simulator."""

    def __init__(self, pos_enu_m: np.ndarray, clock: MissionClock, rate_hz: float = 20.0,
                 origin: tuple[float, float, float] | None = None) -> None:
        from core.frames import FleetFrame, GeoPoint

        self.frame = FleetFrame(GeoPoint(*origin)) if origin else None
        self.clock = clock
        self.pos = np.asarray(pos_enu_m, float).copy()
        self.vel = np.zeros(3)
        self.mode = "STABILIZE"
        self.armed = False
        self.rate_hz = rate_hz
        self.sp: tuple[np.ndarray, np.ndarray] | None = None
        self.takeoff_alt: float | None = None
        self.dead = False
        self._tel: Telemetry | None = None
        self._last_wall = time.time()
        self._task: asyncio.Task | None = None
        self.setpoints = 0

    async def start(self, timeout_wall_s: float) -> None:
        self._task = asyncio.create_task(self._sim())
        await asyncio.sleep(0)

    async def _sim(self) -> None:
        t_prev = self.clock()
        while not self.dead:
            await asyncio.sleep(self.clock.wall_period(1.0 / self.rate_hz))
            t = self.clock()
            dt = max(t - t_prev, 1e-4)
            t_prev = t
            # sub-steps of at most 50 ms: after a stall of this process the point mass has flown
            # its last setpoint meanwhile (an autopilot runs on its own), not a straight line
            n_sub = max(1, math.ceil(dt / 0.05))
            for _ in range(n_sub):
                self._step(dt / n_sub)
            geo = self.frame.geodetic_from_enu(self.pos) if self.frame else None
            self._tel = Telemetry(t, self.pos.copy(), self.vel.copy(), self.mode, self.armed,
                                  *(geo.as_tuple() if geo else (math.nan,) * 3))
            self._last_wall = time.time()

    def _step(self, dt: float) -> None:
        if not self.armed:
            self.vel[:] = 0
            return
        if self.mode == "LAND":
            v_des = np.array([0.0, 0.0, -1.0])
        elif self.sp is not None and self.mode == "GUIDED":
            p_sp, v_sp = self.sp
            v_des = v_sp + 1.0 * (p_sp - self.pos)
        elif self.takeoff_alt is not None:
            v_des = np.array([0.0, 0.0, float(np.clip(self.takeoff_alt - self.pos[2], -2.5, 2.5))])
        else:
            v_des = np.zeros(3)
        sp = np.linalg.norm(v_des[:2])
        if sp > 5.0:
            v_des[:2] *= 5.0 / sp
        v_des[2] = np.clip(v_des[2], -1.5, 2.5)
        dv = np.clip(v_des - self.vel, -3.0 * dt, 3.0 * dt)
        self.vel = self.vel + dv
        self.pos = self.pos + self.vel * dt
        if self.pos[2] <= 0.0:
            self.pos[2] = 0.0
            self.vel[2] = max(self.vel[2], 0.0)
            if self.mode == "LAND":
                self.armed = False

    async def takeoff(self, alt_m: float) -> None:
        self.mode, self.armed, self.takeoff_alt = "GUIDED", True, float(alt_m)

    async def take_over(self) -> None:
        self.mode = "GUIDED"

    async def start_offboard(self, pos_enu_m: np.ndarray) -> None:
        self.sp = (np.asarray(pos_enu_m, float), np.zeros(3))

    async def setpoint(self, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray,
                       accel_enu_mps2: np.ndarray | None = None) -> None:
        # the point mass tracks position and velocity only: acceleration feed-forward is ignored
        if self.dead:
            return
        self.sp = (np.asarray(pos_enu_m, float).copy(), np.asarray(vel_enu_mps, float).copy())
        self.setpoints += 1

    async def hold(self) -> None:
        self.sp = (self.pos.copy(), np.zeros(3))

    async def land(self) -> None:
        self.mode = "LAND"

    def telemetry(self) -> Telemetry | None:
        return self._tel

    def last_wall_s(self) -> float:
        return self._last_wall

    def caught_up(self) -> bool:
        """Always: the point mass runs in this process and queues nothing while it stalls."""
        return True

    def kill(self) -> None:
        self.dead = True

    async def close(self) -> None:
        self.dead = True
        if self._task:
            self._task.cancel()


class MavsdkAgentLink:
    """The agent's link over ``gcs.link.mavsdk.MavsdkLink`` (see that module for the ArduPilot/MAVSDK
    quirks it handles: telemetry rates, GUIDED, arm → takeoff → first setpoint → offboard start).

    Telemetry is read on demand from the link's cache; its ``time.monotonic()`` stamp is mapped to
    the mission clock, so no polling task is needed."""

    def __init__(self, cfg: AgentConfig, clock: MissionClock) -> None:
        self.cfg = cfg
        self.clock = clock
        self.link: Any = None
        #: the vehicle's GUID_TIMEOUT before the agent set its own [s], put back at close
        self.guid_timeout_restore_s: float | None = None
        self._started_wall = time.time()
        scheme, _, rest = cfg.link_url.partition("://")
        host, _, port = rest.rpartition(":")
        # a loopback TCP vehicle by port (as we start them); anything else by its URL
        self.url = None if scheme == "tcpout" and host.startswith("127.") else cfg.link_url
        self.host = host if self.url is None else "127.0.0.1"
        self.port = int(port) if port.isdigit() else 0

    async def start(self, timeout_wall_s: float) -> None:
        from gcs.link.mavsdk import MavsdkLink
        from core.frames import GeoPoint

        self._started_wall = time.time()
        self.link = await MavsdkLink.connect(self.port, GeoPoint(*self.cfg.origin), name=f"vehicle {self.cfg.vehicle_id}",
                                             timeout_s=min(30.0, timeout_wall_s), host=self.host, url=self.url)
        await self.link.wait_healthy(timeout_wall_s)
        # a frozen computer's vehicle must stop its target when the planners assume it does
        # (core.config.DegradeConfig.frozen_run_s); VehicleError naming the parameter if refused.
        # The vehicle's own value is put back when the agent closes (a vehicle this tool did not
        # start keeps its settings)
        try:
            before = await self.link.get_param_float("GUID_TIMEOUT")
        except GcsError:
            before = None  # unread: set it all the same, nothing to put back
        if before is None or abs(before - LIVE.guid_timeout_s) > 1e-6:
            await self.link.set_param_float("GUID_TIMEOUT", LIVE.guid_timeout_s)
            self.guid_timeout_restore_s = before

    def _tel(self):
        return None if self.link is None else self.link.telemetry()

    def telemetry(self) -> Telemetry | None:
        tel = self._tel()
        if tel is None or not tel.t_s or not np.all(np.isfinite(tel.pos_enu_m)):
            return None
        age_wall = max(time.monotonic() - tel.t_s, 0.0)
        return Telemetry(self.clock() - age_wall * self.clock.speedup, np.asarray(tel.pos_enu_m, float),
                         np.nan_to_num(np.asarray(tel.vel_enu_mps, float)), tel.mode, tel.armed,
                         tel.lat_deg, tel.lon_deg, tel.alt_amsl_m)

    def caught_up(self) -> bool:
        """Whether the telemetry is live again, not a backlog queued while this process stalled
        (``MavsdkLink.local_streaming``)."""
        return self.link is not None and self.link.local_streaming(self.clock.speedup)

    def last_wall_s(self) -> float:
        tel = self._tel()
        if tel is None or not tel.t_s:
            return self._started_wall
        return time.time() - max(time.monotonic() - tel.t_s, 0.0)

    async def takeoff(self, alt_m: float) -> None:
        """Arm and take off to fleet ENU altitude ``alt_m`` [m] (ArduCopter's take-off altitude
        is above the vehicle's home, which need not be at the fleet origin's altitude)."""
        from core.frames import FleetFrame, GeoPoint

        link = self.link
        home = link.home
        home_z = 0.0 if home is None else float(FleetFrame(GeoPoint(*self.cfg.origin)).enu_from_geodetic(home)[2])
        await link.set_guided(timeout_s=10.0)
        await link.arm(timeout_s=max(30.0, self.cfg.healthy_timeout_wall_s))
        await link.takeoff(max(float(alt_m) - home_z, 1.0),
                           timeout_s=self.clock.wall_period(self.cfg.takeoff_timeout_s) + 5.0)

    async def take_over(self) -> None:
        """An airborne vehicle: GUIDED, holding where it is (the agent's first setpoint follows)."""
        await self.link.set_guided(timeout_s=10.0)

    async def start_offboard(self, pos_enu_m: np.ndarray) -> None:
        await self.link.set_position_velocity_enu(pos_enu_m, (0.0, 0.0, 0.0))

    async def setpoint(self, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray,
                       accel_enu_mps2: np.ndarray | None = None) -> None:
        await self.link.set_position_velocity_enu(pos_enu_m, vel_enu_mps, accel_enu_mps2=accel_enu_mps2)

    async def hold(self) -> None:
        await self.link.hold()

    async def land(self) -> None:
        # as long as ArduCopter's LAND takes from this height (two minutes at least)
        wait_s = max(120.0, LIVE.land_wait_s(self.link.telemetry().rel_alt_m))
        await self.link.land(timeout_s=self.clock.wall_period(wait_s) + 5.0)

    async def close(self) -> None:
        if self.link is not None:
            if self.guid_timeout_restore_s is not None:
                value, self.guid_timeout_restore_s = self.guid_timeout_restore_s, None
                try:
                    await self.link.set_param_float("GUID_TIMEOUT", value, timeout_s=1.0)
                except GcsError:
                    pass  # a dead link: the vehicle keeps 1 s (said in docs/architecture.md)
            await self.link.close()
