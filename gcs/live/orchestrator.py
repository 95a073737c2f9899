"""``gcs transform``: fly the fleet from one formation to another with live distributed DMPC.

The orchestrator (this module, one process) does:

1. **preflight** (before anything starts, one-line errors): both formations resolve to the same
   count, the backend exists, every MAVLink TCP port and prediction UDP port is free;
2. starts the fleet with the backend (:mod:`sitl.backend`), each vehicle's home straight below its
   start slot, so that it takes off vertically into the start formation (when two slots stand
   above each other, on a ground layout instead: they climb vertically, and the DMPC flies them
   into the start formation as a first leg). Or, with ``--fleet``, it attaches to vehicles that
   are already running (:mod:`gcs.link.fleetfile`): probed first, taken off vertically over
   their own homes (skipped when airborne), left running at the end;
3. starts one agent process per vehicle (``python -m gcs.live.agent``, :mod:`gcs.live.agent`), each owning
   its vehicle's MAVSDK link, and talks to them over a local TCP control channel (JSON lines);
4. agents connect, wait for health, arm, take off to their slot's altitude and hold the slot;
   the orchestrator waits until every vehicle is within ``form_tol_m`` of its slot;
5. for each leg (a transform is one leg, a mission several, :mod:`gcs.live.mission`): runs the
   improved GA (``core.assign``) on the **live** positions against the leg's formation and hands
   each agent its goal; agents then plan with DMPC and exchange predictions over UDP; the leg
   ends when every vehicle has been within ``arrive_tol_m`` of its goal for the leg's hold;
6. lands where they are (when their slots and positions are r_min apart over the ground, else
   they first slide level to distinct landing spots; ``end = "rtl"`` flies back over the homes)
   or holds, stops agents and fleet, and returns a summary.

It is the single MCAP writer (agents report to it); one file per run in ``logs/``. A vehicle that
is lost (its simulator died, or its agent) is logged, pinned as a static obstacle at its last
known position for the others, named in the summary, and makes the exit code non-zero. Ctrl-C or
SIGTERM at any phase: every agent is told to land (``--land``) or hold (``--no-land``), then
agents and fleet are stopped (all gone within 5 s) and the log is closed.

Exit codes (``summary["exit_code"]``): 0 all targets met; 3 a vehicle was lost; 4 the run
completed but missed a target (separation or final error); 130 / 143 SIGINT / SIGTERM; the
error's own code (1 run failure, 2 bad input) otherwise.

Times: ``*_s`` without qualifier are mission-clock seconds (simulated time, see
:class:`gcs.live.clock.MissionClock`); ``*_wall_s`` are wall-clock seconds. MCAP log times are the
mission-clock stamps the agents give each telemetry sample on arrival (loopback: < 1 ms after the
vehicle sent it), so all vehicles' messages share one time axis; the summary's separation check
interpolates each vehicle's track at every pose sample of every other vehicle.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import os
import secrets
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from core.config import ARRIVAL, LIMITS, LIVE, PORTS, TIMING, RunConfig
from core.dmpc import COLLISION_ROWS, DmpcConfig, with_collision_rows
from core.errors import ConfigError, GcsError, InputError, SitlError, VehicleError
from core.governor import SpeedGovernor
from core.tick import live_dmpc_config
from gcs.catalog import NO_AUTOPILOT_MODEL
from gcs.live.capacity import start_scale
from gcs.live.assign_worker import AssignWorker

#: Default fleet origin: ArduPilot's CMAC test field (lat, lon, alt AMSL).
DEFAULT_ORIGIN = (-35.363261, 149.165230, 584.0)
#: The live planning margin (``core.config.LIVE.collision_margin_m``, r_plan = r_min + margin) must
#: also cover the autopilot's tracking error of the plan, which the offline model does not have:
#: measured on the embedded simulator, p95 ≈ 0.8–1.2 m during swaps (ArduCopter's position
#: controller lags an accelerating target). 0.35 m (offline default) did not keep runs ≥ r_min
#: (swap4 at speedup 8: 1.06–1.32 m in 2 of 5 runs). 0.6 m held on the embedded simulator, but real
#: ArduPilot SITL tracks worse (RMS setpoint-to-pose 0.58–0.68 m vs 0.42–0.61 m embedded, both
#: overshooting the planned 5 m/s to ~6.5 m/s while catching up): M→A went to 1.28 m in one of two
#: real runs. 1.0 m (r_plan 2.5 m): real M→A min 2.01 m (the start formation's own 2 m pair).


def python_child_env() -> dict[str, str]:
    """The environment of our Python children (agents, the assignment worker): this one, with
    the folder holding ``gcs/`` first on PYTHONPATH and one BLAS thread."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def step_phases(groups: list[list[int]]) -> dict[int, float]:
    """Each vehicle's step phase (a fraction of the period, AgentConfig.step_phase) for the agent
    processes of one host, ``groups`` (vehicle ids per process): the j-th agent of process g (of
    G, the largest carrying m) at (j + g/G)/m. One agent a process: i/G, the host's fleet spread
    evenly; several: a process's agents 1/m apart, the processes' slots interleaved, and no two
    agents of the host at one phase (j·G + g differs), a smaller last process included."""
    n_groups = max(len(groups), 1)
    m_max = max((len(ids) for ids in groups), default=1)
    out: dict[int, float] = {}
    for g, ids in enumerate(groups):
        for j, vid in enumerate(ids):
            out[vid] = (j + g / n_groups) / m_max  # < 1: j ≤ m − 1 and g/G < 1
    return out


class Interrupted(GcsError):
    """The run was interrupted by a signal."""

    def __init__(self, signame: str) -> None:
        self.signame = signame
        self.exit_code = 130 if signame == "SIGINT" else 143
        super().__init__(f"interrupted by {signame}")


#: the largest fleet the paper's planner (no autopilot model) was found safe at, offline with no
#: fault (40; at 60 and 100 it came inside r_min): a larger one is warned about
PAPER_PLANNER_TESTED_N = 40


@dataclass(frozen=True)
class TransformConfig:
    """A transform run. Distances [m], times mission [s] unless ``_wall_s``."""

    start: str = "M"
    goal: str = "A"
    n: int | None = None
    backend: str = "auto"
    ardupilot_path: str | None = None
    speedup: float = 1.0
    log_path: str | None = None
    land: bool = True
    seed: int = 0
    assign_method: str = "improved-ga"  #: a core.assign method, or "fixed" (vehicle i → slot i)
    loss_p: float = 0.0  #: injected prediction-datagram loss probability (per receiver)
    dup_p: float = 0.0  #: injected duplication probability
    delay_max_s: float = 0.0  #: injected delay, uniform in [0, delay_max_s] [s wall]
    origin: tuple[float, float, float] = DEFAULT_ORIGIN
    first_instance: int = 0  #: SITL instance of vehicle 0 (ports 5760+10·instance)
    udp_port_base: int | None = None  #: default PORTS.exchange_udp_base + first_instance
    form_tol_m: float = LIVE.form_tol_m  #: start formation reached when every vehicle is this close
    arrive_tol_m: float = ARRIVAL.tol_m  #: a vehicle has arrived within this of its goal ...
    hold_s: float = ARRIVAL.hold_s  #: ... and the run ends when all held that for this long [s]
    final_tol_m: float = ARRIVAL.final_tol_m  #: target for the final formation error (reported)
    form_timeout_s: float = 90.0
    transform_timeout_s: float = 150.0
    ready_timeout_wall_s: float = LIVE.healthy_timeout_wall_s
    #: wait this long for the landing [s, mission]; None: LIVE.land_wait_s of the highest vehicle
    land_timeout_s: float | None = None
    kill_vehicle: int | None = None  #: fault injection: SIGKILL this vehicle's simulator ...
    kill_after_s: float = 5.0  #: ... this long after the goals were sent [s]
    #: the planner; None: the defaults with the live planning margin (core.tick.live_dmpc_config)
    dmpc: DmpcConfig | None = None
    #: setpoints sample the plan this far ahead [s]; None: at its own time with a jerk-limited
    #: planner, LIVE.setpoint_lead_s ahead without (lead_s)
    setpoint_lead_s: float | None = None
    setpoint_accel_ff: bool = LIVE.setpoint_accel_ff  #: send the plan's acceleration as feed-forward
    #: the planner's jerk bound [m/s³] (None: none; core.dmpc.DmpcConfig.jerk_max_mps3)
    jerk_max_mps3: float | None = LIMITS.jerk_max_mps3
    stale_after_s: float = TIMING.stale_after_s
    #: the exchange's neighbour selection: "near" (core.reach) or "all"
    exchange: str = "near"
    #: slow the whole fleet while its DMPC steps run late (core.governor)
    governor: bool = True
    #: give each agent the orchestrator's mission clock whatever its host's wall clock says (the
    #: offset is measured over the control channel); False: trust the hosts' clocks (NTP)
    clock_sync: bool = True
    #: fault injection: (vehicle, ms): that vehicle's agent host clock runs this far ahead
    fault_clock_offset: tuple | None = None
    #: a vehicle silent this long (no telemetry, or its agent silent) is lost [s wall]
    lost_after_wall_s: float = LIVE.link_lost_wall_s
    #: fault injection: each DMPC step of every agent blocks its process for delay_ms with this
    #: probability (a busy or stalled companion computer)
    delay_step_p: float = 0.0
    delay_step_ms: float = 150.0
    #: preflight capacity: plan for this many cores (None: this machine's); refuse a fleet that
    #: does not fit unless ``force`` (gcs.live.capacity)
    cores: float | None = None
    force: bool = False
    run_dir: str | None = None  #: vehicle working dirs; default next to the log
    #: attach: fly the vehicles of this fleet file (gcs.link.fleetfile) instead of starting any
    fleet_file: str | None = None
    #: a mission file (gcs.live.mission): its legs instead of ``start`` → ``goal``
    mission_file: str | None = None
    #: how the run ends: land | rtl | hold; None: ``land`` (--land/--no-land), or the mission's
    end: str | None = None
    #: take-off altitude of vehicles that climb before the first leg [m, fleet ENU z]; None: the
    #: first formation's lowest slot
    takeoff_alt_m: float | None = None
    #: altitude of generated formations (letters, shapes) [m, fleet ENU z; the lowest slot of a
    #: vertical one]; None: core.formation.DEFAULT_ALTITUDE_M. The paper's sets and files keep theirs
    altitude_m: float | None = None
    probe_timeout_wall_s: float = 30.0  #: attach: wait this long for a vehicle's home [s wall]
    k_tight: float = 10.0  #: the paper's compactness factor: paper-N and paper-A are scaled by it
    #: logical agents per OS process on this machine (1: each its own, as on companion computers;
    #: None: :func:`gcs.live.capacity.auto_agents_per_process`); each agent keeps its own control
    #: channel, MAVLink link and UDP endpoint either way
    agents_per_process: int | None = None
    #: serve the run live to Foxglove on 127.0.0.1:live_port (gcs.runlog.live; 0: any free port)
    live_port: int | None = None
    #: plan with this model of the autopilot (core.autopilot): "prior" (ArduCopter's default
    #: parameters) or a ``gcs sitl identify`` model file (gcs.catalog.load_autopilot_model);
    #: "none" or None (default): the vehicles fly their plans exactly, the paper's planner
    autopilot_model: str | None = None
    #: the planner's collision rows (core.dmpc.COLLISION_ROWS): "paper" or "planes" (experimental)
    collision_rows: str = "paper"

    @property
    def lead_s(self) -> float:
        """How far ahead of the plan the setpoints sample it [s]: a jerk-limited plan is flown
        closest at its own time (a lead doubled the tracking error), the paper's planner 0.2 s
        ahead (the autopilot's lag)."""
        if self.setpoint_lead_s is not None:
            return self.setpoint_lead_s
        if self.autopilot is not None:
            # the setpoints reach the autopilot's loop that much later (core.autopilot delay_s):
            # sent that far ahead, the vehicle flies the plan the model predicts it from
            return self.autopilot.horizontal.delay_s
        jerk = self.dmpc.jerk_max_mps3 if self.dmpc is not None else self.jerk_max_mps3
        return LIVE.setpoint_lead_s if jerk is None else 0.0

    @property
    def autopilot_model_name(self) -> str:
        """The autopilot model as given ("prior" or a file), "none" without one."""
        return self.autopilot_model or NO_AUTOPILOT_MODEL

    def planner_warnings(self, n: int | None = None) -> list[str]:
        """What a run of ``n`` vehicles says first about its planner (logged as warnings): where
        the one it flies was measured unsafe (docs/architecture.md, "The live default")."""
        out = []
        if self.autopilot is None and n is not None and n > PAPER_PLANNER_TESTED_N:
            out.append(f"{n} vehicles: offline, with no fault, the paper's planner came inside r_min at 60 (grid -> A: "
                       "1.06 m) and 100 (circle -> grid: 0.44 m) embedded copters, where --autopilot-model prior kept "
                       "2.0 m or more (but came closer after stalls and under overload); slowed by the governor, 40 and "
                       "50 flew apart")
        if self.collision_rows == "planes" and self.autopilot is None:
            out.append("--rows planes without an autopilot model plans rows the copters do not fly, and leans on "
                       "their slack (offline circle -> grid, 40 vehicles, no stall: 0.61 m); use both")
        elif self.collision_rows == "planes":
            out.append("--rows planes is experimental: offline, fewer fleets came inside r_min after a stall (8 of 90, "
                       "the paper's planner 18), but 4 vehicles swapping with no fault came to 1.18 m when their "
                       "setpoints were 45-50 ms off the model's timing")
        elif self.autopilot is not None:
            out.append("--autopilot-model is experimental: live, after a 3 s stall of an agent process with 20 % loss, "
                       "2 of 3 runs came to 1.54 and 1.69 m (the paper's planner 2.05-2.72 m), and one of two overloaded "
                       "real-SITL fleets of 21 to 0.95 m (the paper's planner 3.02 m)")
        if self.autopilot_model == "prior" and self.fleet_file is not None:
            out.append("planning with ArduCopter's default-parameter model ('prior'); for vehicles with other "
                       "tuning or airframes, fit one (`gcs sitl identify`) and pass it as --autopilot-model FILE")
        return out

    @property
    def autopilot(self):  # noqa: ANN201
        """The loaded ``autopilot_model`` (core.autopilot.AutopilotModel), or None."""
        return self.__dict__.get("_autopilot")

    def __post_init__(self) -> None:
        if self.autopilot_model is not None:
            from gcs.catalog import load_autopilot_model

            object.__setattr__(self, "_autopilot", load_autopilot_model(self.autopilot_model))
        if not 0 < self.speedup <= 100:
            raise ConfigError(f"--speedup must be in (0, 100], got {self.speedup}")
        if not 0.0 <= self.loss_p < 1.0:
            raise ConfigError(f"--loss must be in [0, 1), got {self.loss_p}")
        if self.n is not None and self.n < 1:
            raise ConfigError(f"-n must be >= 1, got {self.n}")
        if self.first_instance < 0:
            raise ConfigError(f"first instance must be >= 0, got {self.first_instance}")
        if self.cores is not None and not self.cores > 0:
            raise ConfigError(f"--cores must be > 0, got {self.cores}")
        if not self.lost_after_wall_s > 0:
            raise ConfigError(f"--lost-after must be > 0 s, got {self.lost_after_wall_s}")
        if self.jerk_max_mps3 is not None and not (math.isfinite(self.jerk_max_mps3) and self.jerk_max_mps3 > 0):
            raise ConfigError(f"--jerk-limit must be a positive number of m/s³ (0: none), got {self.jerk_max_mps3}")
        if self.setpoint_accel_ff and self.jerk_max_mps3 is None and self.dmpc is None:
            raise ConfigError("--accel-ff needs the jerk bound (not --jerk-limit 0): the feed-forward of a plan "
                              "that is not jerk-limited flew 13 vehicles to 0.60 m")
        if self.fault_clock_offset is not None:
            v, ms = self.fault_clock_offset
            if not (isinstance(v, int) and v >= 0 and math.isfinite(float(ms))):
                raise ConfigError(f"--fault-clock-offset wants I@MS, got {v}@{ms}")
        if self.collision_rows not in COLLISION_ROWS:
            raise ConfigError(f"--rows must be one of {', '.join(COLLISION_ROWS)}, got {self.collision_rows!r}")
        if self.exchange not in ("near", "all"):
            raise ConfigError(f"--exchange must be near or all, got {self.exchange!r}")
        if self.agents_per_process is not None and self.agents_per_process < 1:
            raise ConfigError(f"--agents-per-process must be >= 1, got {self.agents_per_process}")
        if self.end is not None and self.end not in ("land", "rtl", "hold"):
            raise ConfigError(f"--end must be land, rtl or hold, got {self.end!r}")
        if self.takeoff_alt_m is not None and not 2.0 <= self.takeoff_alt_m <= 500.0:
            raise ConfigError(f"--takeoff-alt must be in [2, 500] m, got {self.takeoff_alt_m}")
        if self.altitude_m is not None and not (math.isfinite(self.altitude_m) and 2.0 <= self.altitude_m <= 500.0):
            raise ConfigError(f"--altitude must be in [2, 500] m, got {self.altitude_m}")
        if not (0.0 <= self.delay_step_p <= 1.0 and self.delay_step_ms >= 0):
            raise ConfigError(f"--fault-delay wants P@MS with P in [0, 1] and MS >= 0, got "
                              f"{self.delay_step_p}@{self.delay_step_ms}")
        if self.live_port is not None and not 0 <= self.live_port <= 65535:
            raise ConfigError(f"--live-port must be in 0..65535, got {self.live_port}")

    @property
    def udp_base(self) -> int:
        return self.udp_port_base if self.udp_port_base is not None else PORTS.exchange_udp_base + self.first_instance


