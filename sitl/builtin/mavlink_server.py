"""MAVLink 2 face of one simulated vehicle: ArduCopter's behaviour on the wire.

A :class:`Simulator` serves one vehicle's SERIAL ports (TCP on loopback) on a selector it shares
with the other vehicles of its process (:class:`sitl.builtin.host.SimHost` runs the loop):
SERIAL0 = 5760+10·I, and, once a client has connected to SERIAL0 (as ArduPilot SITL does),
SERIAL1 = 5762+10·I and SERIAL2 = 5763+10·I. Each port takes one client at a time and accepts a
new one after a disconnect. Like ``arducopter``, the vehicle waits for its first SERIAL0 client
before its clock starts.

Quirks reproduced from ArduCopter (see /work/shared/ardupilot-sitl-facts.md): a fresh link gets
only HEARTBEAT and STATUSTEXT until messages are requested (MAV_CMD_SET_MESSAGE_INTERVAL,
REQUEST_DATA_STREAM or the ``MAVn_*`` stream-rate parameters); intervals persist across
reconnects; SET_POSITION_TARGET_* refusals are silent; COMMAND_ACK for every command.
"""

from __future__ import annotations

import math
import os
import selectors
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core.config import PORTS
from sitl.builtin import vehicle as vh
from sitl.builtin.params import STREAM_GROUPS, ParamStore
from sitl.builtin.wire import FrameReader, Packed, frame, packer

#: Environment variable naming a folder for truth logs (validation; see :meth:`_write_truth`).
TRUTH_DIR_ENV = "GCS_SIM_TRUTH_DIR"
#: Period of the truth log [s, simulated].
TRUTH_PERIOD_S = 0.1

AP_VERSION = (4, 7, 0)           # reported as ArduCopter V4.7.0-dev
FW_TYPE_DEV = 0
COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
OUTBUF_LIMIT = 512 * 1024        # bytes queued per client before we drop (like a full UART)

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED

# Stream group of each streamable message (ArduCopter's GCS_Mavlink.cpp stream lists).
MSG_GROUP: dict[int, str | None] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: None,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: "EXT_STAT",
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: "EXT_STAT",
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: "EXT_STAT",
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: None,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "POSITION",
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "POSITION",
    mavlink.MAVLINK_MSG_ID_ATTITUDE: "EXTRA1",
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: None,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: "EXTRA2",
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: "EXTRA3",
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: "EXTRA3",
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: "EXTRA3",
    mavlink.MAVLINK_MSG_ID_RC_CHANNELS: "RC_CHAN",
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: None,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: None,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: None,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: None,
}
DATA_STREAM_GROUP = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: "RAW_SENS",
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: "EXT_STAT",
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: "RC_CHAN",
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: "RAW_CTRL",
    mavlink.MAV_DATA_STREAM_POSITION: "POSITION",
    mavlink.MAV_DATA_STREAM_EXTRA1: "EXTRA1",
    mavlink.MAV_DATA_STREAM_EXTRA2: "EXTRA2",
    mavlink.MAV_DATA_STREAM_EXTRA3: "EXTRA3",
}

S = mavlink  # short alias for sensor bits below
# SYS_STATUS bitmasks as real ArduCopter SITL (master, copter.parm) reports them when ready:
# gyro, accel, mag, baro, GPS, rate/attitude/yaw/z/xy control, motors, RC, geofence, AHRS,
# terrain, logging, battery, pre-arm, propulsion (+ proximity in health).
SENSORS_PRESENT = 0x5371FC2F
SENSORS_ENABLED = 0x5261FC2F
SENSORS_HEALTH_READY = 0x5771FC2F

