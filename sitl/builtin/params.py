"""ArduCopter-like parameter table for the embedded simulator.

Values are ArduCopter defaults (copter 4.x, `Tools/autotest/default_params/copter.parm`
applied on top where SITL differs) in ArduPilot's own units: cm, cm/s, cm/s², centidegrees,
milliseconds, seconds, as the real parameter documents them. The simulator reads the ones that
matter live, so a PARAM_SET changes behaviour at once (as in ArduPilot).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT32 = mavlink.MAV_PARAM_TYPE_INT32
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32

#: Stream-rate groups of SERIALn MAVLink ports, ``MAVn_*`` (formerly ``SRx_*``), in Hz.
STREAM_GROUPS = ("RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION",
                 "EXTRA1", "EXTRA2", "EXTRA3", "PARAMS", "ADSB")

# (name, default, type). Order = the index reported in PARAM_VALUE.
_DEFAULTS: tuple[tuple[str, float, int], ...] = (
    ("FORMAT_VERSION", 120, INT16),
    ("MAV_SYSID", 1, INT16),          # 4.7+ name; releases before 4.7 call it SYSID_THISMAV
    ("MAV_GCS_SYSID", 255, INT16),
    ("FRAME_CLASS", 1, INT8),          # quad
    ("FRAME_TYPE", 0, INT8),           # plus (SITL --model +)
    ("ARMING_CHECK", 1, INT32),
    ("DISARM_DELAY", 10, INT8),        # s: auto-disarm when landed and armed
    ("GUID_TIMEOUT", 3, REAL32),       # s: velocity/accel targets time out
    ("GUID_OPTIONS", 0, INT32),
    ("WPNAV_SPEED", 1000, REAL32),     # cm/s horizontal speed (GUIDED position targets)
    ("WPNAV_SPEED_UP", 250, REAL32),   # cm/s climb
    ("WPNAV_SPEED_DN", 150, REAL32),   # cm/s descent
    ("WPNAV_ACCEL", 250, REAL32),      # cm/s² horizontal
    ("WPNAV_ACCEL_C", 0, REAL32),
    ("WPNAV_ACCEL_Z", 100, REAL32),    # cm/s² vertical
    ("WPNAV_RADIUS", 200, REAL32),     # cm
    ("WPNAV_JERK", 1, REAL32),
    ("WP_YAW_BEHAVIOR", 2, INT8),
    ("PSC_POSXY_P", 1.0, REAL32),
    ("PSC_VELXY_P", 2.0, REAL32),
    ("PSC_VELXY_I", 1.0, REAL32),
    ("PSC_VELXY_D", 0.25, REAL32),
    ("PSC_VELXY_IMAX", 1000, REAL32),  # cm/s²
    ("PSC_POSZ_P", 1.0, REAL32),
    ("PSC_VELZ_P", 5.0, REAL32),
    ("PSC_ACCZ_P", 0.5, REAL32),
    ("PSC_ACCZ_I", 1.0, REAL32),
    ("PSC_JERK_XY", 5.0, REAL32),      # m/s³
    ("PSC_JERK_Z", 5.0, REAL32),       # m/s³
    ("PSC_ANGLE_MAX", 0, REAL32),
    ("ANGLE_MAX", 3000, INT16),        # cdeg lean limit
    ("ATC_SLEW_YAW", 6000, REAL32),    # cdeg/s
    ("ATC_INPUT_TC", 0.15, REAL32),    # s attitude input time constant
    ("PILOT_SPEED_UP", 250, INT16),    # cm/s
    ("PILOT_SPEED_DN", 0, INT16),      # cm/s, 0 = PILOT_SPEED_UP
    ("PILOT_TKOFF_ALT", 0, REAL32),
    ("TKOFF_SLEW_TIME", 2.0, REAL32),
    ("MOT_SPOOL_TIME", 0.5, REAL32),
    ("LAND_SPEED", 50, INT16),         # cm/s final descent
    ("LAND_SPEED_HIGH", 0, INT16),     # cm/s, 0 = WPNAV_SPEED_DN
    ("LAND_ALT_LOW", 1000, INT16),     # cm
    ("RTL_ALT", 1500, INT32),          # cm
    ("RTL_ALT_FINAL", 0, INT16),       # cm
    ("RTL_SPEED", 0, INT16),           # cm/s, 0 = WPNAV_SPEED
    ("RTL_LOIT_TIME", 5000, INT32),    # ms
    ("RTL_CLIMB_MIN", 0, INT16),
    ("FS_THR_ENABLE", 0, INT8),        # copter.parm: SITL has no RC failsafe
    ("FS_GCS_ENABLE", 0, INT8),
    ("FLTMODE_CH", 5, INT8),
    ("BATT_MONITOR", 4, INT8),
    ("BATT_CAPACITY", 3300, INT32),    # mAh
    ("BATT_LOW_VOLT", 10.5, REAL32),
    ("SIM_SPEEDUP", 1, REAL32),
    ("SIM_WIND_SPD", 0, REAL32),
    ("SIM_WIND_DIR", 180, REAL32),
    ("SIM_WIND_TURB", 0, REAL32),
    ("SIM_GPS1_NOISE", 0, REAL32),
    ("EK3_ENABLE", 1, INT8),
    ("AHRS_EKF_TYPE", 3, INT8),
    ("GPS1_TYPE", 1, INT8),
    ("INS_ACCOFFS_X", 0.001, REAL32),
    ("INS_ACCOFFS_Y", 0.001, REAL32),
    ("INS_ACCOFFS_Z", 0.001, REAL32),
    ("COMPASS_OFS_X", 5, REAL32),
    ("COMPASS_OFS_Y", 13, REAL32),
    ("COMPASS_OFS_Z", -18, REAL32),
    ("LOG_BITMASK", 176126, INT32),
) + tuple(
    (f"MAV{port}_{group}", 0, INT16) for port in (1, 2, 3) for group in STREAM_GROUPS
) + tuple(
    (f"SERIAL{n}_PROTOCOL", 2, INT8) for n in (0, 1, 2)
)


def _cast(value: float, ptype: int) -> float:
    """Round a value to what a parameter of ``ptype`` can hold (ArduPilot casts, no byte-wise)."""
    if ptype == REAL32:
        return float(value)
    limit = {INT8: 127, INT16: 32767, INT32: 2**31 - 1}.get(ptype, 2**31 - 1)
    return float(max(-limit - 1, min(limit, int(round(value)))))


@dataclass
class Param:
    """One parameter: its name, current value and MAV_PARAM_TYPE."""

    name: str
    value: float
    ptype: int


class ParamStore:
    """The vehicle's parameters: ordered, typed, readable by name or index."""

    def __init__(self) -> None:
        self._params: list[Param] = [Param(n, _cast(v, t), t) for n, v, t in _DEFAULTS]
        self._by_name: dict[str, int] = {p.name: i for i, p in enumerate(self._params)}
        #: Called with the parameter after every :meth:`set` (a vectorised stepper caches values).
        self.listener: Callable[[Param], None] | None = None

    def __len__(self) -> int:
        return len(self._params)

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def get(self, name: str) -> float:
        """The value of ``name`` (KeyError if the vehicle has no such parameter)."""
        return self._params[self._by_name[name]].value

    def index(self, name: str) -> int:
        return self._by_name[name]

    def at(self, index: int) -> Param:
        return self._params[index]

    def lookup(self, name: str) -> tuple[int, Param] | None:
        i = self._by_name.get(name)
        return None if i is None else (i, self._params[i])

    def set(self, name: str, value: float) -> Param | None:
        """Set ``name`` (cast to its type); None when the vehicle has no such parameter."""
        i = self._by_name.get(name)
        if i is None:
            return None
        p = self._params[i]
        p.value = _cast(value, p.ptype)
        if self.listener is not None:
            self.listener(p)
        return p

    def load_defaults_file(self, path: Path) -> list[str]:
        """Apply an ArduPilot ``.parm`` file (``NAME VALUE`` / ``NAME,VALUE``; ``#`` comments).

        Returns the names the simulator does not model; they are still stored (a real
        ArduCopter knows most of them), so PARAM_REQUEST_READ answers for them.
        Raises ValueError naming the line for a malformed line.
        """
        unknown: list[str] = []
        for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            fields = line.replace(",", " ").split()
            if len(fields) < 2:
                raise ValueError(f"{path}:{lineno}: expected 'NAME VALUE', got {raw.strip()!r}")
            try:
                value = float(fields[1])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: value {fields[1]!r} is not a number") from None
            if self.set(fields[0], value) is None:
                unknown.append(fields[0])
                self.add(fields[0], value)
        return unknown

    def add(self, name: str, value: float) -> Param:
        """Add a parameter the simulator does not model (so reads of it still answer).

        Its type is guessed from the value: integral → INT16/INT32, else REAL32.
        """
        if len(name) > 16 or not name:
            raise ValueError(f"parameter name {name!r} is not 1..16 characters")
        if float(value).is_integer():
            ptype = INT16 if -32768 <= value <= 32767 else INT32
        else:
            ptype = REAL32
        p = Param(name, _cast(value, ptype), ptype)
        self._by_name[name] = len(self._params)
        self._params.append(p)
        return p