# -- preflight -------------------------------------------------------------------------------------


@dataclass
class Plan:
    """What preflight decided: formations, DMPC config, backend, vehicle specs, capacity."""

    start_enu_m: np.ndarray
    goal_enu_m: np.ndarray
    start_name: str
    goal_name: str
    dmpc_cfg: Any
    backend: Any
    backend_note: str
    specs: list
    frame: Any
    capacity: Any = None  #: gcs.live.capacity.CapacityEstimate
    #: the legs to fly after the take-off (gcs.live.mission.Leg); a transform: one, the goal
    legs: tuple = ()
    #: where each vehicle takes off to [m, fleet ENU] (N×3): its start slot, or over its home
    takeoff_enu_m: np.ndarray | None = None
    homes_enu_m: np.ndarray | None = None  #: each vehicle's home [m, fleet ENU] (N×3)
    end: str = "land"  #: land | rtl | hold
    mission_name: str = ""
    link_urls: list | None = None  #: attach: each vehicle's MAVSDK URL (None: vehicles we start)
    airborne: list | None = None  #: attach: vehicles already flying (no take-off)
    probes: list | None = None  #: attach: what each vehicle said (gcs.link.fleetfile.VehicleProbe)
    origin: tuple = DEFAULT_ORIGIN  #: the fleet ENU origin (lat, lon, alt AMSL)
    takeoff_note: str = ""
    #: attach: the address of each vehicle's agent host, None: an agent this process starts
    agent_hosts: list | None = None
    #: attach: the command prefix that starts each remote agent (None: the user starts it)
    agent_launch: list | None = None
    #: where the control channel listens (host, port; 0: any free port)
    control: tuple = ("127.0.0.1", 0)

    def agent_host(self, vid: int) -> str | None:
        """The host of vehicle ``vid``'s agent when it is not this process's to start."""
        return self.agent_hosts[vid] if self.agent_hosts else None

    @property
    def exchange_host(self) -> str:
        """The address local agents' UDP endpoints bind: loopback, or with agents elsewhere, the
        control address (which they can reach)."""
        return self.control[0] if self.agent_hosts and any(self.agent_hosts) else "127.0.0.1"

    @property
    def n(self) -> int:
        return len(self.link_urls) if self.link_urls is not None else len(self.specs)

    @property
    def attached(self) -> bool:
        return self.link_urls is not None


