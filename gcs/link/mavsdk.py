"""The fleet link: one MAVSDK connection per vehicle, and fleet operations over all of them.

* :class:`VehicleLink` is the small interface everything above (smoke test, DMPC agents,
  transform orchestrator) talks to. Positions and velocities are in the **fleet ENU frame**
  ([m], [m/s]); conversion to each vehicle's local NED happens in :mod:`core.frames` only.
* :class:`MavsdkLink` implements it with the ``mavsdk`` 4.x native binding (``mavsdk.asyncio``):
  one ``Mavsdk`` instance per vehicle (usable standalone in an agent process:
  ``link = await MavsdkLink.connect(port, fleet_origin)``).
* Telemetry arrives on MAVSDK's callback thread and is only stored there (one tuple per
  stream, replaced whole); setpoints go through the binding's synchronous Offboard call, which
  queues the message and returns. Neither wakes the event loop per message, which with many
  links in one agent host was most of the link's cost.
* :class:`FakeLink` implements it in-process (kinematic point mass) for tests of the logic above.
* :class:`Fleet` runs an operation over N links in parallel; a timeout or refusal names the
  vehicle and its last STATUSTEXT (:class:`FleetError` carries every per-vehicle failure).

ArduCopter + MAVSDK facts this code follows (/work/shared/ardupilot-sitl-facts.md):

* A fresh link gets only HEARTBEAT and STATUSTEXT: telemetry must be requested
  (``set_rate_*``), else health stays False and positions never arrive.
* Working order: GUIDED → arm → takeoff → reach altitude → first setpoint → ``offboard.start()``.
  After the first setpoint MAVSDK re-sends it at 20 Hz forever, which would override a takeoff
  (the copter stays down and auto-disarms), so no setpoint is sent before the takeoff is done.
* Offboard for ArduPilot is GUIDED (telemetry shows it as ``FlightMode.OFFBOARD``).
* Velocity in a position+velocity target is feed-forward: the last setpoint of a move carries
  velocity 0 at the target (else the copter overshoots).
* After a landing, ``action.arm()`` switches to BRAKE, which ArduPilot refuses to arm in: set
  GUIDED explicitly before every arm.
* MAVSDK errors carry ``e.result`` (an enum).
* SERIAL0 (TCP 5760+10·i) takes ONE client at a time, on ArduPilot SITL and the embedded
  simulator alike; SERIAL1 (port + 2) opens once SERIAL0 has had a client. Two processes that
  both need a vehicle (an orchestrator and that vehicle's agent) either hand SERIAL0 over (close
  one link, then connect the other) or use port and port + 2. Message intervals are per port:
  every link requests its own (this class does, in ``connect``).
* A vehicle left in GUIDED with a position target holds it when its link closes (no timeout
  applies to position targets), so a hand-over between processes is safe in the air.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import json
import logging
import math
import time
from typing import Callable

import numpy as np

from core.errors import ConfigError, VehicleError, VehicleTimeout
from core.frames import FleetFrame, GeoPoint, VehicleFrame, enu_from_ned_vector
from gcs.link.base import LinkConfig, Telemetry, statustext_suffix, vec3



#: ArduCopter custom_mode numbers (HEARTBEAT.custom_mode) → names.
COPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER",
                6: "RTL", 7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP",
                15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB",
                20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG",
                25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE"}
GUIDED_MODE = 4
#: MAVSDK's FlightMode names as ArduCopter calls them (fallback when no HEARTBEAT was parsed).
_MAVSDK_MODE_NAMES = {"OFFBOARD": "GUIDED", "HOLD": "BRAKE", "STABILIZED": "STABILIZE",
                      "RETURN_TO_LAUNCH": "RTL", "MISSION": "AUTO", "ALTCTL": "ALT_HOLD",
                      "POSCTL": "POSHOLD", "LAND": "LAND", "ACRO": "ACRO"}
MAV_CMD_DO_SET_MODE = 176
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


# --------------------------------------------------------------------------------------------
# MAVSDK implementation
# --------------------------------------------------------------------------------------------
_EXECUTOR_LOOPS: "set[int]" = set()
_LOG_HOOKED = False
log = logging.getLogger("gcs.link.fleet")
mavsdk_log = logging.getLogger("gcs.mavsdk")


def route_mavsdk_logs() -> None:
    """Send MAVSDK's C++ log lines to the ``gcs.mavsdk`` logger instead of stdout.

    MAVSDK prints every debug line (each STATUSTEXT, each component discovered) to stdout by
    default, which would mix with ``--json`` output and progress bars. Warnings and errors are
    kept (logged at WARNING/ERROR), debug/info lines at DEBUG.
    """
    global _LOG_HOOKED
    if _LOG_HOOKED:
        return
    from mavsdk import LogLevel, log_subscribe

    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.DEBUG,
              LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}

    def on_log(level, message, file, line) -> bool:
        lvl = levels.get(level, logging.DEBUG)
        if mavsdk_log.isEnabledFor(lvl):
            mavsdk_log.log(lvl, "%s", message)
        return True  # suppress MAVSDK's own printing

    log_subscribe(on_log)
    _LOG_HOOKED = True


def ensure_executor(max_workers: int = 64) -> None:
    """Give the running loop a default executor large enough for many MAVSDK links.

    ``mavsdk.asyncio`` runs every blocking call (commands waiting for their ACK, set_rate_*)
    in the loop's default executor; the stock one has min(32, cpus+4) = 6 threads here, which
    would serialise 13 vehicles' commands. Called by :meth:`MavsdkLink.connect`.
    """
    loop = asyncio.get_running_loop()
    if id(loop) not in _EXECUTOR_LOOPS:
        loop.set_default_executor(concurrent.futures.ThreadPoolExecutor(max_workers, thread_name_prefix="mavsdk"))
        _EXECUTOR_LOOPS.add(id(loop))


def _sync_plugin(async_plugin):
    """The synchronous plugin inside one of ``mavsdk.asyncio``'s wrappers (its ``_plugin``; the
    wrappers are thin over it in mavsdk 4.x). ConfigError naming the wrapper when a version
    of the binding no longer has it."""
    plugin = getattr(async_plugin, "_plugin", None)
    if plugin is None:
        raise ConfigError(f"this mavsdk binding's {type(async_plugin).__name__} has no synchronous plugin "
                          "(_plugin): formation-gcs needs mavsdk 4.x")
    return plugin


class MavsdkLink:
    """A VehicleLink over MAVSDK: ``tcpout://127.0.0.1:PORT``, one Mavsdk instance per vehicle."""

    def __init__(self, name: str, port: int, frame: FleetFrame, config: LinkConfig) -> None:
        self.name = name
        self.port = port
        self.sysid = 0
        self.frame = frame
        self.config = config
        self.vehicle_frame: VehicleFrame | None = None
        self._mavsdk = None
        self._system = None
        self._telemetry = None
        self._action = None
        self._offboard = None
        self._direct = None
        self._offboard_started = False
        self._closed = False
        # telemetry cache, written by MAVSDK's callback thread (see _start_plugins): each stream
        # is one tuple, replaced whole, so a reader on the loop never sees half an update
        #: LOCAL_POSITION_NED: (pos [m, NED], vel [m/s, NED], received [s, monotonic], gap to the
        #: update before [s]), None until heard
        self._local: tuple[np.ndarray, np.ndarray, float, float] | None = None
        #: GLOBAL_POSITION_INT: (lat, lon [deg], amsl, relative alt [m], received [s, monotonic])
        self._global_t: tuple[float, float, float, float, float] | None = None
        self._subscriptions: list[tuple[Callable[[object], None], object]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._home: GeoPoint | None = None
        self._mode = ""
        self._mode_from_heartbeat = False
        self._armed = False
        self._in_air = False
        self._health = (False, False, False, False)  # local, global, home, armable
        self.statustexts: collections.deque[str] = collections.deque(maxlen=20)
        self._events = asyncio.Event()

    # -- connection ---------------------------------------------------------------------------
    @classmethod
    async def connect(cls, port: int, fleet_origin: GeoPoint | FleetFrame, *, name: str | None = None,
                      timeout_s: float = 30.0, config: LinkConfig | None = None,
                      host: str = "127.0.0.1", url: str | None = None) -> "MavsdkLink":
        """Connect to the autopilot on TCP ``host:port`` (or any MAVSDK connection ``url``:
        ``tcpout://``, ``udpin://``, ``serial://``) and request telemetry.

        Raises VehicleTimeout (naming the port) if no autopilot heartbeat arrives in time.
        """
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError

        if url is None and not host.startswith("127."):
            raise ConfigError(f"only loopback vehicles are supported by port, got host {host} (pass a url)")
        address = url or f"tcpout://{host}:{port}"
        ensure_executor()
        route_mavsdk_logs()
        frame = fleet_origin if isinstance(fleet_origin, FleetFrame) else FleetFrame(fleet_origin)
        link = cls(name or f"vehicle on {address}", port, frame, config or LinkConfig())
        link._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            try:
                await link._mavsdk.add_any_connection(address)
            except MavsdkConnectionError as exc:
                raise VehicleError(f"{link.name}: cannot connect to {address}: {exc}") from None
            system = await link._mavsdk.first_autopilot(timeout_s)
            if system is None:
                raise VehicleTimeout(f"{link.name}: no autopilot heartbeat on {address} within {timeout_s:g} s")
            link._system = system
            link.sysid = await system.get_system_id()
            if name is None:
                link.name = f"sysid {link.sysid} ({address})"
            await link._start_plugins()
        except BaseException:
            await link.close()
            raise
        return link

    async def _start_plugins(self) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self._telemetry = TelemetryAsync(self._system)
        self._action = ActionAsync(self._system)
        self._offboard = OffboardAsync(self._system)
        self._direct = MavlinkDirectAsync(self._system)
        self._loop = asyncio.get_running_loop()
        # Subscriptions on the binding's synchronous plugins (the async wrappers' ``_plugin``):
        # the handlers run on MAVSDK's callback thread and only store the newest value. The
        # async generators instead woke the event loop for every message (a self-pipe write
        # and a task switch each): with 40 links in one agent host that was ~1,200 wake-ups a
        # second. Waiters (_wait_for) are woken only by the rare state messages, and poll.
        sync_tel = _sync_plugin(self._telemetry)
        direct = _sync_plugin(self._direct)
        for plugin, stream, handler, wake in (
                (sync_tel, "position_velocity_ned", self._on_local, False),
                (sync_tel, "position", self._on_global, False),
                (sync_tel, "home", self._on_home, True),
                (sync_tel, "armed", self._on_armed, True),
                (sync_tel, "in_air", self._on_in_air, True),
                (sync_tel, "health", self._on_health, False),
                (sync_tel, "status_text", self._on_statustext, True),
                (sync_tel, "flight_mode", self._on_flight_mode, True)):
            handle = getattr(plugin, f"subscribe_{stream}")(self._on_thread(handler, wake))
            self._subscriptions.append((getattr(plugin, f"unsubscribe_{stream}"), handle))
        handle = direct.subscribe_message("HEARTBEAT", self._on_thread(self._on_heartbeat, True))
        self._subscriptions.append((direct.unsubscribe_message, handle))
        # Ask for the streams (ArduCopter sends nothing else by itself). In parallel: each is a
        # command round trip. A stream the vehicle refuses is not fatal here; wait_healthy
        # reports what is missing.
        c = self.config
        tel = self._telemetry
        results = await asyncio.gather(
            tel.set_rate_position_velocity_ned(c.rate_local_hz), tel.set_rate_position(c.rate_global_hz),
            tel.set_rate_health(c.rate_health_hz), tel.set_rate_home(c.rate_home_hz),
            tel.set_rate_landed_state(c.rate_landed_hz), tel.set_rate_gps_info(c.rate_gps_hz),
            return_exceptions=True)
        self.rate_errors = [r for r in results if isinstance(r, BaseException)]

    async def set_param_float(self, name: str, value: float, timeout_s: float = 5.0) -> None:
        """Set the vehicle's parameter ``name`` (REAL32) to ``value``; VehicleError naming it when
        the vehicle does not confirm within ``timeout_s`` [s]."""
        from mavsdk.asyncio.plugins.param import ParamAsync

        try:
            await asyncio.wait_for(ParamAsync(self._system).set_param_float(name, float(value)), timeout_s)
        except Exception as exc:  # noqa: BLE001 - MAVSDK's ParamError, a timeout, a dead link
            raise VehicleError(f"{self.name}: cannot set {name} = {value:g}: {exc or type(exc).__name__}") from None

    async def get_param_float(self, name: str, timeout_s: float = 5.0) -> float:
        """The vehicle's parameter ``name`` (REAL32); VehicleError naming it when the vehicle
        does not answer within ``timeout_s`` [s]."""
        from mavsdk.asyncio.plugins.param import ParamAsync

        try:
            return float(await asyncio.wait_for(ParamAsync(self._system).get_param_float(name), timeout_s))
        except Exception as exc:  # noqa: BLE001 - MAVSDK's ParamError, a timeout, a dead link
            raise VehicleError(f"{self.name}: cannot read {name}: {exc or type(exc).__name__}") from None

    def _on_thread(self, handler: Callable[[object], None], wake: bool) -> Callable[[object, object], None]:
        """A MAVSDK callback (run on its callback thread) that hands each update to
        ``handler`` and, when ``wake``, wakes the waiters on the loop."""
        def callback(data, _user_data) -> None:
            if self._closed:
                return
            try:
                handler(data)
            except Exception:  # noqa: BLE001 - a bad message must not silence the stream
                log.debug("%s: telemetry handler failed", self.name, exc_info=True)
                return
            if wake and self._loop is not None:
                try:
                    self._loop.call_soon_threadsafe(self._events.set)
                except RuntimeError:  # the loop is closed: the process is ending
                    pass
        return callback

    # -- telemetry handlers (on MAVSDK's callback thread) ----------------------------------------
    @property
    def _t_local_s(self) -> float:
        """When the newest LOCAL_POSITION_NED arrived [s, monotonic]; 0 before the first."""
        local = self._local
        return 0.0 if local is None else local[2]

    @property
    def _global(self) -> tuple[float, float, float, float] | None:
        """(lat, lon [deg], amsl, relative alt [m]) of the newest GLOBAL_POSITION_INT."""
        g = self._global_t
        return None if g is None else g[:4]

    def _on_local(self, pv) -> None:
        p, v = pv.position, pv.velocity
        now = time.monotonic()
        before = self._local
        self._local = (np.array([p.north_m, p.east_m, p.down_m]), np.array([v.north_m_s, v.east_m_s, v.down_m_s]),
                       now, math.inf if before is None else now - before[2])

    def local_streaming(self, speedup: float = 1.0) -> bool:
        """Whether the newest LOCAL_POSITION_NED came about one stream period (0.5 to 2.5) after
        the one before: the stream is live. After this process stalled, the updates queued
        meanwhile arrive microseconds apart, each stamped on arrival, and the first of them as
        long after the last one before the stall as the stall lasted: all are seconds old (a
        process stopped 2.5 s planned from positions 5 m behind its vehicles; one stopped 3.3 s
        took the queue's first update for live, and one of its agents planned from 4.5 m behind
        its vehicle, towards a neighbour: 1.43 m in the ellipsoid metric). One such update is
        enough: two in a row would keep a starved agent, whose updates come in bursts, waiting
        longer while no setpoint of its goes out. ``speedup``: the vehicle's simulated time runs
        this much faster than the wall clock, and its streams with it (at 6, 10 Hz is 60 Hz of
        wall time: against the 10 Hz period no update ever counted as live, and every stall cost
        the agent the whole 1 s catch-up wait)."""
        period_s = 1.0 / max(self.config.rate_local_hz * max(speedup, 1e-3), 1e-3)
        local = self._local
        return local is not None and 0.5 * period_s <= local[3] <= 2.5 * period_s

    def _on_global(self, p) -> None:
        self._global_t = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, p.relative_altitude_m,
                          time.monotonic())

    def _on_home(self, h) -> None:
        if math.isfinite(h.latitude_deg) and math.isfinite(h.longitude_deg):
            try:
                self._home = GeoPoint(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)
            except ConfigError:
                pass

    def _on_armed(self, armed: bool) -> None:
        self._armed = bool(armed)

    def _on_in_air(self, in_air: bool) -> None:
        self._in_air = bool(in_air)

    def _on_health(self, h) -> None:
        self._health = (bool(h.is_local_position_ok), bool(h.is_global_position_ok),
                        bool(h.is_home_position_ok), bool(h.is_armable))

    def _on_statustext(self, st) -> None:
        if st.text:
            self.statustexts.append(st.text)

    def _on_flight_mode(self, fm) -> None:
        if not self._mode_from_heartbeat:
            self._mode = _MAVSDK_MODE_NAMES.get(fm.name, fm.name)

    def _on_heartbeat(self, msg) -> None:
        if self.sysid and msg.system_id != self.sysid:
            return
        try:
            fields = json.loads(msg.fields_json)
        except ValueError:
            return
        if fields.get("autopilot") in (3, "MAV_AUTOPILOT_ARDUPILOTMEGA") and "custom_mode" in fields:
            cm = int(fields["custom_mode"])
            self._mode = COPTER_MODES.get(cm, f"MODE{cm}")
            self._mode_from_heartbeat = True

    # -- frames -----------------------------------------------------------------------------
    @property
    def home(self) -> GeoPoint | None:
        """The vehicle's home (HOME_POSITION) [deg, deg, m AMSL], None until heard."""
        return self._home

    async def _ensure_vehicle_frame(self, timeout_s: float = 5.0) -> VehicleFrame:
        """The vehicle's NED frame: its EKF origin (GPS_GLOBAL_ORIGIN), else its home."""
        if self.vehicle_frame is not None:
            return self.vehicle_frame
        origin: GeoPoint | None = None
        try:
            o = await asyncio.wait_for(self._telemetry.get_gps_global_origin(), timeout_s)
            if math.isfinite(o.latitude_deg) and (o.latitude_deg != 0.0 or o.longitude_deg != 0.0):
                origin = GeoPoint(o.latitude_deg, o.longitude_deg, o.altitude_m)
        except (asyncio.TimeoutError, Exception):
            origin = None
        if origin is None:
            origin = self._home
        if origin is None:
            raise VehicleError(f"{self.name}: neither GPS_GLOBAL_ORIGIN nor HOME_POSITION known"
                               + statustext_suffix(self))
        self.vehicle_frame = self.frame.vehicle(origin)
        return self.vehicle_frame

    # -- VehicleLink ------------------------------------------------------------------------
    def telemetry(self) -> Telemetry:
        local, glob = self._local, self._global_t  # one snapshot of each stream
        pos = np.full(3, np.nan)
        vel = np.zeros(3) if local is not None else np.full(3, np.nan)
        t = 0.0
        if self.vehicle_frame is not None and local is not None:
            pos = self.vehicle_frame.enu_from_ned(local[0])
            vel = enu_from_ned_vector(local[1])
            t = local[2]
        elif glob is not None and math.isfinite(glob[0]):
            lat, lon, amsl = glob[:3]
            try:
                pos = self.frame.enu_from_geodetic(GeoPoint(lat, lon, amsl))
                t = glob[4]
            except ConfigError:
                pass
            if local is not None:
                vel = enu_from_ned_vector(local[1])
        lat, lon, amsl, rel = glob[:4] if glob else (math.nan,) * 4
        local_ok, global_ok, home_ok, armable = self._health
        return Telemetry(self.name, self.sysid, pos, vel, lat, lon, amsl, rel, self._mode, self._armed,
                         self._in_air, local_ok, global_ok, home_ok, armable,
                         self.statustexts[-1] if self.statustexts else "", t)

    async def _wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise VehicleTimeout(f"{self.name}: {what} not reached within {timeout_s:g} s"
                                     + statustext_suffix(self))
            self._events.clear()
            try:
                # woken by state messages; positions (a takeoff's altitude) are polled
                await asyncio.wait_for(self._events.wait(), min(remaining, 0.1))
            except asyncio.TimeoutError:
                pass

    async def wait_healthy(self, timeout_s: float = 60.0) -> None:
        """Wait for position estimate (local + global) and home; then fix the EKF origin."""
        try:
            await self._wait_for(lambda: self.telemetry().healthy and self._global is not None and bool(self._mode),
                                 timeout_s, "health (position estimate and home)")
        except VehicleTimeout as exc:
            local_ok, global_ok, home_ok, _ = self._health
            missing = [n for n, ok in (("local position", local_ok), ("global position", global_ok),
                                       ("home", home_ok)) if not ok]
            raise VehicleTimeout(f"{exc} (missing: {', '.join(missing) or 'position telemetry'})") from None
        await self._ensure_vehicle_frame()

    async def _command_long(self, command: int, *params: float, timeout_s: float = 5.0) -> int:
        """COMMAND_LONG through MAVSDK's MavlinkDirect; returns the ACK's MAV_RESULT."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectError
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        p = list(params) + [0.0] * (7 - len(params))
        fields = {"target_system": self.sysid, "target_component": 1, "command": command, "confirmation": 0}
        fields.update({f"param{i + 1}": float(v) for i, v in enumerate(p)})
        msg = MavlinkMessage(message_name="COMMAND_LONG", system_id=0, component_id=0,
                             target_system_id=self.sysid, target_component_id=1,
                             fields_json=json.dumps(fields))
        try:
            ack = await asyncio.wait_for(self._direct.send_command(msg), timeout_s)
        except asyncio.TimeoutError:
            raise VehicleTimeout(f"{self.name}: no COMMAND_ACK for command {command} within {timeout_s:g} s") from None
        except MavlinkDirectError as exc:
            raise VehicleError(f"{self.name}: command {command} failed: {exc.result.name}"
                               + statustext_suffix(self)) from None
        try:
            return int(json.loads(ack.fields_json).get("result", -1))
        except (ValueError, AttributeError):
            return -1

    async def set_guided(self, timeout_s: float = 5.0) -> None:
        """DO_SET_MODE p1=1 (custom), p2=4 (GUIDED); waits for the HEARTBEAT to show it."""
        result = await self._command_long(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                          GUIDED_MODE, timeout_s=timeout_s)
        if result != 0:
            raise VehicleError(f"{self.name}: GUIDED refused (MAV_RESULT {result})" + statustext_suffix(self))
        await self._wait_for(lambda: self._mode == "GUIDED", timeout_s, "mode GUIDED")

    async def arm(self, timeout_s: float = 30.0) -> None:
        """Arm, retrying while pre-arm checks fail, until ``timeout_s``; names the last reason."""
        from mavsdk.asyncio.plugins.action import ActionError

        deadline = time.monotonic() + timeout_s
        last = ""
        while True:
            try:
                await asyncio.wait_for(self._action.arm(), max(1.0, deadline - time.monotonic()))
                break
            except ActionError as exc:
                last = exc.result.name
            except asyncio.TimeoutError:
                last = "TIMEOUT"
            if time.monotonic() >= deadline:
                reason = next((t for t in reversed(self.statustexts) if t.startswith(("PreArm", "Arm"))), "")
                suffix = f"; last STATUSTEXT: {reason!r}" if reason else statustext_suffix(self)
                raise VehicleTimeout(f"{self.name}: not armed within {timeout_s:g} s ({last})" + suffix)
            await asyncio.sleep(0.5)
        await self._wait_for(lambda: self._armed, max(2.0, deadline - time.monotonic()), "armed")

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        """NAV_TAKEOFF to ``alt_m`` above home; returns when within tolerance of it."""
        from mavsdk.asyncio.plugins.action import ActionError

        if not 0.5 <= alt_m <= 500.0:
            raise ConfigError(f"takeoff altitude must be in 0.5..500 m, got {alt_m}")
        if self._offboard_started:
            raise VehicleError(f"{self.name}: takeoff after setpoints started would be overridden")
        try:
            await self._action.set_takeoff_altitude(float(alt_m))
            await self._action.takeoff()
        except ActionError as exc:
            raise VehicleError(f"{self.name}: takeoff refused ({exc.result.name})" + statustext_suffix(self)) from None
        tol = self.config.takeoff_tolerance_m
        await self._wait_for(lambda: self._global is not None and self._global[3] >= alt_m - tol,
                             timeout_s, f"takeoff altitude {alt_m:.1f} m")

    async def set_position_velocity_enu(self, pos_enu_m, vel_enu_mps=(0.0, 0.0, 0.0),
                                        yaw_deg: float | None = None, accel_enu_mps2=None) -> None:
        """Position+velocity setpoint in the fleet ENU frame (velocity is feed-forward), with
        acceleration feed-forward ``accel_enu_mps2`` [m/s²] when given (type_mask 0x800:
        ArduCopter's GUIDED pos-vel-accel target, which its position controller shapes with the
        acceleration added instead of building it from a velocity lag).

        The first call starts offboard (= GUIDED on ArduPilot); MAVSDK then re-sends the last
        setpoint at 20 Hz. Call only after takeoff (see module doc).
        """
        from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardError, PositionNedYaw, VelocityNedYaw

        pos = vec3(pos_enu_m, "pos_enu_m")
        vel = vec3(vel_enu_mps, "vel_enu_mps")
        vf = await self._ensure_vehicle_frame()
        n, e, d = vf.ned_from_enu(pos)
        vn, ve, vd = vf.vel_ned_from_enu(vel)
        yaw = self.config.yaw_deg if yaw_deg is None else float(yaw_deg)
        # The synchronous plugin: MAVSDK stores the setpoint and queues its message without
        # waiting for anything, so a call on the loop costs microseconds, where the async
        # wrapper sent every setpoint through the thread pool and back.
        offboard = _sync_plugin(self._offboard)
        try:
            if accel_enu_mps2 is None:
                offboard.set_position_velocity_ned(PositionNedYaw(n, e, d, yaw), VelocityNedYaw(vn, ve, vd, yaw))
            else:
                an, ae, ad = vf.vel_ned_from_enu(vec3(accel_enu_mps2, "accel_enu_mps2"))
                offboard.set_position_velocity_acceleration_ned(
                    PositionNedYaw(n, e, d, yaw), VelocityNedYaw(vn, ve, vd, yaw), AccelerationNed(an, ae, ad))
            if not self._offboard_started:
                await self._offboard.start()
                self._offboard_started = True
        except OffboardError as exc:
            raise VehicleError(f"{self.name}: setpoint refused ({exc.result.name})" + statustext_suffix(self)) from None

    async def hold(self) -> None:
        """Hold the current position (GUIDED position target, velocity 0)."""
        tel = self.telemetry()
        if not np.all(np.isfinite(tel.pos_enu_m)):
            raise VehicleError(f"{self.name}: cannot hold, position unknown" + statustext_suffix(self))
        await self.set_position_velocity_enu(tel.pos_enu_m, (0.0, 0.0, 0.0))

    async def land(self, timeout_s: float = 60.0) -> None:
        """LAND; returns when on the ground and disarmed (ArduCopter disarms on touchdown)."""
        from mavsdk.asyncio.plugins.action import ActionError
        from mavsdk.asyncio.plugins.offboard import OffboardError

        if self._offboard_started:
            # Stop MAVSDK's 20 Hz setpoint re-sending first (it switches to BRAKE, then LAND).
            try:
                await self._offboard.stop()
            except OffboardError:
                pass
            self._offboard_started = False
        try:
            await self._action.land()
        except ActionError as exc:
            raise VehicleError(f"{self.name}: land refused ({exc.result.name})" + statustext_suffix(self)) from None
        await self._wait_for(lambda: not self._armed, timeout_s, "landed and disarmed")

    async def disarm(self, timeout_s: float = 5.0) -> None:
        from mavsdk.asyncio.plugins.action import ActionError

        if not self._armed:
            return
        try:
            await asyncio.wait_for(self._action.disarm(), timeout_s)
        except ActionError as exc:
            raise VehicleError(f"{self.name}: disarm refused ({exc.result.name})" + statustext_suffix(self)) from None
        except asyncio.TimeoutError:
            raise VehicleTimeout(f"{self.name}: disarm not acknowledged within {timeout_s:g} s") from None
        await self._wait_for(lambda: not self._armed, timeout_s, "disarmed")

    async def close(self) -> None:
        """Stop the subscriptions and destroy the MAVSDK instance (setpoint re-sending ends)."""
        if self._closed:
            return
        self._closed = True
        for unsubscribe, handle in self._subscriptions:
            try:
                unsubscribe(handle)
            except Exception:  # noqa: BLE001 - the instance may already be gone
                pass
        self._subscriptions.clear()
        for plugin in (self._telemetry, self._action, self._offboard, self._direct):
            if plugin is not None:
                try:
                    plugin.destroy()
                except Exception:
                    pass
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:
                pass