CAPABILITIES = (S.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | S.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | S.MAV_PROTOCOL_CAPABILITY_MISSION_INT | S.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | S.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | S.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | S.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | S.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                | S.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
                | S.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | S.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | S.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
# Deliberately not FTP: MAVSDK would then try MAVLink FTP for parameters / metadata.

POS_IGNORE = 0x007
VEL_IGNORE = 0x038
ACC_IGNORE = 0x1C0
FORCE_SET = 0x200
YAW_IGNORE = 0x400
YAW_RATE_IGNORE = 0x800
LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
GLOBAL_AMSL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
GLOBAL_REL_FRAMES = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                     mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
TERRAIN_FRAMES = (mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)

# The messages sent most, packed with one struct call (sitl/builtin/wire.py); the others (with
# array fields, or rare) go through pymavlink's encoder.
_HEARTBEAT = packer(mavlink.MAVLink_heartbeat_message)
_SYS_STATUS = packer(mavlink.MAVLink_sys_status_message)
_GPS_RAW_INT = packer(mavlink.MAVLink_gps_raw_int_message)
_GLOBAL_POSITION_INT = packer(mavlink.MAVLink_global_position_int_message)
_LOCAL_POSITION_NED = packer(mavlink.MAVLink_local_position_ned_message)
_ATTITUDE = packer(mavlink.MAVLink_attitude_message)
_VFR_HUD = packer(mavlink.MAVLink_vfr_hud_message)
_SYSTEM_TIME = packer(mavlink.MAVLink_system_time_message)
_EKF_STATUS_REPORT = packer(mavlink.MAVLink_ekf_status_report_message)
_EXTENDED_SYS_STATE = packer(mavlink.MAVLink_extended_sys_state_message)
_GPS_GLOBAL_ORIGIN = packer(mavlink.MAVLink_gps_global_origin_message)
_POSITION_TARGET_LOCAL_NED = packer(mavlink.MAVLink_position_target_local_ned_message)
_POSITION_TARGET_GLOBAL_INT = packer(mavlink.MAVLink_position_target_global_int_message)
_TIMESYNC = packer(mavlink.MAVLink_timesync_message)
_COMMAND_ACK = packer(mavlink.MAVLink_command_ack_message)


@dataclass(frozen=True)
class ServerConfig:
    """Where and how fast the simulator serves its vehicle."""

    instance: int
    sysid: int
    speedup: float = 1.0
    bind_host: str = "127.0.0.1"
    watch_parent: bool = True
    watch_stdin: bool = False
    #: listen on a non-loopback address (a vehicle reached over a network, e.g. in its own
    #: network namespace); off by default: a simulator is nobody else's business
    allow_remote: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.instance <= 5000:
            raise ValueError(f"instance {self.instance} out of range 0..5000")
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid {self.sysid} out of range 1..255")
        if not 0.01 <= self.speedup <= 1000.0:
            raise ValueError(f"speedup {self.speedup} out of range 0.01..1000")
        if not self.bind_host.startswith("127.") and not self.allow_remote:
            raise ValueError(f"bind address {self.bind_host} is not loopback (127.0.0.0/8; --allow-remote to "
                             "listen there)")

    @property
    def ports(self) -> tuple[int, int, int]:
        """SERIAL0..2 TCP ports, ArduPilot SITL's layout (+10 per instance)."""
        base = PORTS.serial0(self.instance)
        return base, base + 2, base + 3


class _Stop(BaseException):
    """Raised from a signal handler to leave the loop at once (not an Exception: the loop
    contains each vehicle's errors with ``except Exception``, and a stop is none)."""


class _Channel:
    """One SERIAL port: listening socket, at most one client, message intervals."""

    def __init__(self, serial: int, port: int, sysid: int) -> None:
        self.serial = serial
        self.port = port
        self.listener: socket.socket | None = None
        self.client: socket.socket | None = None
        self.out = bytearray()
        self.enc = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=COMPID)
        self.dec = self._new_decoder()
        #: message ids the simulator acts on (others are dropped undecoded)
        self.wanted: frozenset[int] | None = None
        self.reader = FrameReader(self.dec)
        self.intervals: dict[int, float] = {}     # explicit intervals [s], <= 0: disabled
        self.next_due: dict[int, float] = {}
        self.gcs: tuple[int, int] = (255, 190)
        self.next_timesync = 0.0
        #: (msgid, interval [s]) of every message streamed now; None: to be worked out again
        #: (an interval or a stream-rate parameter changed).
        self.streams: list[tuple[int, float]] | None = None
        #: Simulated time [s] the next streamed message (or TIMESYNC) is due on this link.
        self.next_any_due = 0.0

    @staticmethod
    def _new_decoder() -> mavlink.MAVLink:
        dec = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        dec.robust_parsing = True
        return dec

    def write(self, buf: bytes) -> None:
        """File-like sink for pymavlink's encoder: queue bytes for the client."""
        if self.client is not None and len(self.out) < OUTBUF_LIMIT:
            self.out += buf

    def restart_streams(self) -> None:
        """Every stream starts again now (intervals changed, or a new client)."""
        self.next_due.clear()
        self.streams = None
        self.next_any_due = 0.0

    def reset_client(self) -> None:
        self.client = None
        self.out.clear()
        self.dec = self._new_decoder()
        self.reader = FrameReader(self.dec, self.wanted)
        self.restart_streams()
        self.next_timesync = 0.0


