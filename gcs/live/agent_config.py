"""What one agent is told by the orchestrator: the ``config`` message of the control channel.

Typed all the way down: the planner's :class:`core.dmpc.DmpcConfig`, the exchange's
:class:`gcs.live.exchange.TransportConfig` and the injected faults' :class:`LossConfig` travel as
dataclasses and are rebuilt from JSON by :meth:`AgentConfig.from_dict`. Defaults come from
:mod:`core.config`. Times in mission seconds unless the name says ``wall``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

from core.config import ARRIVAL, LIVE
from core.dmpc import DmpcConfig
from core.errors import ConfigError
from core.tick import TickConfig
from gcs.live.exchange import LossConfig, TransportConfig


@dataclass(frozen=True)
class AgentConfig:
    """Everything one agent needs (sent by the orchestrator in the ``config`` message)."""

    vehicle_id: int
    vehicle_ids: tuple[int, ...]
    link_url: str  #: MAVSDK connection URL, e.g. ``tcpout://127.0.0.1:5760``
    origin: tuple[float, float, float]  #: fleet ENU origin (lat_deg, lon_deg, alt_m AMSL)
    key_hex: str  #: per-run HMAC key
    epoch_wall_s: float
    speedup: float = 1.0
    dmpc: DmpcConfig = field(default_factory=DmpcConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    loss: LossConfig = field(default_factory=LossConfig)  #: fault injection
    seed: int = 0
    setpoint_hz: float = LIVE.setpoint_hz  #: setpoint stream rate [Hz, mission time], ≥ 10
    setpoint_wall_max_hz: float = 50.0  #: cap on the wall-clock setpoint rate [Hz]
    setpoint_lead_s: float = LIVE.setpoint_lead_s  #: setpoints sample the plan this far ahead [s]
    setpoint_accel_ff: bool = LIVE.setpoint_accel_ff  #: send the plan's acceleration as feed-forward
    report_hz: float = 10.0  #: telemetry reports to the orchestrator [Hz, mission time]
    report_wall_max_hz: float = 25.0
    udp_report_s: float = 1.0  #: period of exchange statistics reports [s]
    arrive_tol_m: float = ARRIVAL.tol_m  #: within this of the goal ...
    arrive_speed_mps: float = ARRIVAL.speed_mps  #: ... and slower than this counts as arrived
    replan_reset_m: float = LIVE.replan_reset_m  #: plan from the measurement beyond this [m] ...
    replan_reset_mps: float = LIVE.replan_reset_mps  #: ... or this velocity difference [m/s]
    telemetry_timeout_s: float = LIVE.telemetry_timeout_s  #: own telemetry older than this ...
    telemetry_timeout_wall_s: float = LIVE.telemetry_timeout_wall_s  #: ... and this [wall]: skip
    link_lost_wall_s: float = LIVE.link_lost_wall_s  #: no telemetry this long [s wall]: lost
    #: after this process stalled, wait at most this long [s wall] for the telemetry queued
    #: meanwhile to drain before the next step (AgentLink.caught_up)
    stall_catch_up_wall_s: float = 1.0
    takeoff_timeout_s: float = LIVE.takeoff_timeout_s  #: takeoff to the slot altitude [s]
    healthy_timeout_wall_s: float = LIVE.healthy_timeout_wall_s
    #: fault injection: a DMPC step blocks the whole agent process for delay_step_ms [wall] with
    #: probability delay_step_p (a busy companion computer)
    delay_step_p: float = 0.0
    delay_step_ms: float = 150.0
    #: where in the step period this agent's steps fall, a fraction in [0, 1) of the period on
    #: the mission clock (the orchestrator spreads the fleet's steps over it; None: by the
    #: agent's place among its process's agents)
    step_phase: float | None = None

    def __post_init__(self) -> None:
        if self.vehicle_id not in self.vehicle_ids:
            raise ConfigError(f"agent vehicle {self.vehicle_id} not among {self.vehicle_ids}")
        if not self.speedup > 0:
            raise ConfigError(f"speedup must be > 0, got {self.speedup}")
        if self.setpoint_hz < 10:
            raise ConfigError(f"setpoint_hz must be >= 10 Hz, got {self.setpoint_hz}")
        if self.step_phase is not None and not 0.0 <= self.step_phase < 1.0:
            raise ConfigError(f"step_phase must be in [0, 1), got {self.step_phase}")

    def tick_config(self) -> TickConfig:
        """The control tick's configuration (the same rules as the offline simulator's)."""
        arrival = dataclasses.replace(ARRIVAL, tol_m=self.arrive_tol_m, speed_mps=self.arrive_speed_mps)
        return TickConfig(dmpc=self.dmpc, arrival=arrival, replan_reset_m=self.replan_reset_m,
                          replan_reset_mps=self.replan_reset_mps)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "AgentConfig":
        d = dict(d)
        d["vehicle_ids"] = tuple(d["vehicle_ids"])
        d["origin"] = tuple(d["origin"])
        d["dmpc"] = _build(DmpcConfig, d.get("dmpc") or {})
        tr = dict(d.get("transport") or {})
        tr["addresses"] = tuple(tuple(a) for a in tr.get("addresses", ()))
        d["transport"] = _build(TransportConfig, tr)
        d["loss"] = _build(LossConfig, d.get("loss") or {})
        return cls(**d)


def _build(kind: type, values: dict[str, Any]) -> Any:
    """``kind(**values)`` with JSON lists back as tuples; an unknown field is a ConfigError."""
    known = {f.name for f in fields(kind)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{kind.__name__}: unknown field(s) {', '.join(unknown)}")
    return kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
