"""A MAVSDK-like client load on many simulated vehicles, from one selector loop (pymavlink).

What one :class:`gcs.link.mavsdk.MavsdkLink` asks of its vehicle, without a ``mavsdk_server``
per vehicle (100 of those would load the machine more than the simulators they measure):

* the telemetry streams ``MavsdkLink`` requests (``set_rate_*`` → MAV_CMD_SET_MESSAGE_INTERVAL,
  rates from :class:`gcs.link.base.LinkConfig`; ``set_rate_health`` asks for SYS_STATUS *and*
  EKF_STATUS_REPORT), plus the AUTOPILOT_VERSION / HOME_POSITION / EXTENDED_SYS_STATE requests
  MAVSDK makes by itself;
* a GCS HEARTBEAT every second (sysid 245, compid 190, as MAVSDK);
* when hovering: GUIDED, arm, NAV_TAKEOFF, then a position+velocity setpoint
  (SET_POSITION_TARGET_LOCAL_NED, type_mask 0x9C0) 20 times a second, as MAVSDK's offboard
  plugin re-sends it.

Every byte received is parsed (so the client sees ACKs and positions); that CPU is the client's,
not the simulators'. The client also tracks each vehicle's simulated clock (``time_boot_ms`` of
LOCAL_POSITION_NED), so a starved simulator shows as a rate below the speedup.
"""

from __future__ import annotations

import os
import selectors
import socket
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from gcs.link.base import LinkConfig  # noqa: E402

#: MAVSDK's own system and component id.
CLIENT_SYSID, CLIENT_COMPID = 245, 190
GUIDED = 4
#: Period of the re-sent offboard setpoint [s wall] (MAVSDK: 20 Hz).
SETPOINT_PERIOD_S = 0.05


def mavsdk_intervals(cfg: LinkConfig = LinkConfig()) -> dict[int, float]:
    """Message id → interval [s] a MavsdkLink asks for (its ``set_rate_*`` calls)."""
    m = mavlink
    return {m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / cfg.rate_local_hz,
            m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / cfg.rate_global_hz,
            m.MAVLINK_MSG_ID_SYS_STATUS: 1.0 / cfg.rate_health_hz,
            m.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0 / cfg.rate_health_hz,
            m.MAVLINK_MSG_ID_HOME_POSITION: 1.0 / cfg.rate_home_hz,
            m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0 / cfg.rate_landed_hz,
            m.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0 / cfg.rate_gps_hz}


class _Sink:
    """File-like sink for pymavlink's encoder."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, b: bytes) -> None:
        self.buf += b


@dataclass
class ClientVehicle:
    """One vehicle's link and what the client has seen of it."""

    port: int
    sock: socket.socket
    sink: _Sink = field(default_factory=_Sink)
    enc: mavlink.MAVLink | None = None
    dec: mavlink.MAVLink | None = None
    sysid: int = 0
    armed: bool = False
    ekf_ready: bool = False
    z_ned_m: float | None = None
    #: (wall [s], time_boot_ms) of the first and last LOCAL_POSITION_NED in the window.
    clock0: tuple[float, int] | None = None
    clock1: tuple[float, int] | None = None
    acks: dict[int, int] = field(default_factory=dict)
    rx_bytes: int = 0
    closed: bool = False
    hover: bool = False
    next_setpoint_s: float = 0.0

    def sim_rate(self) -> float | None:
        """Simulated seconds per wall second over the window (None before two positions)."""
        if self.clock0 is None or self.clock1 is None or self.clock1[0] - self.clock0[0] < 1.0:
            return None
        return (self.clock1[1] - self.clock0[1]) * 1e-3 / (self.clock1[0] - self.clock0[0])


