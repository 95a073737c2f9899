"""What one agent is told by the orchestrator (the ``config`` message of the control channel)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from core.errors import ConfigError


@dataclass(frozen=True)
class AgentConfig:
    """Everything one agent needs (sent by the orchestrator in the ``config`` message).

    Times in mission seconds unless the name says ``wall``.
    """

    vehicle_id: int
    vehicle_ids: tuple[int, ...]
    link_url: str  #: MAVSDK connection URL, e.g. ``tcpout://127.0.0.1:5760``
    origin: tuple[float, float, float]  #: fleet ENU origin (lat_deg, lon_deg, alt_m AMSL)
    key_hex: str  #: per-run HMAC key
    epoch_wall_s: float
    speedup: float = 1.0
    dmpc: dict = field(default_factory=dict)  #: DmpcConfig fields
    transport: dict = field(default_factory=dict)  #: TransportConfig fields
    loss: dict = field(default_factory=dict)  #: LossConfig fields (fault injection)
    seed: int = 0
    setpoint_hz: float = 10.0  #: setpoint stream rate [Hz, mission time], ≥ 10
    setpoint_wall_max_hz: float = 50.0  #: cap on the wall-clock setpoint rate [Hz]
    setpoint_lead_s: float = 0.0  #: setpoints sample the plan this far ahead [s, mission]
    report_hz: float = 10.0  #: telemetry reports to the orchestrator [Hz, mission time]
    report_wall_max_hz: float = 25.0
    udp_report_s: float = 1.0  #: period of exchange statistics reports [s]
    arrive_tol_m: float = 0.3  #: within this of the goal ...
    arrive_speed_mps: float = 0.3  #: ... and slower than this counts as arrived
    replan_reset_m: float = 1.5  #: plan from the measured state when it is this far from the plan ...
    replan_reset_mps: float = 1.5  #: ... or its velocity this far from the plan's
    telemetry_timeout_s: float = 0.6  #: own telemetry older than this [s, mission] ...
    telemetry_timeout_wall_s: float = 0.1  #: ... and than this [s wall]: skip the step
    link_lost_wall_s: float = 2.0  #: no telemetry for this long [s wall] → vehicle lost
    takeoff_timeout_s: float = 60.0  #: takeoff to the slot altitude [s, mission time]
    healthy_timeout_wall_s: float = 120.0

    def __post_init__(self) -> None:
        if self.vehicle_id not in self.vehicle_ids:
            raise ConfigError(f"agent vehicle {self.vehicle_id} not among {self.vehicle_ids}")
        if not self.speedup > 0:
            raise ConfigError(f"speedup must be > 0, got {self.speedup}")
        if self.setpoint_hz < 10:
            raise ConfigError(f"setpoint_hz must be >= 10 Hz, got {self.setpoint_hz}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "AgentConfig":
        d = dict(d)
        d["vehicle_ids"] = tuple(d["vehicle_ids"])
        d["origin"] = tuple(d["origin"])
        return cls(**d)