class Simulator:
    """The MAVLink face of one :class:`~sitl.builtin.vehicle.Vehicle`: its SERIAL ports,
    streams, commands and truth log. A :class:`sitl.builtin.host.SimHost` runs the loop (one
    process may serve many of these); :meth:`run` serves this one vehicle alone."""

    def __init__(self, cfg: ServerConfig, vehicle: vh.Vehicle, params: ParamStore,
                 log: Callable[[str], None] | None = None,
                 sel: selectors.BaseSelector | None = None) -> None:
        self.cfg = cfg
        self.veh = vehicle
        self.params = params
        self.log = log or _print_line
        self.sel = sel if sel is not None else selectors.DefaultSelector()
        self.channels = [_Channel(i, p, cfg.sysid) for i, p in enumerate(cfg.ports)]
        self.started = False
        #: False once the vehicle has died (:meth:`kill`): its ports are closed, it is not stepped.
        self.alive = True
        #: Called once, when the clock starts (the first SERIAL0 client).
        self.on_start: Callable[[], None] | None = None
        self._home_sent = 0
        #: Set by socket activity (accept, read); the host then runs :meth:`tick` this time.
        self.io = False
        #: Wall time [s, monotonic] the host should run :meth:`tick` by (a message falls due).
        self.due_wall = 0.0
        # validation: with $GCS_SIM_TRUTH_DIR set, the true trajectory goes to truth-<I>.csv
        # there, stamped with the wall clock when it was simulated (an observer over MAVLink is
        # itself starved on a saturated machine, and its stamps with it)
        truth_dir = os.environ.get(TRUTH_DIR_ENV)
        self._truth = open(os.path.join(truth_dir, f"truth-{cfg.instance}.csv"), "w") if truth_dir else None
        self._truth_next_s = 0.0
        self._truth_flush_s = 0.0
        self._epoch0_us = 0
        # coalesce sends due within 2 ms wall (at most 20 ms simulated)
        self._slack_s = min(0.002 * cfg.speedup, 0.02)
        self._builders: dict[int, Callable[[_Channel], object | None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self._ekf_status_report,
            mavlink.MAVLINK_MSG_ID_RC_CHANNELS: self._rc_channels,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target_local_ned,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: self._position_target_global_int,
        }
        self._handlers: dict[int, Callable[[_Channel, object], None]] = {
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            mavlink.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_target_local,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_target_global,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_request_data_stream,
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
        }
        self._commands: dict[int, Callable[[_Channel, tuple, int, object], int]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            mavlink.MAV_CMD_CONDITION_YAW: self._cmd_condition_yaw,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
        }
        wanted = frozenset(self._handlers)
        for ch in self.channels:
            ch.wanted = wanted
            ch.reader = FrameReader(ch.dec, wanted)

    # ================================================================== lifecycle
    def open(self) -> None:
        """Bind SERIAL0 (raises OSError naming the port if it is taken)."""
        self._listen(self.channels[0])

    def _listen(self, ch: _Channel) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.cfg.bind_host, ch.port))
        except OSError as exc:
            s.close()
            raise OSError(exc.errno, f"cannot bind TCP {self.cfg.bind_host}:{ch.port} "
                                     f"for SERIAL{ch.serial}: {exc.strerror}") from None
        s.listen(4)
        s.setblocking(False)
        ch.listener = s
        self.sel.register(s, selectors.EVENT_READ, ("accept", self, ch))

    def close(self) -> None:
        """Close every port and the truth log (the vehicle is no longer served)."""
        for ch in self.channels:
            for s in (ch.client, ch.listener):
                if s is not None:
                    try:
                        self.sel.unregister(s)
                    except (KeyError, ValueError):
                        pass
                    s.close()
            ch.client = ch.listener = None
            ch.out.clear()
        if self._truth is not None:
            self._truth.close()
            self._truth = None

    def kill(self) -> None:
        """Die as a crashed simulator would: ports and connections closed, no more physics."""
        self.alive = False
        self.close()

    def stop(self, *_args: object) -> None:
        """Signal handler: leave the loop now."""
        raise _Stop()

    def _start_clock(self) -> None:
        self.started = True
        self._epoch0_us = int(time.time() * 1e6)
        for ch in self.channels[1:]:
            try:
                self._listen(ch)
                self.log(f"SERIAL{ch.serial} on TCP port {ch.port}")
            except OSError as exc:
                self.log(f"warning: {exc.strerror}")
        v = self.veh
        v.text(vh.SEV_INFO, "ArduCopter V%d.%d.%d-dev (builtin sim)" % AP_VERSION)
        v.text(vh.SEV_INFO, "formation-gcs embedded simulator")
        v.text(vh.SEV_INFO, "Frame: QUAD/PLUS")
        if self.on_start is not None:
            self.on_start()

    def after_step(self) -> None:
        """After each physics step: the truth log, when a line is due."""
        if self._truth is not None and self.veh.t_s >= self._truth_next_s - 1e-9:
            self._write_truth()

    def tick(self) -> float:
        """Once per loop tick, after the physics: STATUSTEXTs, home, due telemetry. Returns
        the simulated seconds until the next message is due on any link."""
        veh = self.veh
        if veh.statustexts:
            self._flush_statustexts()
        if veh.home_set and self._home_sent != veh.home_version:
            # AP_AHRS::set_home → GCS::send_home_all(): every link hears it.
            self._home_sent = veh.home_version
            for ch in self.channels:
                if ch.client is not None:
                    self._send(ch, self._home_position(ch))
                    self._send(ch, self._gps_global_origin(ch))
        t = veh.t_s + self._slack_s
        next_due = math.inf
        for ch in self.channels:
            if ch.client is not None:
                if t >= ch.next_any_due:
                    self._send_due_telemetry(ch)
                if ch.next_any_due < next_due:
                    next_due = ch.next_any_due
        return max(0.0, next_due - veh.t_s)

    def _write_truth(self) -> None:
        """One line of the truth log: wall time [s, Unix], simulated time [s], the true
        position (lat, lon [deg], alt AMSL [m]), at ``TRUTH_PERIOD_S`` of simulated time."""
        v = self.veh
        lat, lon, alt = v.location(*v.pos_ned_m)
        self._truth.write(f"{time.time():.3f},{v.t_s:.3f},{lat:.8f},{lon:.8f},{alt:.3f}\n")
        self._truth_next_s += TRUTH_PERIOD_S
        if v.t_s >= self._truth_flush_s:
            self._truth.flush()
            self._truth_flush_s = v.t_s + 1.0

    # ================================================================== sockets
    def accept(self, ch: _Channel) -> None:
        self.io = True
        try:
            sock, addr = ch.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # One client per SERIAL port: stop accepting until it goes (ArduPilot does the same).
        self.sel.unregister(ch.listener)
        ch.client = sock
        self.sel.register(sock, selectors.EVENT_READ, ("client", self, ch))
        self.log(f"SERIAL{ch.serial}: connection from {addr[0]}:{addr[1]}")
        if not self.started:
            self._start_clock()

    def _drop(self, ch: _Channel) -> None:
        if ch.client is None:
            return
        try:
            self.sel.unregister(ch.client)
        except (KeyError, ValueError):
            pass
        ch.client.close()
        ch.reset_client()
        self.log(f"SERIAL{ch.serial}: client disconnected")
        if ch.listener is not None:
            self.sel.register(ch.listener, selectors.EVENT_READ, ("accept", self, ch))

    def read(self, ch: _Channel) -> None:
        """Read what the client sent and act on every message in it."""
        self.io = True
        try:
            data = ch.client.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(ch)
            return
        for msg in ch.reader.feed(data):
            handler = self._handlers.get(msg.get_msgId())
            if handler is not None:
                if msg.get_srcSystem() != self.cfg.sysid:
                    ch.gcs = (msg.get_srcSystem(), msg.get_srcComponent())
                handler(ch, msg)
            if ch.client is None:
                break

    def flush(self, ch: _Channel) -> None:
        """Send what is queued for the client; watch for writability while some is left."""
        sock = ch.client
        if sock is None:
            return
        if ch.out:
            try:
                n = sock.send(ch.out)
                del ch.out[:n]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(ch)
                return
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if ch.out else 0)
        key = self.sel.get_key(sock)
        if key.events != want:
            self.sel.modify(sock, want, key.data)

    def flush_all(self) -> None:
        for ch in self.channels:
            if ch.client is not None and ch.out:
                self.flush(ch)

    def _send(self, ch: _Channel, msg: object) -> None:
        if type(msg) is Packed:
            ch.write(frame(ch.enc, msg))
        else:
            ch.enc.send(msg)

    def _broadcast(self, msg_fn: Callable[[_Channel], object]) -> None:
        for ch in self.channels:
            if ch.client is not None:
                self._send(ch, msg_fn(ch))

    # ================================================================== telemetry
    @property
    def time_boot_ms(self) -> int:
        return int(self.veh.t_s * 1000.0) & 0xFFFFFFFF

    def _interval_s(self, ch: _Channel, msgid: int) -> float | None:
        """Effective interval [s, simulated] of ``msgid`` on ``ch``; None when not streamed."""
        iv = ch.intervals.get(msgid)
        if iv is not None:
            return iv if iv > 0.0 else None
        if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return 1.0
        group = MSG_GROUP.get(msgid)
        if group is None:
            return None
        rate = self.params.get(f"MAV{ch.serial + 1}_{group}")
        return 1.0 / rate if rate > 0 else None

    def _send_due_telemetry(self, ch: _Channel) -> None:
        """Send every message due on ``ch``; sets when the next one is due."""
        t = self.veh.t_s
        slack = self._slack_s
        if ch.streams is None:
            ch.streams = [(msgid, iv) for msgid in self._builders
                          if (iv := self._interval_s(ch, msgid)) is not None]
            streamed = {m for m, _ in ch.streams}
            for msgid in [m for m in ch.next_due if m not in streamed]:
                del ch.next_due[msgid]
        if t >= ch.next_timesync:
            # GCS_MAVLINK::update_send: a TIMESYNC request every 10 s on every link.
            self._send(ch, _TIMESYNC(0, int(t * 1e9)))
            ch.next_timesync = t + 10.0
        next_due = ch.next_timesync
        due = ch.next_due
        builders = self._builders
        for msgid, iv in ch.streams:
            when = due.get(msgid)
            first = when is None
            if first:
                when = t
            if when <= t + slack:
                msg = builders[msgid](ch)
                if msg is not None:
                    self._send(ch, msg)
                # the next slot of this stream's grid (k·iv of simulated time) after now: a
                # vehicle's 10, 5, 2 and 1 Hz messages, and the vehicles of one process, fall due
                # together and leave in one TCP send (ArduPilot, too, writes what falls due in one
                # loop at once). A new stream's first message goes at once, and its second at the
                # first slot at least half an interval later (not a few ms after the first)
                if first:
                    when = math.ceil((t + 0.5 * iv) / iv) * iv
                else:
                    when = (math.floor((t + slack) / iv) + 1.0) * iv
                due[msgid] = when
            if when < next_due:
                next_due = when
        ch.next_any_due = next_due

    def _flush_statustexts(self) -> None:
        texts, self.veh.statustexts = self.veh.statustexts, []
        for sev, text in texts:
            self._broadcast(lambda ch, s=sev, x=text: ch.enc.statustext_encode(s, x.encode()))

    def _heartbeat(self, ch: _Channel) -> object:
        v = self.veh
        # GCS_MAVLINK_Copter::base_mode / vehicle_system_status. Real SITL reports the GUIDED
        # flag (position controller active) also while disarmed: 89 disarmed, 217 armed.
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if v.land_complete or v.mode in vh.POSITION_MODES or v.mode == vh.LAND:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if v.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if not v.initialised:
            status = mavlink.MAV_STATE_BOOT          # not yet ap.initialised
        elif v.land_complete:
            status = mavlink.MAV_STATE_STANDBY
        else:
            status = mavlink.MAV_STATE_ACTIVE
        return _HEARTBEAT(mavlink.MAV_TYPE_QUADROTOR,
                                       mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, v.mode, status)

    def _sys_status(self, ch: _Channel) -> object:
        v = self.veh
        health = SENSORS_HEALTH_READY
        if not v.gps_fix:
            health &= ~S.MAV_SYS_STATUS_SENSOR_GPS
        if not v.home_set:
            health &= ~S.MAV_SYS_STATUS_AHRS
        if v.prearm_failure() is not None:
            health &= ~S.MAV_SYS_STATUS_PREARM_CHECK
        return _SYS_STATUS(SENSORS_PRESENT, SENSORS_ENABLED, health, 120,
                                        int(v.batt_voltage_v * 1000),
                                        int(v.batt_current_a * 100), v.battery_remaining_pct,
                                        0, 0, 0, 0, 0, 0)

    def _gps_raw_int(self, ch: _Channel) -> object:
        v = self.veh
        t_us = self._epoch0_us + int(v.t_s * 1e6)
        if not v.gps_fix:
            return _GPS_RAW_INT(t_us, mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                             9999, 9999, 0, 0, 0)
        lat, lon, alt = v.location(v.pn + v.en, v.pe + v.ee, v.pd + v.ed)
        vel = math.hypot(v.vn, v.ve)
        cog = int(math.degrees(math.atan2(v.ve, v.vn)) % 360.0 * 100) if vel > 0.1 else 0
        # SITL's simulated GPS reports fix type 6 (RTK fixed), 10 satellites, HDOP 1.21.
        return _GPS_RAW_INT(t_us, mavlink.GPS_FIX_TYPE_RTK_FIXED, int(lat * 1e7),
                                         int(lon * 1e7), int(alt * 1000), 121, 200,
                                         int(vel * 100), cog, 10, int(alt * 1000), 300, 500, 40)

    def _global_position_int(self, ch: _Channel) -> object:
        v = self.veh
        hdg = int(math.degrees(v.yaw) % 360.0 * 100)
        if not v.gps_fix:
            # ArduPilot sends its (still zero) location until it has one (GPS fallback before
            # the EKF has an origin: real SITL shows lat != 0 from the GPS fix on).
            return _GLOBAL_POSITION_INT(self.time_boot_ms, 0, 0, 0, 0,
                                                     0, 0, 0, hdg)
        n, e, d = v.est_pos_ned_m
        lat, lon, alt = v.location(n, e, d)
        return _GLOBAL_POSITION_INT(
            self.time_boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), int(round((v.home_ned[2] - d) * 1000)),
            int(v.vn * 100), int(v.ve * 100), int(v.vd * 100), hdg)

    def _local_position_ned(self, ch: _Channel) -> object | None:
        v = self.veh
        if not v.ekf_ready:
            # Real SITL sends no LOCAL_POSITION_NED until "EKF3 IMU0 is using GPS" (~41 s).
            return None
        n, e, d = v.est_pos_ned_m
        return _LOCAL_POSITION_NED(self.time_boot_ms, n, e, d, v.vn, v.ve, v.vd)

    def _attitude(self, ch: _Channel) -> object:
        v = self.veh
        return _ATTITUDE(self.time_boot_ms, v.roll, v.pitch, v.yaw,
                                      0.0, 0.0, v.yaw_rate)

    def _attitude_quaternion(self, ch: _Channel) -> object:
        v = self.veh
        cr, sr = math.cos(v.roll / 2), math.sin(v.roll / 2)
        cp, sp = math.cos(v.pitch / 2), math.sin(v.pitch / 2)
        cy, sy = math.cos(v.yaw / 2), math.sin(v.yaw / 2)
        return ch.enc.attitude_quaternion_encode(
            self.time_boot_ms, cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy, 0.0, 0.0, v.yaw_rate)

    def _vfr_hud(self, ch: _Channel) -> object:
        v = self.veh
        gs = math.hypot(v.vn, v.ve)
        thr = 0 if not v.armed else (10 if v.land_complete else
                                     int(max(0, min(100, 40 * (1 - v.ad / vh.GRAVITY_MSS)))))
        alt = v.cfg.home_alt_m - v.est_pos_ned_m[2]
        return _VFR_HUD(gs, gs, int(math.degrees(v.yaw) % 360), thr, alt, -v.vd)

    def _system_time(self, ch: _Channel) -> object:
        return _SYSTEM_TIME(self._epoch0_us + int(self.veh.t_s * 1e6),
                                         self.time_boot_ms)

    def _battery_status(self, ch: _Channel) -> object:
        v = self.veh
        cells = [int(v.batt_voltage_v * 1000)] + [65535] * 9
        return ch.enc.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            int(v.batt_current_a * 100), int(v.batt_used_mah),
            int(v.batt_used_mah * 11.1 * 36 / 1000), v.battery_remaining_pct)

    def _ekf_status_report(self, ch: _Channel) -> object:
        # MAVSDK 4.1's set_rate_health asks for SYS_STATUS *and* EKF_STATUS_REPORT; its
        # local/global position health follows these flags for ArduPilot.
        v = self.veh
        if v.t_s < 0.14 * v.cfg.ready_s:
            flags = S.EKF_UNINITIALIZED                   # real SITL: 0x400 before EKF init
        elif v.ekf_ready:
            flags = (S.EKF_ATTITUDE | S.EKF_VELOCITY_HORIZ | S.EKF_VELOCITY_VERT
                     | S.EKF_POS_HORIZ_REL | S.EKF_POS_HORIZ_ABS | S.EKF_POS_VERT_ABS
                     | S.EKF_PRED_POS_HORIZ_REL | S.EKF_PRED_POS_HORIZ_ABS)
        else:   # real SITL until "is using GPS": 0xa7 (const-position mode)
            flags = (S.EKF_ATTITUDE | S.EKF_VELOCITY_HORIZ | S.EKF_VELOCITY_VERT
                     | S.EKF_POS_VERT_ABS | S.EKF_CONST_POS_MODE)
        return _EKF_STATUS_REPORT(flags, 0.02, 0.01, 0.01, 0.02, 0.0, 0.0)

    def _rc_channels(self, ch: _Channel) -> object:
        # SITL's default RC: sticks centred, throttle low.
        chans = [1500, 1500, 1000, 1500] + [1000] * 4 + [0] * 10
        return ch.enc.rc_channels_encode(self.time_boot_ms, 8, *chans, 255)

    def _home_position(self, ch: _Channel) -> object | None:
        v = self.veh
        if not v.home_set:
            return None
        hn, he, hd = v.home_ned
        lat, lon, alt = v.location(hn, he, hd)
        return ch.enc.home_position_encode(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            hn, he, hd, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            self._epoch0_us + int(v.t_s * 1e6))

    def _gps_global_origin(self, ch: _Channel) -> object | None:
        v = self.veh
        if not v.home_set:
            return None
        return _GPS_GLOBAL_ORIGIN(
            int(round(v.cfg.home_lat_deg * 1e7)), int(round(v.cfg.home_lon_deg * 1e7)),
            int(round(v.cfg.home_alt_m * 1000)), self._epoch0_us + int(v.t_s * 1e6))

    def _extended_sys_state(self, ch: _Channel) -> object:
        return _EXTENDED_SYS_STATE(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                self.veh.landed_state)

    def _autopilot_version(self, ch: _Channel) -> object:
        major, minor, patch = AP_VERSION
        sw = (major << 24) | (minor << 16) | (patch << 8) | FW_TYPE_DEV
        custom = list(b"fgcsbsim")
        return ch.enc.autopilot_version_encode(
            CAPABILITIES, sw, sw, 0, 0, custom, [0] * 8, [0] * 8, 0x1209, 0x5740,
            0x46475300 + self.cfg.sysid, [self.cfg.sysid] + [0] * 17)

    def _target_mask(self) -> int:
        v = self.veh
        yaw_bits = (0 if v.yaw_target is not None else YAW_IGNORE) | (
            0 if v.yaw_rate_target is not None else YAW_RATE_IGNORE)
        if v.sub in (vh.SUB_POS, vh.SUB_TAKEOFF):
            return VEL_IGNORE | ACC_IGNORE | yaw_bits
        if v.sub == vh.SUB_VELACCEL:
            return POS_IGNORE | yaw_bits
        if v.sub == vh.SUB_ACCEL:
            return POS_IGNORE | VEL_IGNORE | yaw_bits
        return yaw_bits

    def _position_target_local_ned(self, ch: _Channel) -> object | None:
        v = self.veh
        if v.mode != vh.GUIDED:
            return None  # ArduCopter reports guided targets only in GUIDED
        return _POSITION_TARGET_LOCAL_NED(
            self.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, self._target_mask(),
            v.tp_n, v.tp_e, v.tp_d, v.tv_n, v.tv_e, v.tv_d, v.ta_n, v.ta_e, v.ta_d,
            v.yaw_target or 0.0, v.yaw_rate_target or 0.0)

    def _position_target_global_int(self, ch: _Channel) -> object | None:
        v = self.veh
        if v.mode != vh.GUIDED:
            return None
        lat, lon, _ = v.location(v.tp_n, v.tp_e, v.tp_d)
        return _POSITION_TARGET_GLOBAL_INT(
            self.time_boot_ms, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, self._target_mask(),
            int(lat * 1e7), int(lon * 1e7), -v.tp_d, v.tv_n, v.tv_e, v.tv_d,
            v.ta_n, v.ta_e, v.ta_d, v.yaw_target or 0.0, v.yaw_rate_target or 0.0)

    # ================================================================== messages in
    def _for_me(self, msg: object) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.cfg.sysid) and tc in (0, COMPID)

    def _ack(self, ch: _Channel, msg: object, command: int, result: int) -> None:
        self._send(ch, _COMMAND_ACK(command, result, 0, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()))

    def _on_command_long(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self._command(ch, msg, msg.command, params, -1)

    def _on_command_int(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(ch, msg, msg.command, params, msg.frame)

    def _command(self, ch: _Channel, msg: object, command: int, params: tuple,
                 frame: int) -> None:
        handler = self._commands.get(command)
        result = UNSUPPORTED if handler is None else handler(ch, params, frame, msg)
        if result is not None:
            self._ack(ch, msg, command, result)
        if self.veh.statustexts:
            self._flush_statustexts()

    def _refuse(self, text: str | None, severity: int = vh.SEV_CRITICAL) -> int:
        if text:
            self.veh.text(severity, text)
        return FAILED

    def _cmd_arm_disarm(self, ch, p, frame, msg) -> int:
        # GCS_MAVLINK::handle_command_component_arm_disarm; magic p2 values force.
        if p[0] == 1.0:
            ok, why = self.veh.arm(force=p[1] in (2989.0, 21196.0))
        elif p[0] == 0.0:
            ok, why = self.veh.disarm(force=p[1] == 21196.0)
        else:
            return UNSUPPORTED
        return ACCEPTED if ok else self._refuse(why)

    def _set_mode(self, mode: int) -> int:
        ok, why = self.veh.set_mode(mode)
        return ACCEPTED if ok else self._refuse(why, vh.SEV_WARNING)

    def _cmd_set_mode(self, ch, p, frame, msg) -> int:
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return UNSUPPORTED
        return self._set_mode(int(p[1]))

    def _cmd_takeoff(self, ch, p, frame, msg) -> int:
        # handle_MAV_CMD_NAV_TAKEOFF: COMMAND_LONG means relative altitude; COMMAND_INT must
        # say so (else DENIED). Altitude is above home.
        if frame >= 0 and frame not in GLOBAL_REL_FRAMES:
            return DENIED
        ok, why = self.veh.takeoff(p[6])
        return ACCEPTED if ok else self._refuse(why)

    def _cmd_land(self, ch, p, frame, msg) -> int:
        return self._set_mode(vh.LAND)

    def _cmd_rtl(self, ch, p, frame, msg) -> int:
        return self._set_mode(vh.RTL)

    def _cmd_set_message_interval(self, ch, p, frame, msg) -> int:
        # GCS_MAVLINK::set_message_interval (intervals in µs; 0 = default, -1 = stop).
        msgid, interval_us = int(p[0]), p[1]
        if p[2] != 0:
            return DENIED
        if msgid not in self._builders:
            self.veh.text(vh.SEV_INFO, f"No ap_message for mavlink id ({msgid})")
            return DENIED
        if interval_us == -1:
            ch.intervals[msgid] = -1.0
        elif interval_us < 0:
            return DENIED
        elif interval_us == 0:
            ch.intervals.pop(msgid, None)   # back to the stream-rate default
        elif interval_us < 2500:
            self.veh.text(vh.SEV_INFO, f"Requested rate for message ID {msgid} too fast. "
                                       "Increase SCHED_LOOP_RATE")
            return DENIED                   # faster than the 400 Hz main loop
        else:
            ch.intervals[msgid] = min(interval_us, 60e6) * 1e-6
        ch.next_due.pop(msgid, None)
        ch.streams = None
        ch.next_any_due = 0.0
        return ACCEPTED

    def _cmd_get_message_interval(self, ch, p, frame, msg) -> int:
        msgid = int(p[0])
        if msgid not in self._builders:
            return DENIED
        iv = self._interval_s(ch, msgid)
        self._send(ch, ch.enc.message_interval_encode(msgid, -1 if iv is None else int(iv * 1e6)))
        return ACCEPTED

    def _cmd_request_message(self, ch, p, frame, msg) -> int:
        builder = self._builders.get(int(p[0]))
        if builder is None:
            return FAILED
        out = builder(ch)
        # ArduPilot acks, then sends the message when it can (nothing if, e.g., no home yet).
        self._ack(ch, msg, mavlink.MAV_CMD_REQUEST_MESSAGE, ACCEPTED)
        if out is not None:
            self._send(ch, out)
        return None

    def _cmd_request_capabilities(self, ch, p, frame, msg) -> int:
        if int(p[0]) == 1:
            self._send(ch, self._autopilot_version(ch))
        return ACCEPTED

    def _cmd_get_home(self, ch, p, frame, msg) -> int:
        out = self._home_position(ch)
        if out is None:
            return FAILED
        self._send(ch, out)
        return ACCEPTED

    def _cmd_change_speed(self, ch, p, frame, msg) -> int:
        # handle_MAV_CMD_DO_CHANGE_SPEED: p1 speed type (0/1 horizontal, 2 climb, 3 descent).
        if not p[1] > 0:
            return DENIED
        kind = int(p[0])
        if kind not in (0, 1, 2, 3):
            return DENIED
        v = self.veh
        if v.mode not in (vh.GUIDED, vh.AUTO, vh.RTL):
            return FAILED            # set_speed_*_cms is only implemented by the auto modes
        if kind in (0, 1):
            v.speed_override_mps = float(p[1])
        elif kind == 2:
            v.speed_up_override_mps = float(p[1])
        else:
            v.speed_dn_override_mps = float(p[1])
        return ACCEPTED

    def _cmd_condition_yaw(self, ch, p, frame, msg) -> int:
        ok = self.veh.set_yaw(p[0], p[1], int(p[2]), bool(p[3]))
        return ACCEPTED if ok else FAILED

    def _cmd_reposition(self, ch, p, frame, msg) -> int:
        if frame < 0:
            return UNSUPPORTED   # ArduPilot accepts DO_REPOSITION only as COMMAND_INT
        v = self.veh
        if v.mode != vh.GUIDED:
            if not int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
                return FAILED
            if self._set_mode(vh.GUIDED) != ACCEPTED:
                return FAILED
        pos = self._global_to_ned(frame, p[4] * 1e-7, p[5] * 1e-7, p[6])
        if pos is None:
            return FAILED
        if v.land_complete:
            return FAILED
        v.set_guided_target(0x0DF8, pos, None, None, None, None)
        return ACCEPTED

    def _on_set_mode(self, ch: _Channel, msg: object) -> None:
        if msg.target_system not in (0, self.cfg.sysid):
            return
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = UNSUPPORTED
        else:
            result = self._set_mode(int(msg.custom_mode))
        # ArduPilot answers SET_MODE with a COMMAND_ACK whose command is the message id (11).
        self._ack(ch, msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)
        if self.veh.statustexts:
            self._flush_statustexts()

    # ---------------------------------------------------------------- guided targets
    def _on_target_local(self, ch: _Channel, msg: object) -> None:
        # The message MAVSDK re-sends at 20 Hz: written for speed (no closures, one yaw read).
        ts, tc = msg.target_system, msg.target_component
        if (ts and ts != self.cfg.sysid) or (tc and tc != COMPID):
            return
        v = self.veh
        if v.mode != vh.GUIDED:
            return  # silent, as ArduCopter
        frame = msg.coordinate_frame
        if frame not in LOCAL_FRAMES:
            v.stop_guided()
            return
        mask = msg.type_mask
        if mask & FORCE_SET and not mask & ACC_IGNORE:
            v.stop_guided()          # force inputs unsupported: ModeGuided::init(true)
            return
        body = frame in BODY_FRAMES
        yaw_now = v.yaw if body else 0.0
        cy, sy = (math.cos(yaw_now), math.sin(yaw_now)) if body else (1.0, 0.0)
        pos = vel = acc = None
        if not mask & POS_IGNORE:
            x, y, d = msg.x, msg.y, msg.z
            n, e = (x * cy - y * sy, x * sy + y * cy) if body else (x, y)
            if frame != mavlink.MAV_FRAME_LOCAL_NED:
                cn, ce, cd = v.est_pos_ned_m
                n, e, d = n + cn, e + ce, d + cd
            pos = (n, e, d)
        if not mask & VEL_IGNORE:
            vx, vy, vz = msg.vx, msg.vy, msg.vz
            if not _sane(vx, vy, vz):
                v.stop_guided()
                return
            vel = (vx * cy - vy * sy, vx * sy + vy * cy, vz) if body else (vx, vy, vz)
        if not mask & ACC_IGNORE:
            ax, ay = msg.afx, msg.afy
            acc = (ax * cy - ay * sy, ax * sy + ay * cy, msg.afz) if body else (ax, ay, msg.afz)
        yaw = None
        if not mask & YAW_IGNORE:
            yaw = vh.wrap_pi(msg.yaw + yaw_now)
        yaw_rate = None if mask & YAW_RATE_IGNORE else msg.yaw_rate
        v.set_guided_target(mask, pos, vel, acc, yaw, yaw_rate)

    def _global_to_ned(self, frame: int, lat: float, lon: float,
                       alt: float) -> tuple[float, float, float] | None:
        v = self.veh
        if frame in GLOBAL_AMSL_FRAMES:
            d = -(alt - v.cfg.home_alt_m)
        elif frame in TERRAIN_FRAMES:
            d = -alt                   # terrain is flat at the origin's height
        elif frame in GLOBAL_REL_FRAMES:
            d = v.home_ned[2] - alt    # above home
        else:
            return None
        n, e = v.ned_of(lat, lon)
        return n, e, d

    def _on_target_global(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        v = self.veh
        if v.mode != vh.GUIDED:
            return
        mask = msg.type_mask
        if mask & FORCE_SET and not mask & ACC_IGNORE:
            v.stop_guided()
            return
        pos = vel = acc = None
        if not mask & POS_IGNORE:
            pos = self._global_to_ned(msg.coordinate_frame, msg.lat_int * 1e-7,
                                      msg.lon_int * 1e-7, msg.alt)
            if pos is None or abs(msg.lat_int) > 900000000 or abs(msg.lon_int) > 1800000000:
                v.stop_guided()
                return
        if not mask & VEL_IGNORE:
            if not _sane(msg.vx, msg.vy, msg.vz):
                v.stop_guided()
                return
            vel = (msg.vx, msg.vy, msg.vz)
        if not mask & ACC_IGNORE:
            acc = (msg.afx, msg.afy, msg.afz)
        if pos is not None and vel is not None:
            if msg.coordinate_frame in TERRAIN_FRAMES:
                v.stop_guided()      # the pos-vel controller has no terrain altitude
                return
            acc = None               # set_destination_posvel: acceleration is dropped
        yaw = None if mask & YAW_IGNORE else vh.wrap_pi(msg.yaw)
        yaw_rate = None if mask & YAW_RATE_IGNORE else msg.yaw_rate
        v.set_guided_target(mask, pos, vel, acc, yaw, yaw_rate)

    # ---------------------------------------------------------------- parameters
    def _param_value(self, ch: _Channel, index: int) -> object:
        p = self.params.at(index)
        return ch.enc.param_value_encode(p.name.encode(), p.value, p.ptype,
                                         len(self.params), index)

    def _on_param_request_list(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        for i in range(len(self.params)):
            self._send(ch, self._param_value(ch, i))

    def _on_param_request_read(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self._send(ch, self._param_value(ch, msg.param_index))
            return
        name = _param_name(msg.param_id)
        found = self.params.lookup(name)
        if found is not None:
            self._send(ch, self._param_value(ch, found[0]))

    def _on_param_set(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        name = _param_name(msg.param_id)
        if not math.isfinite(msg.param_value) or self.params.set(name, msg.param_value) is None:
            return  # unknown parameter: ArduPilot does not answer
        index = self.params.index(name)
        if name.startswith("MAV") and name[3:4].isdigit():
            for c in self.channels:
                c.restart_streams()
        # ArduPilot reports the new value on every link.
        self._broadcast(lambda c: self._param_value(c, index))

    def _on_request_data_stream(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL:
            groups = [g for g in STREAM_GROUPS if g not in ("PARAMS", "ADSB")]
        else:
            g = DATA_STREAM_GROUP.get(msg.req_stream_id)
            groups = [g] if g else []
        for g in groups:
            self.params.set(f"MAV{ch.serial + 1}_{g}", rate)
        ch.restart_streams()

    # ---------------------------------------------------------------- missions, time
    def _on_mission_request_list(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        self._send(ch, ch.enc.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                   0, getattr(msg, "mission_type", 0)))

    def _on_mission_clear_all(self, ch: _Channel, msg: object) -> None:
        if not self._for_me(msg):
            return
        self._send(ch, ch.enc.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                 mavlink.MAV_MISSION_ACCEPTED,
                                                 getattr(msg, "mission_type", 0)))

    def _on_timesync(self, ch: _Channel, msg: object) -> None:
        if msg.tc1 == 0:
            now_ns = int(self.veh.t_s * 1e9)
            self._send(ch, _TIMESYNC(now_ns, msg.ts1))


def _sane(x: float, y: float, z: float) -> bool:
    """GCS_MAVLINK_Copter::sane_vel_or_acc_vector: finite and at most 1000 (m/s, m/s²)."""
    return -1000.0 <= x <= 1000.0 and -1000.0 <= y <= 1000.0 and -1000.0 <= z <= 1000.0


def _param_name(raw: object) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _print_line(line: str) -> None:
    """Log to stdout; a launcher that closed our stdout must not kill the vehicle."""
    try:
        print(line, flush=True)
    except (OSError, ValueError):
        pass