class LoadClient:
    """MAVSDK-like links to the vehicles on ``ports``, served from :meth:`pump`."""

    def __init__(self, ports: list[int], cfg: LinkConfig = LinkConfig()) -> None:
        self.sel = selectors.DefaultSelector()
        self.intervals = mavsdk_intervals(cfg)
        self.vehicles: list[ClientVehicle] = []
        for port in ports:
            s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            v = ClientVehicle(port, s)
            v.enc = mavlink.MAVLink(v.sink, srcSystem=CLIENT_SYSID, srcComponent=CLIENT_COMPID)
            v.dec = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
            v.dec.robust_parsing = True
            self.sel.register(s, selectors.EVENT_READ, v)
            self.vehicles.append(v)
        self._next_hb_s = 0.0
        self.window_open = False
        #: Hover altitude [m above home] once :meth:`start_hover` was called.
        self.alt_m = 10.0

    # -- sending ------------------------------------------------------------------------------
    def _flush(self, v: ClientVehicle) -> None:
        if v.closed or not v.sink.buf:
            return
        try:
            n = v.sock.send(v.sink.buf)
            del v.sink.buf[:n]
        except BlockingIOError:
            pass
        except OSError:
            self._close(v)

    def _cmd(self, v: ClientVehicle, command: int, *p: float) -> None:
        q = list(p) + [0.0] * (7 - len(p))
        v.enc.command_long_send(v.sysid, 1, command, 0, *q)

    def request_streams(self) -> None:
        """The streams MavsdkLink asks for, and MAVSDK's own one-shot requests."""
        for v in self.vehicles:
            for msgid, iv in self.intervals.items():
                self._cmd(v, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, iv * 1e6)
            for msgid in (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_HOME_POSITION):
                self._cmd(v, mavlink.MAV_CMD_REQUEST_MESSAGE, msgid)
            self._flush(v)

    def start_hover(self, alt_m: float) -> None:
        """GUIDED, arm and take off (re-tried by :meth:`pump` until each is accepted)."""
        for v in self.vehicles:
            v.hover = True
        self.alt_m = alt_m

    # -- the loop -----------------------------------------------------------------------------
    def _close(self, v: ClientVehicle) -> None:
        if not v.closed:
            v.closed = True
            try:
                self.sel.unregister(v.sock)
            except (KeyError, ValueError):
                pass
            v.sock.close()

    def close(self) -> None:
        for v in self.vehicles:
            self._close(v)
        self.sel.close()

    def _on_msg(self, v: ClientVehicle, msg) -> None:
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.get_srcComponent() == 1:
                v.sysid = msg.get_srcSystem()
                v.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            v.ekf_ready = True
            v.z_ned_m = msg.z
            if self.window_open:
                stamp = (time.monotonic(), msg.time_boot_ms)
                if v.clock0 is None:
                    v.clock0 = stamp
                v.clock1 = stamp
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            v.acks[msg.command] = msg.result

    def pump(self, duration_s: float) -> None:
        """Serve every link for ``duration_s`` [s wall]: read, heartbeat, hover commands."""
        end = time.monotonic() + duration_s
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if now >= self._next_hb_s:
                self._next_hb_s = now + 1.0
                for v in self.vehicles:
                    if not v.closed:
                        v.enc.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                        if v.hover:
                            self._hover_step(v)
                        self._flush(v)
            for v in self.vehicles:
                if v.hover and v.armed and now >= v.next_setpoint_s and not v.closed \
                        and v.z_ned_m is not None and v.z_ned_m < -0.9 * self.alt_m:
                    v.next_setpoint_s = now + SETPOINT_PERIOD_S
                    v.enc.set_position_target_local_ned_send(
                        0, v.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x9C0,
                        0.0, 0.0, -self.alt_m, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                    self._flush(v)
            for key, _ in self.sel.select(min(0.01, max(0.0, end - now))):
                v = key.data
                try:
                    data = v.sock.recv(65536)
                except BlockingIOError:
                    continue
                except OSError:
                    data = b""
                if not data:
                    self._close(v)
                    continue
                v.rx_bytes += len(data)
                for msg in v.dec.parse_buffer(data) or ():
                    self._on_msg(v, msg)

    def _hover_step(self, v: ClientVehicle) -> None:
        """Once a second until airborne: the next command of GUIDED → arm → takeoff."""
        if not v.sysid or not v.ekf_ready:
            return
        if v.acks.get(mavlink.MAV_CMD_DO_SET_MODE) != mavlink.MAV_RESULT_ACCEPTED:
            self._cmd(v, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        elif not v.armed:
            self._cmd(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        elif v.acks.get(mavlink.MAV_CMD_NAV_TAKEOFF) != mavlink.MAV_RESULT_ACCEPTED:
            self._cmd(v, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.alt_m)

    def hovering(self) -> int:
        """How many vehicles are armed at ≥ 90 % of the hover altitude."""
        return sum(1 for v in self.vehicles if v.armed and v.z_ned_m is not None
                   and v.z_ned_m < -0.9 * self.alt_m)

    def open_window(self) -> None:
        self.window_open = True
        for v in self.vehicles:
            v.clock0 = v.clock1 = None
            v.rx_bytes = 0

    def close_window(self) -> None:
        self.window_open = False