def preflight(cfg: TransformConfig) -> Plan:
    """Check everything before anything starts; raise InputError/SitlError with one line."""
    from gcs.catalog import check_altitude_applies, resolve_formation
    from gcs.live.mission import Leg, Mission, closest_ground_pair, ground_spacing_m, load_mission
    from core.assign import METHODS
    from core.formation import ground_homes_enu_m
    from core.frames import FleetFrame, GeoPoint
    from sitl.backend import make_specs, port_free, select_backend

    if cfg.assign_method not in (*METHODS, "fixed"):
        raise ConfigError(f"unknown assignment method {cfg.assign_method!r}; known: {', '.join((*METHODS, 'fixed'))}")
    if cfg.mission_file is not None:
        mission = load_mission(cfg.mission_file, cfg.n, known_methods=tuple(METHODS), altitude_m=cfg.altitude_m)
        check_altitude_applies([mission.start, *mission.legs_spec], mission.n, cfg.altitude_m,
                               f"the formations of {cfg.mission_file}")
    else:
        start = resolve_formation(cfg.start, cfg.n, k_tight=cfg.k_tight, altitude_m=cfg.altitude_m)
        goal = resolve_formation(cfg.goal, cfg.n, k_tight=cfg.k_tight, altitude_m=cfg.altitude_m)
        check_altitude_applies([cfg.start, cfg.goal], start.n, cfg.altitude_m, f"{cfg.start!r} and {cfg.goal!r}",
                               k_tight=cfg.k_tight)
        if start.n != goal.n:
            raise InputError(f"count mismatch: start formation {cfg.start!r} has {start.n} slots, "
                             f"goal {cfg.goal!r} has {goal.n} (pass -n to resample generated letters)")
        if np.min(start.points_enu_m[:, 2]) < 2.0 or np.min(goal.points_enu_m[:, 2]) < 2.0:
            raise InputError("every formation slot must be at least 2 m above the ground (z >= 2)")
        mission = Mission(f"{start.name} → {goal.name}", start.name, start.points_enu_m.copy(),
                          (Leg(goal.name, goal.points_enu_m.copy(), cfg.hold_s),),
                          "land" if cfg.land else "hold", cfg.assign_method)
    end = cfg.end or (mission.end if cfg.land else "hold")
    n = mission.n
    base = cfg.dmpc if cfg.dmpc is not None else DmpcConfig(jerk_max_mps3=cfg.jerk_max_mps3)
    if cfg.autopilot is not None:
        base = dataclasses.replace(base, autopilot=cfg.autopilot, autopilot_accel_ff=cfg.setpoint_accel_ff)
    if cfg.collision_rows != "paper":
        base = with_collision_rows(base, cfg.collision_rows)
    r_min_m = base.r_min_m
    spot_m = spot_spacing_m(r_min_m)
    if cfg.kill_vehicle is not None and not 0 <= cfg.kill_vehicle < n:
        raise ConfigError(f"--fault-kill vehicle {cfg.kill_vehicle} is not in the fleet of {n}")
    if cfg.fault_clock_offset is not None and cfg.fault_clock_offset[0] >= n:
        raise ConfigError(f"--fault-clock-offset vehicle {cfg.fault_clock_offset[0]} is not in the fleet of {n}")
    # homes respect r_min on the ground: vertical climbs and descents in columns r_min apart keep
    # r_min in both metrics whatever the heights (the landing re-checks where they really are)
    legs = list(mission.legs)
    start_by_dmpc = False  #: the DMPC flies into the start formation (the take-off does not form it)
    link_urls = airborne = probes = agent_hosts = agent_launch = None
    control = ("127.0.0.1", 0)
    specs: list = []
    if cfg.fleet_file is not None:
        if cfg.kill_vehicle is not None:
            raise ConfigError("--fault-kill needs a fleet gcs starts (not --fleet)")
        from gcs.link.fleetfile import load_fleet_file, probe_fleet

        ff = load_fleet_file(cfg.fleet_file)
        if cfg.n is not None and cfg.n != len(ff.vehicles):
            raise InputError(f"-n {cfg.n} but fleet file {ff.path} lists {len(ff.vehicles)} vehicles")
        if len(ff.vehicles) != n:
            raise InputError(f"fleet file {ff.path} lists {len(ff.vehicles)} vehicles, the formations have {n} "
                             "slots (pass -n to resample generated letters)")
        link_urls = [v.url for v in ff.vehicles]
        agent_hosts = [v.agent for v in ff.vehicles]
        agent_launch = [v.launch for v in ff.vehicles]
        control = ff.control_address()
        if ff.remote_agents and (cfg.agents_per_process or 1) > 1:
            raise ConfigError("--agents-per-process packs agents of this machine: not with agents on other hosts")
        probes = probe_fleet(link_urls, home_timeout_s=cfg.probe_timeout_wall_s)
        origin_pt = ff.origin or probes[0].home
        frame = FleetFrame(origin_pt)
        homes = np.stack([frame.enu_from_geodetic(p.home) for p in probes])
        here = np.stack([frame.enu_from_geodetic(p.position) for p in probes])
        airborne = [bool(p.armed and (p.rel_alt_m or 0.0) > 1.0) for p in probes]
        alt = cfg.takeoff_alt_m if cfg.takeoff_alt_m is not None else float(np.min(legs[0].goal_enu_m[:, 2]))
        takeoff = np.array([here[i] if airborne[i] else [homes[i][0], homes[i][1], max(alt, homes[i][2] + 2.0)]
                            for i in range(n)], float)
        # the first leg's formation is flown into by the DMPC from where they climbed to
        if cfg.mission_file is None:
            legs = [Leg(mission.start, mission.start_enu_m.copy(), cfg.hold_s)] + legs
            start_by_dmpc = True
        ground = [i for i in range(n) if not airborne[i]]
        d, a, b = closest_ground_pair(takeoff[ground])
        if d < r_min_m:
            raise InputError(f"vehicles {ground[a]} and {ground[b]} stand {d:.2f} m apart on the ground "
                             f"(< r_min {r_min_m:g} m): they cannot take off side by side")
        backend, note = AttachedBackend(), f"attached: {n} vehicles of {ff.path}"
        takeoff_note = ("over their own homes" + (f"; {sum(airborne)} already airborne" if any(airborne) else ""))
    else:
        origin_pt = GeoPoint(*cfg.origin)
        frame = FleetFrame(origin_pt)
        if ground_spacing_m(mission.start_enu_m) >= r_min_m:
            # straight up into the start formation (ArduCopter's take-off), as the paper's test
            homes = np.column_stack([mission.start_enu_m[:, :2], np.zeros(n)])
            takeoff = mission.start_enu_m.copy()
            takeoff_note = "under the start formation"
        else:
            # slots stand above each other (a vertical formation): homes on a ground layout, a
            # vertical climb, then the DMPC flies them into the start formation as a first leg
            homes, how = ground_homes_enu_m(mission.start_enu_m, spot_m)
            if how.startswith("formation laid flat") and cfg.takeoff_alt_m is None:
                # each climbs to its own slot's altitude, then every row slides level into the
                # formation, all by the same distance: rows r_min apart in height, vehicles of a
                # row apart along it, safe by construction (no assignment: vehicle i → slot i)
                takeoff = np.column_stack([homes[:, :2], mission.start_enu_m[:, 2]])
                legs = [Leg(mission.start, mission.start_enu_m.copy(), cfg.hold_s, None, "fixed")] + legs
                start_by_dmpc = True
                takeoff_note = (f"homes: {how}; each climbs to its slot's altitude, then slides level into "
                                f"{mission.start}")
            else:
                alt = cfg.takeoff_alt_m if cfg.takeoff_alt_m is not None else max(
                    3.0, float(np.min(mission.start_enu_m[:, 2])))
                takeoff = np.column_stack([homes[:, :2], np.full(n, alt)])
                legs = [Leg(mission.start, mission.start_enu_m.copy(), cfg.hold_s)] + legs
                start_by_dmpc = True
                takeoff_note = f"homes: {how}; climb to {alt:.1f} m, then the DMPC flies into {mission.start}"
        geo = []
        for p in homes:
            g = frame.geodetic_from_enu((float(p[0]), float(p[1]), 0.0))
            geo.append((GeoPoint(g.lat_deg, g.lon_deg, origin_pt.alt_m), 0.0))
        specs = make_specs(geo, speedup=cfg.speedup, first_instance=cfg.first_instance)
        if cfg.backend == "fake":
            backend, note = FakeBackend(), "backend: fake (in-agent point masses, for tests)"
        else:
            backend, note = select_backend(cfg.backend, cfg.ardupilot_path)
    # every formation must be flyable (one line before anything starts): the DMPC's targets
    # r_min + the planner's margin apart, the one the take-off forms r_min apart
    from core.formation import Formation, check_flyable

    def scaled(name: str) -> float | None:
        return cfg.k_tight if name.startswith("paper-") else None

    kw = dict(r_min_m=r_min_m, scale_m=tuple(base.scale_m), norm_n=base.norm_n)
    # the ground is the highest home: any vehicle may be given any slot, and an attached fleet's
    # homes need not be level with its origin (a field's slope, GPS altitudes). Every slot 2 m
    # above it (the planner's floor is set from it too), or a slot 2 m above the origin could be
    # a metre above, or below, a vehicle's own ground
    ground_i = int(np.argmax(homes[:, 2]))
    ground_z = float(homes[ground_i, 2])
    # (the start formation too where the take-off climbs straight into it)
    formed = ([] if start_by_dmpc or cfg.fleet_file is not None
              else [(f"the start formation {mission.start!r}", mission.start_enu_m)])
    for what, pts in formed + [(f"leg {k + 1} formation {leg.name!r}", leg.goal_enu_m) for k, leg in enumerate(legs)]:
        low = float(np.min(pts[:, 2]))
        if low < ground_z + 2.0 - 1e-9:
            where = (f"vehicle {ground_i}'s home ({ground_z:+.2f} m from the fleet origin)" if cfg.fleet_file is not None
                     else "the ground")
            hint = ("--altitude for generated formations" + (", or the fleet file's origin" if cfg.fleet_file else ""))
            raise InputError(f"{what} comes down to {low:.2f} m, {low - ground_z:.2f} m above {where}: every slot "
                             f"must be at least 2 m above every vehicle's home ({hint})")
    if not start_by_dmpc:
        check_flyable(Formation(mission.start, mission.start_enu_m), need_m=r_min_m, k_tight=scaled(mission.start),
                      label=f"the start formation {mission.start!r}", **kw)
    for k, leg in enumerate(legs):
        check_flyable(Formation(leg.name, leg.goal_enu_m), need_m=r_min_m + base.collision_margin_m,
                      k_tight=scaled(leg.name), label=f"leg {k + 1} formation {leg.name!r}", **kw)
    back = np.column_stack([homes[:, :2], np.maximum(takeoff[:, 2], homes[:, 2] + 2.0)])  # rtl: over the homes
    # the DMPC's margin: from the formations it flies to (not the one the take-off forms)
    if cfg.dmpc is not None:
        dmpc_cfg = base
    else:
        # the formations it flies to, and the points over the homes when it flies back to them
        # (not the homes themselves: on the ground, they took the floor down to it)
        dmpc_cfg = live_dmpc_config(base, [leg.goal_enu_m for leg in legs] + ([back] if end == "rtl" else []),
                                    ground_z_m=ground_z)
    if end == "rtl":
        legs.append(Leg("return", back, 0.0, None, "fixed", fixed=True))
    # else, when the last formation's ground projection would put two vehicles on one spot, a
    # landing leg is added at the end of the run, from each vehicle's slot (landing_leg)
    from gcs.live.capacity import COSTS, estimate

    # the model and the planes' rows cost more CPU a step than the paper's planner (gcs.live.capacity)
    capacity = estimate(n, cfg.speedup, backend.kind, cores=cfg.cores,
                        model=COSTS.for_planner(cfg.autopilot is not None, cfg.collision_rows))
    beside = (f" beside other work ({capacity.others.describe()}, their fair share of the cores)"
              if capacity.others is not None else "")
    if not capacity.fits and not cfg.force:
        steps = f", and {capacity.steps_over()}" if capacity.steps_over() else ""
        raise InputError(f"{n} vehicles at speedup {cfg.speedup:g} do not fit this machine: they need "
                         f"~{capacity.demand_cores:.1f} cores of {capacity.usable_cores:.1f} usable{beside}{steps}; it "
                         f"fits up to {capacity.max_n} (fewer vehicles, a lower --speedup, or --force to try anyway)")
    if not capacity.fits:
        from core.errors import BeyondCapacityError
        from core.governor import GOVERNOR
        from gcs.live.capacity import fits_slowest, forced_max_n, slowest_demand_cores

        if not fits_slowest(capacity, GOVERNOR.scale_min):
            slowest = slowest_demand_cores(capacity, GOVERNOR.scale_min)
            raise BeyondCapacityError(f"{n} vehicles at speedup {cfg.speedup:g} cannot be flown safely here, not even with "
                             f"--force: slowed to {GOVERNOR.scale_min:.0%} they still need ~{slowest:.1f} cores of "
                             f"{capacity.usable_cores:.1f} usable{beside}, and starved agents' vehicles fly on unsupervised; "
                             f"--force flies up to {forced_max_n(capacity, GOVERNOR.scale_min)} (fewer vehicles or a lower --speedup)")
    backend.preflight(specs)
    for i in range(n):
        port = cfg.udp_base + i
        if port > 65535 or not port_free(port, socket.SOCK_DGRAM):
            raise SitlError(f"UDP port {port} for vehicle {i}'s predictions is already in use "
                            f"(another transform running?)")
    if cfg.live_port is not None:
        from gcs.runlog.live import check_port

        check_port(cfg.live_port)
    formation_legs = [leg for leg in legs if not leg.fixed]
    return Plan(takeoff.copy(), formation_legs[-1].goal_enu_m.copy(), mission.start, formation_legs[-1].name,
                dmpc_cfg, backend, note, specs, frame, capacity, legs=tuple(legs), takeoff_enu_m=takeoff,
                homes_enu_m=homes, end="land" if end == "rtl" else end, mission_name=mission.name,
                link_urls=link_urls, airborne=airborne, probes=probes, origin=origin_pt.as_tuple(),
                takeoff_note=takeoff_note, agent_hosts=agent_hosts, agent_launch=agent_launch, control=control)


def landing_wait_s(heights_m: list[float], fixed_s: float | None = None) -> float:
    """How long to wait for a fleet to land [s, mission]: ``fixed_s`` if given, else as long as
    ArduCopter's LAND takes from the highest of ``heights_m`` [m above each home]
    (``LiveConfig.land_wait_s``; NaN heights and an empty fleet count as on the ground)."""
    if fixed_s is not None:
        return float(fixed_s)
    return max((LIVE.land_wait_s(h) for h in heights_m), default=LIVE.land_wait_s(0.0))


def spot_spacing_m(r_min_m: float) -> float:
    """How far apart the ground spots the vehicles fly to with the DMPC (a home layout, landing
    spots) are [m]: far enough that even the full live planning radius lets each reach its own."""
    return r_min_m + LIVE.collision_margin_m + 0.1


def landing_leg(slots_enu_m: np.ndarray, spot_m: float):
    """The leg to fly before landing when the vehicles' slots ``slots_enu_m`` (row i: vehicle
    i's) [m, fleet ENU] stand too close over the ground. The formation laid flat: each vehicle
    slides level, at its own altitude, to (x, y + z − z_min): a row of the formation (one
    altitude) moves as one, rows are apart in height, so the slide is safe by construction, and
    the spots are apart on the ground (vehicle i to its own). Failing that (spots closer than
    ``spot_m``), a grid at the lowest altitude, assigned."""
    from core.formation import ground_homes_enu_m
    from gcs.live.mission import Leg

    slots = np.asarray(slots_enu_m, float)
    spots, how = ground_homes_enu_m(slots, spot_m)
    if how.startswith("formation laid flat") or how == "under the formation":  # (under: back onto the slots)
        return Leg("landing spots", np.column_stack([spots[:, :2], slots[:, 2]]), 0.0, None, "fixed", fixed=True)
    alt = max(float(np.min(slots[:, 2])), 3.0)
    return Leg("landing spots", np.column_stack([spots[:, :2], np.full(len(spots), alt)]), 0.0, None, "hungarian",
               fixed=True)


class _NoProcessBackend:
    """A backend that starts no vehicle process (and so has none to stop)."""

    kind = ""

    def __init__(self) -> None:
        self.procs: list = []

    def preflight(self, specs) -> None:
        pass

    def start(self, specs, run_dir, wait: bool = True, should_stop=None) -> list:
        return []

    def poll(self) -> list:
        return []

    def stop(self, timeout_s: float = 4.0) -> None:
        pass


class AttachedBackend(_NoProcessBackend):
    """Vehicles someone else runs (``--fleet``): nothing to start, and nothing of ours to stop."""

    kind = "attached"


class FakeBackend(_NoProcessBackend):
    """No vehicle processes: each agent simulates a point mass (``fake://`` links). For tests of
    the orchestration, agents, UDP exchange and log without a simulator."""

    kind = "fake"


# -- per-vehicle state the orchestrator keeps ---------------------------------------------------------


@dataclass
class VehicleState:
    vid: int
    phase: str = "starting"
    pos_enu_m: np.ndarray | None = None
    vel_enu_mps: np.ndarray | None = None
    #: acceleration feed-forward of its last setpoint [m/s², ENU] (None: none sent)
    sp_accel_enu_mps2: np.ndarray | None = None
    #: its last setpoint as of its last telemetry report, as reported: position [m], velocity
    #: [m/s] (ENU), its plan time and the report's time [s]; None until reported (read only
    #: when the vehicle is pinned: :meth:`Orchestrator._pin`)
    sp_report: tuple[list, list, float | None, float] | None = None
    t_s: float = math.nan
    mode: str = ""
    armed: bool = False
    goal_enu_m: np.ndarray | None = None
    slot_enu_m: np.ndarray | None = None
    lost: bool = False
    lost_reason: str = ""
    last_msg_wall_s: float = 0.0  #: monotonic time of the last message from its agent [s]
    pin_reach_m: float = 0.0  #: tube of its pinned obstacle while lost (it may still fly) [m]
    pin_enu_m: np.ndarray | None = None  #: its pinned obstacle's points while lost [m, ENU, (P, 3)]
    #: its goal lies inside the planning radius of a lost vehicle's pin: that vehicle's id and
    #: the goal's clearance from the pin [m, ellipsoid metric]; it cannot arrive, is not waited for
    goal_blocked: tuple[int, float] | None = None
    arrived_since_s: float | None = None
    steps: int = 0
    late: int = 0  #: late DMPC steps, and periods missed without a step (a stall)
    missed: int = 0  #: periods missed without a step
    safety_brakes: int = 0  #: steps whose plan the safety check replaced by braking
    stalled: int = 0  #: steps after a stall of the vehicle's tick (core.tick.ControlTick.stalled)
    jerk_releases: int = 0  #: steps planned without the jerk rows (core.dmpc, jerk release)
    fallbacks: int = 0
    solve_ms: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    lateness_s: list = field(default_factory=list)
    udp: dict = field(default_factory=dict)
    pred: np.ndarray | None = None
    track_t: list = field(default_factory=list)
    track_p: list = field(default_factory=list)
    final_pos_enu_m: np.ndarray | None = None
    final_goal_enu_m: np.ndarray | None = None  #: its goal in the last formation leg


#: an agent host whose clock is further than this off ours is named in a warning [s]
CLOCK_WARN_S = 0.02
#: round trips the clock measurement of an agent host takes (the shortest one counts)
CLOCK_PINGS = 5


from gcs.live.control import encode_line  # noqa: E402


class _AgentConn:
    def __init__(self, vid: int, writer: asyncio.StreamWriter) -> None:
        self.vid = vid
        self.writer = writer

    def send(self, msg: dict) -> None:
        if not self.writer.is_closing():
            self.writer.write(encode_line(msg))


class Orchestrator:
    """Runs one transform (see module docstring). ``progress`` is called with ``self`` ~4×/s."""

    def __init__(self, cfg: TransformConfig, plan: Plan, progress: Callable[["Orchestrator"], None] | None = None,
                 echo: Callable[[str], None] | None = None) -> None:
        from gcs.live.clock import MissionClock
        from gcs.runlog.writer import default_log_path

        self.cfg = cfg
        self.plan = plan
        self.n = plan.n
        from gcs.live.capacity import auto_agents_per_process, cores_available

        n_local = sum(1 for i in range(self.n) if not plan.agent_host(i))
        #: logical agents per agent process on this machine (told, or auto_agents_per_process)
        self.agents_per_process = cfg.agents_per_process or auto_agents_per_process(
            n_local, int(cfg.cores) if cfg.cores else cores_available(), plan.backend.kind)
        #: each vehicle's step phase (step_phases of the agent processes, set when they start)
        self.step_phases: dict[int, float] = {}
        self.progress = progress
        self.echo = echo or (lambda s: None)
        self.key = secrets.token_bytes(32)
        #: an agent's hello must carry this (the control channel may listen beyond loopback)
        self.token = secrets.token_hex(16)
        #: each agent host's clock minus ours [s], measured over the control channel
        self.clock_offsets_s: dict[int, float] = {}
        self.clock_rtt_s: dict[int, float] = {}
        self._clock_samples: dict[int, list[tuple[float, float]]] = {}
        self.governor = SpeedGovernor()
        self.speed_changes: list[dict] = []
        self.epoch_wall_s = time.time()
        self.clock = MissionClock(self.epoch_wall_s, cfg.speedup)
        self.log_path = Path(cfg.log_path) if cfg.log_path else default_log_path("transform")
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else self.log_path.with_suffix("")
        self.vehicles = [VehicleState(i, slot_enu_m=plan.takeoff_enu_m[i].copy()) for i in range(self.n)]
        self.phase = "preflight"
        self.conns: dict[int, _AgentConn] = {}
        self.agent_procs: dict[int, subprocess.Popen] = {}
        self.events: list[tuple[float, str, str]] = []
        self.interrupt: asyncio.Event | None = None
        self.signame = ""
        self.assignment: Any = None
        self.t_goals_s: float | None = None
        self.t_arrived_s: float | None = None  #: the last formation leg's arrival
        self.t_formation_goals_s: float | None = None  #: ... and its goals
        self.shed = 0  #: reports not logged because the run was stopping
        self.stopping = False  #: a stop signal arrived (set by the signal handler itself)
        self.assign_worker: AssignWorker | None = None
        self._deprioritised = False  #: the children's priority was lowered for the stop
        self.t_record_end_s: float | None = None  #: mission time the record ends (stop began)
        self.conflated = 0  #: superseded telemetry reports skipped because the loop was behind
        self.report_lag_s: list[float] = []  #: telemetry's age when read [s, wall]
        self.t_signal_wall: float | None = None
        self.t_start_wall = time.monotonic()
        self.logger: Any = None
        self.live: Any = None  #: gcs.runlog.live.LiveView while the run is served live
        self._server: asyncio.base_events.Server | None = None
        self._vehicle_exits: list = []
        self._killed = False
        self._last_scene_wall = 0.0
        self.cpu: dict[str, float] = {}
        self.leg_index = -1  #: the leg being flown (-1: before the first)
        self.legs_done: list[dict] = []  #: each flown leg's record (summary and log)

    # -- helpers --------------------------------------------------------------------------------
    def t_ns(self, t_s: float | None = None) -> int:
        return int(max(self.clock() if t_s is None else t_s, 0.0) * 1e9)

    def event(self, level: str, text: str, t_s: float | None = None, show: bool = True) -> None:
        t = self.clock() if t_s is None else t_s
        self.events.append((t, level, text))
        if self.logger is not None:
            self.logger.log_event(level, text, self.t_ns(t))
        if show and level in ("warning", "error"):
            self.echo(f"{level}: {text}")

    def set_phase(self, phase: str) -> None:
        self.phase = phase
        self.event("info", f"phase {phase}")
        self.echo(f"phase {phase} at t = {self.clock():.1f} s")  # progress, also when not a terminal

    def _end_command(self) -> str:
        """What the agents are told when the run ends or stops: land, or hold."""
        return "hold" if self.plan.end == "hold" else "land"

    def alive(self) -> list[VehicleState]:
        return [v for v in self.vehicles if not v.lost]

    def broadcast(self, msg: dict, only: list[int] | None = None) -> None:
        for vid, c in list(self.conns.items()):
            if only is None or vid in only:
                c.send(msg)

    async def wait_for(self, cond: Callable[[], bool], timeout_wall_s: float, what: str,
                       stretch: bool = False) -> None:
        """Wait until ``cond()``; raise Interrupted on a signal, VehicleError on timeout.
        ``stretch``: time counts at the fleet's speed scale (a slowed fleet needs longer)."""
        elapsed, last = 0.0, time.monotonic()
        while not cond():
            if self.interrupt.is_set():
                raise Interrupted(self.signame)
            now = time.monotonic()
            elapsed += (now - last) * (self.governor.scale if stretch else 1.0)
            last = now
            if elapsed > timeout_wall_s:
                raise VehicleError(f"timed out after {timeout_wall_s:.0f} s waiting for {what}"
                                   + (" (at full speed; counted slower while the fleet was slowed)"
                                      if stretch and self.governor.min_scale < 1 else ""))
            self._check_vehicles()
            await asyncio.sleep(0.05)

    # -- vehicle loss -------------------------------------------------------------------------
    def mark_lost(self, vid: int, reason: str, *, may_fly: bool = False) -> None:
        """Vehicle ``vid`` is lost: pin it as an obstacle for the others. ``may_fly``: it may
        still be flying its last setpoint (its agent went silent), so the obstacle gets the
        places its last setpoint or a frozen run along its velocity end (``core.tick.silent_ends_enu_m``) until its telemetry is
        heard again."""
        v = self.vehicles[vid]
        if v.lost:
            return
        v.lost = True
        v.lost_reason = reason
        v.phase = "lost"
        self.event("error", f"vehicle {vid} lost: {reason}")
        if may_fly and vid in self.conns:
            self.conns[vid].send({"type": "hold"})  # when its agent comes back, it holds
        self._pin(vid, may_fly)

    def _pin(self, vid: int, may_fly: bool) -> None:
        """Pin lost vehicle ``vid`` as an obstacle: at its last known position, or, when it may
        still be flying its last setpoint, over the segment it settles along
        (:func:`core.tick.silent_ends_enu_m`)."""
        from core.tick import silent_ends_enu_m

        v = self.vehicles[vid]
        if v.pos_enu_m is None:
            return
        pts, tube = v.pos_enu_m.reshape(1, 3), 0.0
        if may_fly and v.vel_enu_mps is not None:
            # silent this long, it has stopped: where it was seen, where its settling or its
            # frozen computer's run along its velocity ended (core.tick.silent_ends_enu_m)
            target = None
            if v.sp_report is not None:
                sp_p, sp_v, sp_t, tel_t = v.sp_report
                sp_v = np.asarray(sp_v, float)
                # sent at its plan time less the setpoint lead; the target has run on since
                sent = (tel_t if sp_t is None else float(sp_t)) - self.cfg.lead_s
                target = (np.asarray(sp_p, float) + sp_v * (tel_t - sent), sp_v)
            pts, tube = silent_ends_enu_m(v.pos_enu_m, v.vel_enu_mps, accel_enu_mps2=v.sp_accel_enu_mps2,
                                          target=target)
        v.pin_reach_m = tube
        v.pin_enu_m = np.asarray(pts, float).reshape(-1, 3)
        others = [u.vid for u in self.alive()]
        self.broadcast({"type": "obstacle", "vehicle": vid, "pos_enu_m": np.asarray(pts).tolist(), "tube_m": tube},
                       only=others)
        p = v.pos_enu_m
        self.event("warning", f"vehicle {vid}: others avoid its last known position ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m"
                   + (f" and the {len(pts) - 1} places its last setpoint or a frozen run along its velocity end, "
                      f"{tube:.1f} m wide" if may_fly else ""), show=False)
        self._check_blocked_goals()

    def _check_blocked_goals(self) -> None:
        """Mark each live vehicle whose goal a lost vehicle's pin blocks: its agents keep the
        planning radius (r_min + margin, plus the pin's tube, ellipsoid metric) from the pin, so
        a goal closer than that less the arrival tolerance cannot be reached. Such a vehicle
        keeps clear of the pin and is not waited for; the event and the summary name it."""
        from core.dmpc import scaled_norm

        d = self.plan.dmpc_cfg
        metric = np.array([1.0, 1.0, d.scale_z_c])
        r_plan_m = d.r_min_m + d.collision_margin_m
        for u in self.alive():
            u.goal_blocked = None
            if u.goal_enu_m is None:
                continue
            for w in self.vehicles:
                if not w.lost or w.pin_enu_m is None:
                    continue
                clear_m = float(np.min(scaled_norm(w.pin_enu_m - u.goal_enu_m, metric, d.norm_n)))
                if clear_m < r_plan_m + w.pin_reach_m - self.cfg.arrive_tol_m and (u.goal_blocked is None or clear_m < u.goal_blocked[1]):
                    u.goal_blocked = (w.vid, clear_m)
            if u.goal_blocked is not None:
                w_id, clear_m = u.goal_blocked
                self.event("warning", f"vehicle {u.vid}: its goal is {clear_m:.1f} m from lost vehicle {w_id}'s "
                           f"pinned position (planning radius {r_plan_m:.1f} m): it "
                           "cannot arrive there, keeps clear of it and is not waited for")

    def _check_vehicles(self) -> None:
        for ex in self.plan.backend.poll():
            self.mark_lost(ex.spec.index, ex.message().splitlines()[0])
        if self.phase in ("transform", "holding", "forming"):
            now = time.monotonic()
            heard = [now - v.last_msg_wall_s for v in self.vehicles if not v.lost and v.last_msg_wall_s > 0]
            # Only when this process keeps up: if most agents look silent at once, the backlog is
            # ours (a saturated machine), not theirs; declaring them lost would hold the fleet
            # on false alarms (measured at 40 vehicles with --force: 31 "lost").
            keeping_up = bool(heard) and float(np.median(heard)) < 0.5 * self.cfg.lost_after_wall_s
            for v in self.vehicles:
                silent = now - v.last_msg_wall_s
                if keeping_up and not v.lost and v.last_msg_wall_s > 0 and silent > self.cfg.lost_after_wall_s:
                    self.mark_lost(v.vid, f"agent silent for {silent:.1f} s (--lost-after "
                                   f"{self.cfg.lost_after_wall_s:g} s)", may_fly=True)
        for vid, p in self.agent_procs.items():
            if p.poll() is not None and not self.vehicles[vid].lost and self.phase not in ("stopping", "done"):
                self.mark_lost(vid, f"agent process exited with code {p.returncode}")

    # -- control channel ----------------------------------------------------------------------
    async def _serve_agent(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        from gcs.live.control import is_heavy, read_json_batches

        vid = None
        handled = 0

        def conflated(k: int) -> None:
            self.conflated += k

        def shed(line: bytes) -> bool:
            if self.stopping and is_heavy(line):
                self.shed += 1
                return True
            return False

        try:
            async for msg in read_json_batches(reader, conflated, shed=shed):
                if msg.get("type") == "hello":
                    claimed = int(msg["vehicle"])
                    peer = writer.get_extra_info("peername")
                    if not secrets.compare_digest(str(msg.get("token", "")), self.token):
                        self.event("warning", f"refused an agent hello for vehicle {claimed} from {peer}: wrong token")
                        writer.close()
                        return
                    if not 0 <= claimed < self.n or claimed in self.conns:
                        writer.close()
                        return
                    vid = claimed
                    conn = _AgentConn(vid, writer)
                    self.conns[vid] = conn
                    # its host's clock against ours, before the config that carries the epoch
                    conn.send({"type": "clock", "t_orch_s": time.time()})
                    continue
                if msg.get("type") == "clock" and vid is not None and vid not in self.clock_offsets_s:
                    now = time.time()
                    t_orch = float(msg.get("t_orch_s") or now)
                    samples = self._clock_samples.setdefault(vid, [])
                    rtt = max(now - t_orch, 0.0)
                    samples.append((rtt, float(msg["t_agent_s"]) - (t_orch + 0.5 * rtt)))
                    if len(samples) < CLOCK_PINGS:
                        self.conns[vid].send({"type": "clock", "t_orch_s": time.time()})
                        continue
                    # NTP's choice: the sample with the shortest round trip (the least queueing,
                    # on a busy machine mostly on our side), its offset good to half of it
                    rtt, offset = min(samples)
                    self.clock_offsets_s[vid], self.clock_rtt_s[vid] = offset, rtt
                    applied = self.cfg.clock_sync and bool(self.plan.agent_host(vid))
                    if applied and abs(offset) > CLOCK_WARN_S:
                        self.event("warning", f"vehicle {vid}'s agent host clock is {offset * 1e3:+.0f} ms off ours "
                                   "(corrected: its mission clock is ours)")
                    elif abs(offset) > CLOCK_WARN_S + 0.5 * rtt and self.plan.agent_host(vid):
                        self.event("warning", f"vehicle {vid}'s agent host clock is {offset * 1e3:+.0f} ms off ours "
                                   "(not corrected: --no-clock-sync)")
                    self.conns[vid].send({"type": "config", "config": self.agent_config(vid).to_dict()})
                    if self.governor.scale < 1.0:  # started slowed (over capacity), or slowed since
                        self.conns[vid].send({"type": "speed", "scale": self.governor.scale})
                    continue
                self.on_message(msg)
                handled += 1
                if handled % 32 == 0:
                    # buffered lines are read without yielding: let the signal handler and the
                    # run's own checks in between, or a backlog delays a stop by many seconds
                    await asyncio.sleep(0)
        except (ConnectionError, asyncio.IncompleteReadError, ValueError, asyncio.CancelledError):
            pass  # CancelledError: the server is shutting down (returning keeps asyncio quiet)
        finally:
            if vid is not None and self.phase not in ("stopping", "done") and not self.vehicles[vid].lost:
                self.mark_lost(vid, "agent control channel closed")

    def agent_config(self, vid: int):
        from gcs.live.agent_config import AgentConfig
        from gcs.live.exchange import LossConfig, TransportConfig

        if self.plan.link_urls is not None:
            link_url = self.plan.link_urls[vid]
        elif self.plan.backend.kind == "fake":
            p = self.plan.homes_enu_m[vid]
            link_url = f"fake://{p[0]:.6f},{p[1]:.6f}"
        else:
            link_url = f"tcpout://127.0.0.1:{self.plan.specs[vid].port}"
        loss = LossConfig(loss_p=self.cfg.loss_p, dup_p=self.cfg.dup_p, delay_min_s=0.0,
                          delay_max_s=self.cfg.delay_max_s)
        return AgentConfig(
            vehicle_id=vid, vehicle_ids=tuple(range(self.n)), link_url=link_url,
            origin=tuple(self.plan.origin), key_hex=self.key.hex(),
            # in its host's wall clock: the mission clock is ours whatever its host's clock says
            # (an agent of this host shares our clock: whatever a busy machine makes the
            # measurement read, nothing to correct)
            epoch_wall_s=self.epoch_wall_s + (self.clock_offsets_s.get(vid, 0.0)
                                              if self.cfg.clock_sync and self.plan.agent_host(vid) else 0.0),
            speedup=self.cfg.speedup, dmpc=self.plan.dmpc_cfg,
            transport=TransportConfig(host=self.plan.exchange_host, port_base=self.cfg.udp_base,
                                      stale_after_s=self.cfg.stale_after_s, select=self.cfg.exchange,
                                      addresses=self._exchange_addresses()),
            loss=loss, seed=self.cfg.seed, arrive_tol_m=self.cfg.arrive_tol_m,
            healthy_timeout_wall_s=self.cfg.ready_timeout_wall_s, setpoint_lead_s=self.cfg.lead_s,
            setpoint_accel_ff=self.cfg.setpoint_accel_ff, link_lost_wall_s=self.cfg.lost_after_wall_s, delay_step_p=self.cfg.delay_step_p,
            delay_step_ms=self.cfg.delay_step_ms, step_phase=self.step_phases.get(vid),
        )

    def _exchange_addresses(self) -> tuple:
        """(vehicle, host, UDP port) of every agent on another host."""
        return tuple((i, self.plan.agent_host(i), self.cfg.udp_base + i) for i in range(self.n)
                     if self.plan.agent_host(i))

    def on_message(self, msg: dict) -> None:
        kind = msg.get("type")
        vid = msg.get("vehicle")
        if not isinstance(vid, int) or not 0 <= vid < self.n:
            return
        v = self.vehicles[vid]
        v.last_msg_wall_s = time.monotonic()
        t_s = float(msg.get("t_s") or self.clock())
        lg = self.logger
        t_ns = self.t_ns(t_s)
        if kind == "telemetry":
            self.report_lag_s.append((self.clock() - t_s) / self.cfg.speedup)
            v.pos_enu_m = np.asarray(msg["pos_enu_m"], float)
            v.vel_enu_mps = np.asarray(msg["vel_enu_mps"], float)
            if msg.get("sp_accel_enu_mps2") is not None:
                v.sp_accel_enu_mps2 = np.asarray(msg["sp_accel_enu_mps2"], float)
            if msg.get("sp_pos_enu_m") is not None and msg.get("sp_vel_enu_mps") is not None:
                v.sp_report = (msg["sp_pos_enu_m"], msg["sp_vel_enu_mps"], msg.get("sp_t_s") or None, t_s)
            v.t_s, v.mode, v.armed = t_s, msg.get("mode", ""), bool(msg.get("armed"))
            if v.phase not in ("lost",):
                v.track_t.append(t_s)
                v.track_p.append(v.pos_enu_m)
            elif v.pin_reach_m > 0 and msg.get("phase") in ("holding", "lost"):
                # a lost vehicle heard again, its agent holding it where it is: pin it there,
                # without the reach of a vehicle that may still be flying
                self._pin(vid, False)
            lg.log_pose(vid, t_ns, v.pos_enu_m)
            if msg.get("lat_deg") is not None and math.isfinite(msg["lat_deg"]):
                lg.log_location(vid, t_ns, msg["lat_deg"], msg["lon_deg"], msg["alt_m"], v.vel_enu_mps)
            lg.log_state(vid, t_ns, v.vel_enu_mps, v.mode, v.armed, phase=msg.get("phase", ""))
            if msg.get("sp_pos_enu_m") is not None:
                lg.log_setpoint(vid, t_ns, msg["sp_pos_enu_m"], msg["sp_vel_enu_mps"],
                                accel_enu_mps2=msg.get("sp_accel_enu_mps2"), plan_t_s=msg.get("sp_t_s"))
        elif kind == "step":
            missed_now = int(msg.get("missed_steps") or 0)
            if not v.lost:
                # a lost vehicle's steps say nothing of this machine's load: one frozen for 10 s
                # came back reporting 49 missed steps, and the governor slowed the whole fleet to
                # 22 % (its neighbours then came to 1.55 m while they slowed)
                self.governor.record(time.monotonic(), 1 + missed_now, int(bool(msg.get("late"))) + missed_now)
            v.steps += 1
            v.missed += int(msg.get("missed_steps") or 0)
            v.late += int(bool(msg.get("late"))) + int(msg.get("missed_steps") or 0)
            v.safety_brakes += int(msg.get("safety") == "brake")
            v.stalled += int(bool(msg.get("stalled")))
            v.jerk_releases += int(bool(msg.get("jerk_released")))
            v.fallbacks += int(msg.get("status") != "solved")
            v.solve_ms.append(float(msg.get("solve_ms", 0.0)) + float(msg.get("build_ms", 0.0)))
            v.iterations.append(int(msg.get("iterations", 0)))
            v.lateness_s.append(float(msg.get("lateness_s", 0.0)))
            pred = msg.pop("pred_pos_enu_m", None)
            pvel = msg.pop("pred_vel_enu_mps", None)
            for k in ("type", "vehicle"):
                msg.pop(k, None)
            lg.log_dmpc_step(vid, t_ns, msg, lateness_ms=float(msg.get("lateness_s", 0.0)) * 1e3)
            if pred is not None:
                v.pred = np.asarray(pred, float)
                lg.log_prediction(vid, t_ns, float(msg.get("t0_s", t_s)), float(msg.get("h_s", 0.2)), pred, pvel)
        elif kind == "udp":
            v.udp = msg
            lg.log_udp_stats(vid, t_ns, int(msg.get("received", 0)), msg.get("dropped"),
                             age_ms={int(k): [a * 1e3 for a in v] for k, v in (msg.get("age_s_by_peer") or {}).items()},
                             sent=msg.get("sent"), age_s_mean=msg.get("age_s_mean"), age_s_p95=msg.get("age_s_p95"),
                             age_s_max=msg.get("age_s_max"), stale=msg.get("stale"), injected=msg.get("injected"),
                             late_steps=msg.get("late_steps"), steps=msg.get("steps"))
        elif kind == "phase":
            if not v.lost:
                v.phase = msg.get("phase", v.phase)
            detail = msg.get("detail") or ""
            self.event("info", f"vehicle {vid}: {msg.get('phase')}" + (f" ({detail})" if detail else ""), t_s, show=False)
            if msg.get("phase") in ("lost", "failed") and self.phase not in ("stopping", "done"):
                self.mark_lost(vid, detail or msg.get("phase"))
        elif kind == "event":
            self.event(msg.get("level", "info"), str(msg.get("text", "")), t_s)

    # -- scene ----------------------------------------------------------------------------------
    def _log_scene(self) -> None:
        now = time.monotonic()
        if now - self._last_scene_wall < 0.5:
            return
        self._last_scene_wall = now
        pos = {v.vid: v.pos_enu_m for v in self.vehicles if v.pos_enu_m is not None}
        if not pos:
            return
        t_ns = self.t_ns()
        preds = {v.vid: v.pred for v in self.vehicles if v.pred is not None and not v.lost}
        self.logger.log_scene(t_ns, pos, self.plan.dmpc_cfg.r_min_m, preds, ellipsoid_c=self.plan.dmpc_cfg.scale_z_c)
        self.logger.log_tf(t_ns, pos)

    async def _ticker(self) -> None:
        while True:
            try:
                self._log_scene()
                self._check_vehicles()
                self._maybe_kill()
                self._govern()
                if self.progress:
                    self.progress(self)
            except Exception as exc:  # noqa: BLE001 - the display must never stop the run
                self.event("warning", f"progress: {exc}", show=False)
            await asyncio.sleep(0.25)

    def _govern(self) -> None:
        """The fleet's speed scale from its steps' lateness (core.governor), while the DMPC flies."""
        if not self.cfg.governor or self.stopping or self.phase not in ("transform", "assign", "forming", "takeoff"):
            return
        before = self.governor.scale
        d = self.governor.update(time.monotonic())
        if d is None:
            return
        self.speed_changes.append({"t_s": self.clock(), "scale": d.scale, "late_fraction": d.late_fraction,
                                   "steps": d.steps})
        slowed = d.scale < before
        self.event("warning" if slowed else "info",
                   f"fleet {'slowed' if slowed else 'sped up'} to {d.scale:.0%} of its speed bounds: {d.reason()}")
        self.broadcast({"type": "speed", "scale": d.scale})

    def _maybe_kill(self) -> None:
        c = self.cfg
        if c.kill_vehicle is None or self._killed or self.t_goals_s is None:
            return
        if self.clock() - self.t_goals_s >= c.kill_after_s:
            self._killed = True
            proc = self.plan.backend.procs[c.kill_vehicle]
            self.event("warning", f"fault injection: killing vehicle {c.kill_vehicle}'s simulator (pid {proc.pid})")
            self.plan.backend.kill_vehicle(c.kill_vehicle)

    # -- the run ----------------------------------------------------------------------------------
    async def run(self) -> dict:
        from gcs.runlog.writer import RunLogger

        loop = asyncio.get_running_loop()
        self.interrupt = asyncio.Event()

        def on_signal(name: str) -> None:
            if not self.interrupt.is_set():
                self.signame = name
                self.t_signal_wall = time.monotonic()
                self.interrupt.set()
                # the landing or holding command goes out first, from the handler itself: on a
                # saturated machine the loop may take a while to get back to the run
                self.broadcast({"type": self._end_command()})
            else:  # a second signal: no more waiting for anyone
                self._kill_everything()

        def raw_handler(signum: int, _frame: Any) -> None:
            # Runs in the main thread at the next bytecode, even in the middle of a backlog of
            # agent reports (asyncio's own handlers wait for the loop to get round to them, many
            # seconds on a saturated machine): from here on reports are shed, and the loop does
            # the rest as its next callback.
            self.stopping = True
            if self.t_record_end_s is None:
                self.t_record_end_s = self.clock()
            self._deprioritise_children()  # now, not when the loop gets round to the stop
            loop.call_soon_threadsafe(on_signal, signal.Signals(signum).name)

        if self.cfg.live_port is not None:  # before the signal handlers: a failure leaves nothing behind
            from gcs.runlog.live import LiveView

            self.live = LiveView.start(self.cfg.live_port)
        previous = {sig: signal.signal(sig, raw_handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        self.logger = RunLogger(self.log_path, self.metadata(), sink=self.live,
                                on_sink_error=lambda text: self.echo(f"warning: {text}"))
        if self.live is not None:
            self.echo(self.live.banner())
        error: BaseException | None = None
        ticker = None
        try:
            self.set_phase("starting")
            ctl_host, ctl_port = self.plan.control
            try:
                self._server = await asyncio.start_server(self._serve_agent, ctl_host, ctl_port)
            except OSError as exc:
                raise InputError(f"cannot listen for agents on {ctl_host}:{ctl_port}: {exc.strerror or exc}") from None
            ctl_port = self._server.sockets[0].getsockname()[1]
            if self.cfg.assign_method != "fixed":  # before the fleet: it imports while the machine is idle
                self.assign_worker = await AssignWorker.start(python_child_env())
            self.spawn_agents(ctl_port)
            self.echo(f"starting {self.n} vehicles ({self.plan.backend_note}), {len(self._agent_processes())} agent "
                      f"processes, log {self.log_path}")
            for text in self.cfg.planner_warnings(self.n):
                self.event("warning", text)
            cap = self.plan.capacity
            if cap is not None:
                self.echo(cap.line() + ("" if cap.fits else " — over capacity, flying anyway (--force)"))
                if not cap.fits:
                    self.event("warning", f"over capacity (--force): {cap.line()}", show=False)
                    if self.cfg.governor:
                        self._start_slowed(start_scale(cap, self.governor.cfg.scale_min),
                                           "fleet starts slowed to {:.0%} of its speed bounds and step rate "
                                           "(over capacity, --force)")
            # Called from the main thread: the vehicles' parent-death signal is tied to it. The
            # wait for their ports is ours (async), so that Ctrl-C is served at once.
            self.plan.backend.start(self.plan.specs, self.run_dir, wait=False, should_stop=lambda: self.stopping)
            await self._wait_listening(getattr(self.plan.backend, "start_timeout_s", 20.0))
            self.event("info", f"fleet started: {self.plan.backend_note}")
            ticker = asyncio.create_task(self._ticker())
            self.set_phase("connecting")
            await self.wait_for(lambda: all(v.phase not in ("starting", "connecting") for v in self.vehicles),
                                self.cfg.ready_timeout_wall_s, "every vehicle ready (healthy)")
            self._raise_if_lost_before_transform()
            self.set_phase("takeoff")
            self._preload_solvers()
            self.event("info", f"take-off: {self.plan.takeoff_note}")
            airborne = self.plan.airborne or [False] * self.n
            for v in self.vehicles:
                self.conns[v.vid].send({"type": "takeoff", "slot_enu_m": v.slot_enu_m.tolist(),
                                        "airborne": bool(airborne[v.vid])})
            await self.wait_for(self._formed, self.clock.wall_period(self.cfg.form_timeout_s),
                                f"the take-off (every vehicle within {self.cfg.form_tol_m} m of its slot)")
            self._raise_if_lost_before_transform()
            for k, leg in enumerate(self.plan.legs):
                await self.fly_leg(k, leg)
            self.event("info", "every leg flown")
            await self._return_if_stacked()
            await self._descend_before_landing()
            await self.finish_flight(self.plan.end)
        except Interrupted as exc:
            error = exc
            self.event("warning", f"{exc} during phase {self.phase}: telling vehicles to "
                       f"{self._end_command()}")
            self._snapshot_final()
            self.broadcast({"type": self._end_command()})
            await asyncio.sleep(0.3)
        except GcsError as exc:
            error = exc
            self.event("error", str(exc))
            self._snapshot_final()
            self.broadcast({"type": self._end_command()})
            await asyncio.sleep(0.3)
        except Exception as exc:  # noqa: BLE001 - a bug: still land, stop everything, keep the log
            import traceback

            error = GcsError(f"internal error: {type(exc).__name__}: {exc} (traceback in {self.run_dir}/error.txt)")
            self.event("error", str(error))
            try:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                (self.run_dir / "error.txt").write_text(traceback.format_exc())
            except OSError:
                pass
            self.broadcast({"type": self._end_command()})
            await asyncio.sleep(0.3)
        finally:
            if self.t_record_end_s is None:
                self.t_record_end_s = self.clock()
            # the land or hold command is out (above, or from the signal handler): from here on
            # agents' reports are shed, so that a backlog of them never delays the stop
            self.stopping = True
            self.phase = "stopping"
            self.event("info", "phase stopping")
            if ticker:
                ticker.cancel()
            t_stop = time.monotonic()
            if self.assign_worker is not None:
                await self.assign_worker.close()
            await self.stop_all()
            t_procs = time.monotonic()
            summary = self.summary(error)
            self.logger.add_metadata("summary", summary)
            self.logger.close()
            if self.live is not None:
                self.live.close()  # after the log: the last messages went out
            t_done = time.monotonic()
            if error is not None or t_done - t_stop > 5.0:
                began = "" if self.t_signal_wall is None else f" ({t_stop - self.t_signal_wall:.1f} s after the signal)"
                self.echo(f"stopped: every process ended {t_procs - t_stop:.1f} s after the stop began{began}, the "
                          f"summary and the log took {t_done - t_procs:.1f} s more"
                          + (f"; {self.shed} reports left unlogged while stopping" if self.shed else ""))
            self.phase = "done"
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return summary

    async def _wait_listening(self, timeout_wall_s: float) -> None:
        """Until every vehicle's MAVLink TCP port listens; SitlError naming a vehicle that died."""
        from sitl.backend import listening_tcp_ports

        pending = {p.spec.port for p in self.plan.backend.procs}
        deadline = time.monotonic() + timeout_wall_s
        while pending:
            pending -= listening_tcp_ports()
            for ex in self.plan.backend.poll():
                raise SitlError(f"{ex.message()} (before its port listened)")
            if self.interrupt.is_set():
                raise Interrupted(self.signame)
            if pending and time.monotonic() > deadline:
                raise SitlError(f"no MAVLink port listening after {timeout_wall_s:.0f} s: ports {sorted(pending)[:3]}")
            await asyncio.sleep(0.05)

    def _snapshot_final(self) -> None:
        for v in self.alive():
            if v.final_pos_enu_m is None and v.pos_enu_m is not None:
                v.final_pos_enu_m = v.pos_enu_m.copy()
                v.final_goal_enu_m = v.goal_enu_m

    def _raise_if_lost_before_transform(self) -> None:
        lost = [v for v in self.vehicles if v.lost]
        if lost:
            raise VehicleError("; ".join(f"vehicle {v.vid}: {v.lost_reason}" for v in lost))

    def _formed(self) -> bool:
        self._raise_if_lost_before_transform()
        return all(v.phase == "forming" and v.pos_enu_m is not None
                   and np.linalg.norm(v.pos_enu_m - v.slot_enu_m) <= self.cfg.form_tol_m for v in self.vehicles)

    def _all_held(self, hold_s: float | None = None) -> bool:
        hold_s = self.cfg.hold_s if hold_s is None else hold_s
        now = self.clock()
        alive = self.alive()
        if not alive:
            raise VehicleError("every vehicle was lost")
        ok = True
        for v in alive:
            if v.goal_blocked is not None:  # a lost vehicle's pin sits on its goal
                continue
            inside = v.pos_enu_m is not None and np.linalg.norm(v.pos_enu_m - v.goal_enu_m) <= self.cfg.arrive_tol_m
            if inside:
                if v.arrived_since_s is None:
                    v.arrived_since_s = now
                ok &= now - v.arrived_since_s >= hold_s
            else:
                v.arrived_since_s = None
                ok = False
        return ok

    async def _unless_interrupted(self, work: "asyncio.Future[Any] | Any") -> Any:
        """Await ``work``; a stop signal meanwhile cancels it and raises Interrupted at once."""
        task = asyncio.ensure_future(work)
        stop = asyncio.ensure_future(self.interrupt.wait())
        try:
            await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
        if not task.done():
            task.cancel()
            raise Interrupted(self.signame)
        return task.result()

    def _homes_z(self) -> np.ndarray:
        """Each vehicle's home altitude (N,) [m, fleet ENU z]; 0 where the plan has no homes."""
        return self.plan.homes_enu_m[:, 2] if self.plan.homes_enu_m is not None else np.zeros(self.n)

    def _preload_solvers(self) -> None:
        """Import the assignment's solver libraries (scipy, ~0.7 s) in a thread while the fleet
        takes off, so that the first fixed leg (the descent before landing, at least) does not
        wait for it."""
        from core.assign import load_solvers

        threading.Thread(target=load_solvers, name="preload solvers", daemon=True).start()

    async def _return_if_stacked(self) -> None:
        """Before landing where they are: if two vehicles' slots or positions are closer than
        r_min over the ground (a vertical formation), fly to distinct landing spots first."""
        from gcs.live.mission import ground_spacing_m

        legs = self.plan.legs
        if self.plan.end == "hold" or (legs and legs[-1].fixed):
            return
        alive = self.alive()
        if not alive:
            return
        slots = np.stack([v.goal_enu_m if v.goal_enu_m is not None else v.pos_enu_m for v in self.vehicles])
        here = np.stack([v.pos_enu_m for v in alive])
        d = min(ground_spacing_m(here), ground_spacing_m(slots[[v.vid for v in alive]]))
        if d >= self.plan.dmpc_cfg.r_min_m:
            return
        self.event("info", f"two vehicles stand {d:.2f} m apart over the ground (< r_min): to distinct "
                   "landing spots first")
        leg = landing_leg(slots, spot_spacing_m(self.plan.dmpc_cfg.r_min_m))
        self.plan.legs = (*legs, leg)
        await self.fly_leg(len(legs), leg)

    async def _descend_before_landing(self) -> None:
        """Before LAND: the DMPC flies every vehicle straight down to ``LIVE.descend_to_m`` above
        its home (1 m above the planner's floor at least), so that the fleet comes down avoiding
        each other at the planner's speeds, and ArduCopter's LAND, which avoids nothing, only does
        the last metres. Not when no vehicle would come down 2 m or more, nor when the vehicles
        stand closer over the ground than the planner keeps them apart (they would not reach
        their spots: LAND from where they are, as before). A descent that times out lands them
        from where they are (a warning), the run goes on."""
        from core.formation import tightest_pair
        from gcs.live.mission import Leg

        if self.plan.end == "hold" or LIVE.descend_to_m <= 0:
            return
        alive = [v for v in self.alive() if v.pos_enu_m is not None]
        if not alive:
            return
        homes_z = self._homes_z()
        floor_z = float(self.plan.dmpc_cfg.workspace_min_enu_m[2])
        goals = np.stack([v.pos_enu_m if v.goal_enu_m is None or v.lost else v.goal_enu_m for v in self.vehicles]).astype(float)
        drop = 0.0
        for v in alive:
            low = max(float(homes_z[v.vid]) + LIVE.descend_to_m, floor_z + 1.0)
            if goals[v.vid, 2] > low:
                drop = max(drop, float(goals[v.vid, 2]) - low)
                goals[v.vid, 2] = low
        if drop < 2.0:  # LAND takes at most 4 s longer than the descent's own time and its leg
            return
        cfg = self.plan.dmpc_cfg
        # the low spots must be as far apart as the live margin keeps goals (live_collision_margin_m)
        need_m = cfg.r_min_m + cfg.collision_margin_m + 0.1
        spacing = tightest_pair(goals[[v.vid for v in alive]], cfg.scale_m, cfg.norm_n).scaled_m
        if spacing < need_m:
            self.event("info", f"two vehicles would stand {spacing:.2f} m apart {LIVE.descend_to_m:g} m up (the "
                       f"planner keeps {need_m:.2f} m): landing from where they are, no descent first")
            return
        k = len(self.plan.legs)
        leg = Leg("descent", goals, 0.0, None, "fixed", fixed=True)
        self.plan.legs = (*self.plan.legs, leg)
        try:
            await self.fly_leg(k, leg)
        except VehicleError as exc:
            self.event("warning", f"descent before landing: {exc}; landing from where they are")

    async def fly_leg(self, k: int, leg) -> None:
        """Leg ``k`` (:class:`gcs.live.mission.Leg`): assign on the live positions, send the goals,
        wait until every vehicle has held its goal for the leg's hold; record the leg."""
        self.leg_index = k
        self.event("info", f"leg {k + 1}/{len(self.plan.legs)}: {leg.name}")
        self._slow_start_leg(k)
        self.set_phase("assign")
        await self.assign(leg)
        t_goals = self.t_goals_s
        self.logger.log_leg(self.t_ns(t_goals), k, leg.name, "start", t_goals, {"fixed": leg.fixed})
        self.set_phase("transform")
        for v in self.vehicles:
            v.arrived_since_s = None
        await self.wait_for(lambda: self._all_held(leg.hold_s), self.clock.wall_period(self.cfg.transform_timeout_s),
                            stretch=True, what=
                            f"every vehicle at its goal of leg {k + 1} ({leg.name})")
        t_end = self.clock()
        t_arrived = max((v.arrived_since_s for v in self.alive() if v.arrived_since_s is not None), default=t_end)
        errs = {}
        for v in self.alive():
            errs[str(v.vid)] = round(float(np.linalg.norm(v.pos_enu_m - v.goal_enu_m)), 3)
            if not leg.fixed:  # the formation's final error (not the return over the homes)
                v.final_pos_enu_m = v.pos_enu_m.copy()
                v.final_goal_enu_m = v.goal_enu_m.copy()
        if not leg.fixed:
            self.t_arrived_s = t_arrived
            self.t_formation_goals_s = t_goals
        rec = {"index": k, "name": leg.name, "fixed": leg.fixed, "t_start_s": t_goals, "t_arrived_s": t_arrived,
               "t_end_s": t_end, "duration_s": t_arrived - t_goals, "hold_s": leg.hold_s,
               "max_final_error_m": max(errs.values()) if errs else None, "final_error_m": errs,
               "assignment": None if self.assignment is None else list(map(int, self.assignment.assignment))}
        self.legs_done.append(rec)
        self.logger.log_leg(self.t_ns(t_end), k, leg.name, "end", t_goals, rec)
        self.event("info", f"leg {k + 1} ({leg.name}): every vehicle arrived in {t_arrived - t_goals:.1f} s and held "
                   f"{leg.hold_s:.0f} s; final error max {rec['max_final_error_m']:.2f} m")

    def _slow_start_leg(self, k: int) -> None:
        """An over-capacity fleet (``--force``) starts each leg at the governor's floor: the
        first steps after new goals are the run's heaviest (every agent re-plans against every
        conflict at once), and the scale preflight chose was not slow enough there: 36 vehicles
        beside two CPU hogs, at 41 %, ran late at once and came to 0.96 m before the governor got
        down. Calm windows raise it again under the governor's ceiling (core.governor)."""
        cap = self.plan.capacity
        floor = self.governor.cfg.scale_min
        if cap is None or cap.fits or not self.cfg.governor or self.governor.scale <= floor:
            return
        self._start_slowed(floor, f"leg {k + 1} starts slowed to {{:.0%}} of its speed bounds (over capacity, "
                           "--force: new goals are the heaviest steps)")

    def _start_slowed(self, scale: float, why: str) -> None:
        """Set the fleet's speed scale to ``scale`` as a fresh start (core.governor: it is the
        ceiling too), record and say it (``why`` formatted with the scale), tell the agents."""
        self.governor.start_at(scale, time.monotonic())
        self.speed_changes.append({"t_s": self.clock(), "scale": scale, "late_fraction": None, "steps": 0})
        self.event("warning", why.format(scale))
        self.broadcast({"type": "speed", "scale": scale})

    async def assign(self, leg) -> None:
        """The GA on the live positions, off the event loop and out of its process (it takes
        ~20 ms at 13 vehicles but seconds at 100, and agents' reports and the signal handlers
        must keep flowing)."""

        live = np.stack([v.pos_enu_m for v in self.vehicles])
        goal = np.asarray(leg.goal_enu_m, float)
        method = leg.assign_method or self.cfg.assign_method
        if method == "fixed":  # vehicle i → slot i (paper §4.2 swap; the return home, the descent)
            # off the event loop: its scoring's first call imports scipy (0.7 s; preloaded in a
            # thread while the fleet takes off, _preload_solvers)
            res = await asyncio.to_thread(_fixed_assignment, live, goal)
        else:
            # in its own process (gcs.live.assign_worker), started before the fleet
            if self.assign_worker is None:
                self.assign_worker = await AssignWorker.start(python_child_env())
            res = await self._unless_interrupted(self.assign_worker.assign(
                start_enu_m=live, goal_enu_m=goal, method=method, seed=self.cfg.seed + max(self.leg_index, 0)))
        self.assignment = res
        t = self.clock()
        self.logger.log_assignment(self.t_ns(t), res, start_enu_m=live, goal_enu_m=goal)
        self.event("info", f"assignment ({res.method}): {list(res.assignment)} d_sum {res.d_sum_m:.1f} m, "
                   f"t_max {res.t_max_s:.1f} s, crossings {res.crossings}, cost {res.cost:.3f}")
        self.t_goals_s = t
        # every vehicle's last known state goes with the goals: an agent that has not yet heard a
        # neighbour (a starved one may not have published) still avoids it where it was
        fleet = [{"vehicle": v.vid, "t_s": v.t_s, "pos_enu_m": v.pos_enu_m.tolist(),
                  "vel_enu_mps": v.vel_enu_mps.tolist()} for v in self.vehicles
                 if not v.lost and math.isfinite(v.t_s) and v.pos_enu_m is not None and v.vel_enu_mps is not None]
        for v in self.vehicles:
            v.goal_enu_m = goal[res.assignment[v.vid]].copy()
            if v.vid in self.conns:
                self.conns[v.vid].send({"type": "goal", "goal_enu_m": v.goal_enu_m.tolist(), "fleet": fleet,
                                        "vel_max_xy_mps": leg.vel_max_xy_mps, "leg": self.leg_index})
        if any(v.lost for v in self.vehicles):
            self._check_blocked_goals()

    async def finish_flight(self, end: str) -> None:
        """``end``: land (where they are) or hold."""
        alive_ids = [v.vid for v in self.alive()]
        homes_z = self._homes_z()
        if end != "hold":
            self.set_phase("landing")
            self.broadcast({"type": "land"}, only=alive_ids)

            def landed() -> bool:
                # The agent's land() returns once disarmed (ArduCopter disarms on touchdown); wait
                # for its disarmed state report too, so the log's last state says so.
                return all(not v.armed and (v.phase == "landed" or (v.pos_enu_m is not None
                                                                   and v.pos_enu_m[2] - homes_z[v.vid] < 0.5))
                           for v in self.alive())

            try:
                heights = [float(v.pos_enu_m[2] - homes_z[v.vid]) for v in self.alive() if v.pos_enu_m is not None]
                await self.wait_for(landed, self.clock.wall_period(landing_wait_s(heights, self.cfg.land_timeout_s)),
                                    "landing")
                self.event("info", "landed")
            except VehicleError as exc:
                self.event("warning", str(exc))
        else:
            self.set_phase("holding")
            self.broadcast({"type": "hold"}, only=alive_ids)
            await asyncio.sleep(0.2)

    def spawn_agents(self, ctl_port: int) -> None:
        """One process per ``agents_per_process`` agents (``python -m gcs.live.agent``); every
        vehicle of a process that dies is lost (``_check_vehicles``). An agent on another host
        is started with its fleet entry's ``launch`` prefix, or by the user (the command is
        printed); either way it connects back to the control address with the run's token."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        env = python_child_env()
        k = self.agents_per_process
        local = [i for i in range(self.n) if not self.plan.agent_host(i)]
        groups = [local[i:i + k] for i in range(0, len(local), k)]
        groups += [[i] for i in range(self.n) if self.plan.agent_host(i)]
        # per host: steps contend for the cores of the host they run on
        by_host: dict[str, list[list[int]]] = {}
        for ids in groups:
            by_host.setdefault(self.plan.agent_host(ids[0]) or "", []).append(ids)
        self.step_phases = {vid: ph for host_groups in by_host.values() for vid, ph in step_phases(host_groups).items()}
        control = f"{self.plan.control[0]}:{ctl_port}"
        for ids in groups:
            if self.stopping:  # a stop signal while they start: start no more
                break
            name = f"agent-{ids[0]}" if len(ids) == 1 else f"agents-{ids[0]}-{ids[-1]}"
            who = ["--vehicle", str(ids[0])] if len(ids) == 1 else ["--vehicles", ",".join(map(str, ids))]
            args = [sys.executable, "-m", "gcs.live.agent", "--control", control, *who, "--token", self.token]
            fco = self.cfg.fault_clock_offset
            if fco is not None and fco[0] in ids:
                args += ["--fault-clock-offset-ms", f"{float(fco[1]):g}"]
            remote = self.plan.agent_host(ids[0])
            prefix: list[str] = []
            if remote:
                launch = (self.plan.agent_launch or [None] * self.n)[ids[0]]
                if not launch:
                    self.echo(f"vehicle {ids[0]}: start its agent on {remote}: "
                              f"{' '.join(shlex.quote(a) for a in ['python', *args[1:], '--connect-timeout', '60'])}")
                    continue
                prefix = shlex.split(launch)
                args = [*args, "--no-pdeathsig", "--connect-timeout", "30"]
            out = open(self.run_dir / f"{name}.log", "wb")
            try:
                # Own session: a terminal Ctrl-C reaches only the orchestrator, which then lands
                # the vehicles through the agents. PR_SET_PDEATHSIG + the control channel end an
                # agent whose orchestrator died.
                proc = subprocess.Popen(
                    [*prefix, *args], stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                    start_new_session=True, env=env, close_fds=True)
            except OSError as exc:
                raise InputError(f"vehicle {ids[0]}: cannot start its agent ({' '.join(prefix[:2])}...): "
                                 f"{exc.strerror or exc}") from None
            finally:
                out.close()
            for i in ids:
                self.agent_procs[i] = proc

    def _agent_processes(self) -> list:
        """The agent processes, each once (several vehicles may share one)."""
        seen: dict[int, Any] = {}
        for p in self.agent_procs.values():
            seen.setdefault(id(p), p)
        return list(seen.values())

    def _kill_everything(self) -> None:
        """SIGKILL every agent and vehicle process now (a second Ctrl-C or SIGTERM)."""
        self.echo("second signal: killing every agent and vehicle process now")
        if self.assign_worker is not None:
            self.assign_worker.kill()
        for p in self.agent_procs.values():
            if p.poll() is None:
                p.kill()
        for vp in self.plan.backend.procs:
            if vp.popen.poll() is None:
                vp.popen.kill()

    async def stop_all(self) -> None:
        """Stop agents (stop command, then SIGTERM, then SIGKILL) and the fleet: ≤ ~4 s."""
        self._record_cpu()
        self._deprioritise_children()
        self.broadcast({"type": "stop"})
        for vid, p in self.agent_procs.items():
            if vid not in self.conns and p.poll() is None:
                p.terminate()  # not connected yet: nothing to tell it
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and any(p.poll() is None for p in self.agent_procs.values()):
            await asyncio.sleep(0.05)
        for p in self.agent_procs.values():
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline and any(p.poll() is None for p in self.agent_procs.values()):
            await asyncio.sleep(0.05)
        for p in self.agent_procs.values():
            if p.poll() is None:
                p.kill()
        deadline = time.monotonic() + 0.5  # one deadline for all, not half a second each
        for p in self.agent_procs.values():
            try:
                p.wait(timeout=max(0.01, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        from gcs.live.agent import WATCHDOG_EXIT_CODE

        for vid, p in sorted(self.agent_procs.items()):
            if p.returncode == WATCHDOG_EXIT_CODE:
                self.event("warning", f"vehicle {vid}: agent shutdown overran its deadline; the agent was forced to exit")
        for c in self.conns.values():
            c.writer.close()
        if self._server is not None:
            self._server.close()
        self.plan.backend.stop(timeout_s=2.0)

    def _deprioritise_children(self) -> None:
        """On a saturated machine this process gets 1/(2N+1) of the CPU: lower the children's
        priority so that stopping them is not starved (they still get what it leaves)."""
        if self._deprioritised:
            return
        self._deprioritised = True
        for pid in [p.pid for p in self.agent_procs.values()] + [vp.pid for vp in self.plan.backend.procs]:
            try:
                os.setpriority(os.PRIO_PROCESS, pid, 10)
            except OSError:
                pass

    def _record_cpu(self) -> None:
        from sitl.backend import proc_cpu_s

        agents = [proc_cpu_s(p.pid) for p in self._agent_processes()]
        sims = self.plan.backend.vehicle_cpu_s() if self.plan.backend.procs else []
        try:
            ru = os.times()
            self.cpu["orchestrator_s"] = ru.user + ru.system
        except OSError:
            pass
        wall = max(time.monotonic() - self.t_start_wall, 1e-3)
        self.cpu["agents_s"] = float(sum(a for a in agents if a))
        self.cpu["simulators_s"] = float(sum(s for s in sims if s))
        # per vehicle (an agent process may carry several)
        self.cpu["agent_mean_pct_of_core"] = 100.0 * self.cpu["agents_s"] / max(len(self.agent_procs), 1) / wall
        self.cpu["agent_processes"] = len(agents)
        self.cpu["simulator_mean_pct_of_core"] = 100.0 * self.cpu["simulators_s"] / max(len(sims), 1) / wall
        self.cpu["orchestrator_pct_of_core"] = 100.0 * self.cpu.get("orchestrator_s", 0.0) / wall
        self.cpu["wall_s"] = wall  # what the percentages are of: from the orchestrator's start to the stop

    # -- metadata and summary ---------------------------------------------------------------------
    def run_config(self) -> RunConfig:
        """The run's effective configuration (logged; the analysis reads it back)."""
        d = self.plan.dmpc_cfg
        return d.run_config(
            arrival=dataclasses.replace(ARRIVAL, tol_m=self.cfg.arrive_tol_m, hold_s=self.cfg.hold_s,
                                        final_tol_m=self.cfg.final_tol_m),
            ports=dataclasses.replace(PORTS, exchange_udp_base=self.cfg.udp_base - self.cfg.first_instance),
            live=dataclasses.replace(LIVE, collision_margin_m=d.collision_margin_m,
                                     setpoint_lead_s=self.cfg.lead_s,
                                     setpoint_accel_ff=self.cfg.setpoint_accel_ff, form_tol_m=self.cfg.form_tol_m),
        )

    def metadata(self) -> dict:
        from gcs.link.fleetfile import probes_to_dict

        cfg = dataclasses.asdict(self.cfg)
        return {
            "mission": {"kind": "mission" if self.cfg.mission_file else "transform", "name": self.plan.mission_name,
                        "start": self.plan.start_name, "goal": self.plan.goal_name, "n": self.n,
                        "start_enu_m": self.plan.start_enu_m.tolist(), "goal_enu_m": self.plan.goal_enu_m.tolist(),
                        "legs": [dict(leg.to_dict(), goal_enu_m=np.asarray(leg.goal_enu_m).tolist())
                                 for leg in self.plan.legs],
                        "end": self.plan.end, "takeoff": self.plan.takeoff_note,
                        "homes_enu_m": None if self.plan.homes_enu_m is None else self.plan.homes_enu_m.tolist()},
            "config": {"transform": cfg, "dmpc": dataclasses.asdict(self.plan.dmpc_cfg),
                       "run": self.run_config().to_dict(),
                       "clock": {"epoch_wall_s": self.epoch_wall_s, "speedup": self.cfg.speedup}},
            "backend": {"name": self.plan.backend.kind, "description": self.plan.backend_note,
                        "speedup": self.cfg.speedup,
                        "vehicles": [{"index": s.index, "instance": s.instance, "sysid": s.sysid, "port": s.port,
                                      "home": list(s.home.as_tuple())} for s in self.plan.specs]
                        if not self.plan.attached else probes_to_dict(self.plan.probes)},
        }

    def summary(self, error: BaseException | None) -> dict:
        from core.separation import verdict_from_tracks

        safety = self.plan.dmpc_cfg.safety
        from core.separation import unobserved_intervals

        # poses further apart than 1 s: the vehicle was unobserved in between (its agent was
        # frozen): not judged there, and said so
        sep = verdict_from_tracks(safety, [np.asarray(v.track_t) for v in self.vehicles],
                                  [np.asarray(v.track_p).reshape(-1, 3) for v in self.vehicles], max_gap_s=1.0)
        unobserved = {str(v.vid): round(sum(b - a for a, b in unobserved_intervals(np.asarray(v.track_t), 1.0)), 2)
                      for v in self.vehicles}
        unobserved = {k: x for k, x in unobserved.items() if x > 0}
        # the record's tail: a vehicle still flying whose last logged pose is older than a second
        # was unobserved to the end (the orchestrator fell behind its reports): not judged, said
        t_end = self.t_record_end_s if self.t_record_end_s is not None else self.clock()
        tail = {str(v.vid): round(t_end - v.track_t[-1], 2) for v in self.vehicles
                if not v.lost and v.track_t and t_end - v.track_t[-1] > 1.0 and v.phase not in ("landed",)}
        # a lost vehicle was unobserved from its last logged pose on (it may still have flown
        # there): not judged then either, and said so
        for v in self.vehicles:
            if v.lost and v.track_t and t_end - v.track_t[-1] > 1.0:
                unobserved[str(v.vid)] = round(unobserved.get(str(v.vid), 0.0) + t_end - v.track_t[-1], 2)
        lag = np.asarray(self.report_lag_s, float)
        errs = {}
        for v in self.vehicles:
            goal = v.final_goal_enu_m if v.final_goal_enu_m is not None else v.goal_enu_m
            if goal is not None and v.final_pos_enu_m is not None and not v.lost:
                errs[v.vid] = float(np.linalg.norm(v.final_pos_enu_m - goal))
        steps = sum(v.steps for v in self.vehicles)
        late = sum(v.late for v in self.vehicles)
        missed = sum(v.missed for v in self.vehicles)
        brakes = sum(v.safety_brakes for v in self.vehicles)
        solve = np.concatenate([np.asarray(v.solve_ms, float) for v in self.vehicles]) if steps else np.zeros(0)
        iters = np.concatenate([np.asarray(v.iterations, float) for v in self.vehicles]) if steps else np.zeros(0)
        lat = np.concatenate([np.asarray(v.lateness_s, float) for v in self.vehicles]) if steps else np.zeros(0)
        dropped: dict[str, int] = {}
        received = sent = datagrams = far_skipped = injected_lost = 0
        for v in self.vehicles:
            datagrams += int(v.udp.get("datagrams_sent", 0) or 0)
            far_skipped += int(v.udp.get("far_skipped", 0) or 0)
            injected_lost += int((v.udp.get("injected") or {}).get("lost", 0) or 0)
            received += int(v.udp.get("received", 0) or 0)
            sent += int(v.udp.get("sent", 0) or 0)
            for k, c in (v.udp.get("dropped") or {}).items():
                dropped[k] = dropped.get(k, 0) + int(c)
        lost = [{"vehicle": v.vid, "reason": v.lost_reason} for v in self.vehicles if v.lost]
        completed = error is None and not lost
        wall = time.monotonic() - self.t_start_wall
        s = {
            "ok": False,
            "completed": completed,
            "start": self.plan.start_name, "goal": self.plan.goal_name, "n": self.n,
            "backend": self.plan.backend.kind, "speedup": self.cfg.speedup,
            # the planner: its model of the autopilot ("none": the plans flown exactly) and rows
            "planner": {"autopilot_model": self.cfg.autopilot_model_name, "rows": self.cfg.collision_rows},
            "r_min_m": safety.r_min_m, "scale_z_c": safety.scale_z_c,
            "min_separation_m": sep.min_euclidean_m if sep.judged else None,
            "min_separation_pair": None if sep.pair_euclidean is None else list(sep.pair_euclidean),
            "min_scaled_separation_m": sep.min_scaled_m if sep.judged else None,
            "min_scaled_separation_pair": None if sep.pair_scaled is None else list(sep.pair_scaled),
            # both metrics, and only when two vehicles' poses overlapped (core.separation)
            "collision_free": sep.collision_free,
            "separation": sep.to_dict(),
            "final_error_m": {str(k): v for k, v in sorted(errs.items())},
            "max_final_error_m": max(errs.values()) if errs else None,
            "final_tol_m": self.cfg.final_tol_m,
            "dmpc_steps": steps, "late_steps": late, "missed_steps": missed, "safety_brakes": brakes,
            "stalled_steps": sum(v.stalled for v in self.vehicles),
            "jerk_releases": sum(v.jerk_releases for v in self.vehicles),
            "late_pct": (100.0 * late / (steps + missed)) if steps + missed else 0.0,
            "fallback_steps": sum(v.fallbacks for v in self.vehicles),
            "solve_ms_p50": float(np.percentile(solve, 50)) if solve.size else None,
            "solve_ms_p99": float(np.percentile(solve, 99)) if solve.size else None,
            "solve_ms_max": float(solve.max()) if solve.size else None,
            "iterations_mean": float(iters.mean()) if iters.size else None,
            "lateness_ms_p50": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
            "lateness_ms_p99": float(np.percentile(lat, 99) * 1e3) if lat.size else None,
            "transform_s": (self.t_arrived_s - self.t_formation_goals_s)
            if self.t_arrived_s and self.t_formation_goals_s else None,
            "mission": self.plan.mission_name, "attached": self.plan.attached, "end": self.plan.end,
            "takeoff": self.plan.takeoff_note,
            "legs": self.legs_done, "legs_planned": [leg.to_dict() for leg in self.plan.legs],
            "duration_wall_s": wall,
            # each agent host's clock minus ours [ms], and whether agents were given ours
            # the fleet's speed governor (core.governor): how long and how far it slowed the fleet
            "agents_per_process": self.agents_per_process,
            "slowed_s": self.governor.slowed_s, "min_speed_scale": self.governor.min_scale,
            "speed_changes": self.speed_changes,
            "clock_offsets_ms": {str(k): round(v * 1e3, 2) for k, v in sorted(self.clock_offsets_s.items())},
            "clock_rtt_ms": {str(k): round(v * 1e3, 2) for k, v in sorted(self.clock_rtt_s.items())},
            "clock_sync": self.cfg.clock_sync,
            "udp": {"sent": sent, "datagrams_sent": datagrams, "far_skipped": far_skipped,
                    "exchange": self.cfg.exchange, "received": received, "dropped": dropped,
                    "loss_injected_p": self.cfg.loss_p, "injected_lost": injected_lost},
            "assignment": None if self.assignment is None else self.assignment.to_dict(),
            "lost_vehicles": lost,
            # goals a lost vehicle's pin sits on: not reachable, not waited for (in final_error_m)
            "blocked_goals": {str(v.vid): {"by_vehicle": v.goal_blocked[0], "clearance_m": round(v.goal_blocked[1], 3)}
                              for v in self.vehicles if v.goal_blocked is not None and not v.lost},
            "unobserved_s": unobserved,
            # the record ends early for these vehicles [s before the run's end]
            "record_tail_missing_s": tail,
            "report_lag_ms_p99": float(np.percentile(lag, 99) * 1e3) if lag.size else None,
            "report_lag_ms_max": float(lag.max() * 1e3) if lag.size else None,
            "telemetry_conflated": self.conflated,
            "capacity": None if self.plan.capacity is None else {
                "fits": self.plan.capacity.fits, "forced": bool(self.cfg.force and not self.plan.capacity.fits),
                "demand_cores": round(self.plan.capacity.demand_cores, 2),
                "usable_cores": round(self.plan.capacity.usable_cores, 2), "max_n": self.plan.capacity.max_n,
                "speed_factor": round(self.plan.capacity.speed_factor, 2),
                "other_load": None if self.plan.capacity.others is None else {
                    "tasks": self.plan.capacity.others.tasks, "cores": self.plan.capacity.others.cores}},
            "error": None if error is None else str(error),
            "cpu_s": dict(self.cpu),
            "log": str(self.log_path),
        }
        s["ok"] = bool(completed and s["collision_free"] and not tail and s["max_final_error_m"] is not None
                       and s["max_final_error_m"] <= self.cfg.final_tol_m)
        s["exit_code"] = exit_code_for(s, error)
        return s


def _fixed_assignment(live_enu_m: np.ndarray, goal_enu_m: np.ndarray):
    """Vehicle i → slot i, with the same metrics as the GA's result (core.assign's cost model)."""
    from core.assign import score_assignment

    return score_assignment(live_enu_m, goal_enu_m, np.arange(len(live_enu_m)))


def exit_code_for(summary: dict, error: BaseException | None) -> int:
    """0 on success; 130/143 on Ctrl-C/SIGTERM; 3 when a vehicle was lost; 4 when the run
    completed but missed a target (collision, final error); the error's own code otherwise."""
    if isinstance(error, Interrupted):
        return error.exit_code
    if summary["lost_vehicles"]:
        return 3
    if isinstance(error, GcsError):
        return error.exit_code
    if error is not None:
        return 1
    return 0 if summary["ok"] else 4


async def run_transform(cfg: TransformConfig, progress: Callable[[Orchestrator], None] | None = None,
                        echo: Callable[[str], None] | None = None) -> dict:
    """Preflight, then run the whole transform; returns the summary (``exit_code`` inside)."""
    plan = preflight(cfg)
    orch = Orchestrator(cfg, plan, progress, echo)
    return await orch.run()
