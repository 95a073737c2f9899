"""One DMPC agent per vehicle, each its own OS process: ``python -m gcs.live.agent --control HOST:PORT --vehicle I``.

The agent owns its vehicle's MAVSDK link (``gcs.link.mavsdk``), so it could run on another host: it
needs only the vehicle's MAVLink address, the other agents' UDP addresses and the orchestrator's
control address, all from configuration (loopback by default).

Control channel (TCP, one JSON object per line, to the orchestrator ``gcs.live.orchestrator``)
  orchestrator → agent: ``config`` (first; carries the run key, so it never appears in argv),
  ``takeoff`` (slot), ``goal``, ``obstacle`` (a lost vehicle's last position), ``hold``, ``land``,
  ``stop``. agent → orchestrator: ``hello``, ``phase``, ``telemetry`` (with the last setpoint
  sent), ``step`` (every DMPC step: the MpcStep fields plus loop timing), ``udp`` (exchange
  statistics), ``event``. The agent exits when the channel closes (the orchestrator died): no
  orphans even after ``kill -9`` of the orchestrator.

Mission clock
  All agents and the orchestrator share one clock ``t = (time.time() − epoch) · speedup`` [s]
  (``epoch`` chosen by the orchestrator). At speedup X the simulators run X times faster, so this
  is simulated time, and predictions' ``t0_s`` from different agents are comparable. Across hosts
  this needs NTP-synchronised wall clocks (an error δ shifts neighbours by δ·v). Telemetry samples
  are stamped with the mission time of their arrival (loopback latency ≪ 1 ms); MCAP times are
  these stamps.

Control loop (paper §3, step h = 0.2 s of mission time)
  every h: take the latest own telemetry, extrapolated to now with its velocity; the initial
  state of the QP is the current plan's state at t while the vehicle tracks the plan (within
  ``replan_reset_m`` / ``replan_reset_mps``), else the measurement (a *reset*, counted); drain the
  exchange and apply the stale-neighbour rule (:mod:`gcs.live.exchange`); ``DmpcPlanner.step``;
  broadcast ``[measured state; prediction]`` (K+1 samples starting at t); report the step. A
  step whose own telemetry is older than ``telemetry_timeout_s`` publishes nothing, so that the
  neighbours see a vehicle whose link died go stale instead of trusting plans made from old data.
  Between steps a setpoint task streams position+velocity setpoints at ``setpoint_hz`` (mission
  time, ≥ 10 Hz; capped at ``setpoint_wall_max_hz`` of wall time, so at speedup > 5 the mission
  rate drops below 10 Hz) sampled exactly, ``setpoint_lead_s`` ahead, from the current plan (double integrator with the planned
  piecewise-constant acceleration, eq. (24)); the link converts fleet ENU → the vehicle's local
  NED. Loop lateness = start of a step − its scheduled time; a step is *late* when it finishes
  after the next step's scheduled start (its plan arrived a whole period late).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import signal
import sys
import time
from typing import Any, Callable

import numpy as np

from core.errors import GcsError
from core.tick import ControlTick, Plan
from gcs.live import wire
from gcs.live.agent_config import AgentConfig
from gcs.live.clock import MissionClock, host_wall_s
from gcs.live.control import decode_line, encode_line, read_json_lines
from gcs.live.vehicle_link import AgentLink, make_link

#: Agent phases, in the order a normal run goes through them.
PHASES = ("connecting", "ready", "takeoff", "forming", "transform", "arrived", "holding", "landing",
          "landed", "lost", "failed", "stopped")


# -- the agent ----------------------------------------------------------------------------------


class Agent:
    """One vehicle's DMPC agent. ``send`` delivers a dict to the orchestrator."""

    def __init__(self, cfg: AgentConfig, link: AgentLink, exchange: Any, send: Callable[[dict], None],
                 clock: MissionClock | None = None) -> None:
        #: Called once when the agent starts stopping (the process entry point arms a watchdog).
        self.on_stop: Callable[[], None] | None = None

        self.cfg = cfg
        self.vid = cfg.vehicle_id
        self.link = link
        self.exchange = exchange
        self.send = send
        self.clock = clock or MissionClock(cfg.epoch_wall_s, cfg.speedup)
        self.dmpc_cfg = cfg.dmpc
        #: the control tick: the same object the offline simulator steps (core.tick)
        self.tick = ControlTick(self.vid, cfg.tick_config())
        self.speed_scale = 1.0  #: the fleet's speed scale (core.governor), from the orchestrator
        self.leg_vel_max_xy_mps: float | None = None  #: this leg's horizontal speed bound [m/s]
        self.phase = "connecting"
        self.plan: Plan | None = None
        self.goal_enu_m: np.ndarray | None = None
        self.slot_enu_m: np.ndarray | None = None
        #: the last setpoint sent: position, velocity, acceleration feed-forward (or None) and
        #: the plan time it stands for [s, mission]
        self.last_sp: tuple[np.ndarray, np.ndarray, np.ndarray | None, float] | None = None
        self.step_index = 0
        self.late_steps = 0
        self.fallbacks = 0
        self.lateness_s: list[float] = []
        self.skipped_steps = 0
        self.missed_pending = 0  #: periods missed since the last reported step
        self._tasks: list[asyncio.Task] = []
        self._dmpc_task: asyncio.Task | None = None
        #: the plan that was current when this process stalled: no setpoint of it is sent
        #: until the step after the stall replaces it (_setpoint_loop)
        self._stall_plan: Plan | None = None
        self._stop = asyncio.Event()
        self._op_lock = asyncio.Lock()
        self._fault_rng = random.Random(cfg.seed * 7919 + cfg.vehicle_id)
        #: this agent's share of the step period when several share a process (k of count): its
        #: steps are staggered by k/count of a period so that they do not queue on one loop
        #: (unless the orchestrator gave it a phase, AgentConfig.step_phase)
        self.step_slot: tuple[int, int] = (0, 1)

    # reporting
    def set_phase(self, phase: str, detail: str = "") -> None:
        if phase != self.phase:
            self.phase = phase
            self.send({"type": "phase", "vehicle": self.vid, "phase": phase, "t_s": self.clock(), "detail": detail})

    def event(self, level: str, text: str) -> None:
        self.send({"type": "event", "vehicle": self.vid, "level": level, "text": text, "t_s": self.clock()})

    # telemetry, extrapolated to mission time t
    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        tel = self.link.telemetry()
        if tel is None:
            return None
        dt = min(max(t_s - tel.t_s, 0.0), 0.5)
        return tel.pos_enu_m + tel.vel_enu_mps * dt, tel.vel_enu_mps.copy()

    async def _sleep_wall(self, wall_s: float) -> None:
        try:
            await asyncio.wait_for(self._stop.wait(), timeout=max(wall_s, 0.0))
        except asyncio.TimeoutError:
            pass

    # periodic tasks
    async def _report_loop(self) -> None:
        period = max(self.clock.wall_period(1.0 / self.cfg.report_hz), 1.0 / self.cfg.report_wall_max_hz)
        last_udp = -math.inf
        last_seen = None
        while not self._stop.is_set():
            tel = self.link.telemetry()
            now_wall = time.time()
            if tel is not None and tel.t_s != last_seen:
                last_seen = tel.t_s
                sp = self.last_sp
                self.send({"type": "telemetry", "vehicle": self.vid, "t_s": tel.t_s,
                           "pos_enu_m": tel.pos_enu_m.tolist(), "vel_enu_mps": tel.vel_enu_mps.tolist(),
                           "mode": tel.mode, "armed": tel.armed, "lat_deg": tel.lat_deg, "lon_deg": tel.lon_deg,
                           "alt_m": tel.alt_m, "phase": self.phase,
                           "sp_pos_enu_m": None if sp is None else sp[0].tolist(),
                           "sp_vel_enu_mps": None if sp is None else sp[1].tolist(),
                           "sp_accel_enu_mps2": None if sp is None or sp[2] is None else sp[2].tolist(),
                           "sp_t_s": None if sp is None else sp[3]})
            if self.phase not in ("lost", "stopped", "connecting", "failed") and \
                    now_wall - self.link.last_wall_s() > self.cfg.link_lost_wall_s:
                self.set_phase("lost", f"no telemetry for {now_wall - self.link.last_wall_s():.1f} s")
                self.event("error", f"vehicle {self.vid}: link lost (no telemetry for {self.cfg.link_lost_wall_s:.1f} s)")
                if self._dmpc_task:
                    self._dmpc_task.cancel()
                    self._dmpc_task = None
                self._hold_here()  # if the link comes back, the vehicle holds where it is
            t = self.clock()
            if self.exchange is not None and t - last_udp >= self.cfg.udp_report_s:
                last_udp = t
                st = self.exchange.stats.to_dict()
                st.update(type="udp", vehicle=self.vid, t_s=t, late_steps=self.late_steps,
                          age_s_by_peer={str(k): v for k, v in self.exchange.stats.take_peer_ages().items()},
                          steps=self.step_index, stale=list(self.exchange.stale_ids(t)),
                          injected=getattr(self.exchange.transport, "injected", None))
                self.send(st)
            await self._sleep_wall(period)

    def _planning(self) -> bool:
        return self._dmpc_task is not None and not self._dmpc_task.done()

    async def _setpoint_loop(self) -> None:
        period = max(self.clock.wall_period(1.0 / self.cfg.setpoint_hz), 1.0 / self.cfg.setpoint_wall_max_hz)
        last_wall = time.monotonic()
        while not self._stop.is_set():
            plan = self.plan
            now = time.monotonic()
            if now - last_wall > 2.0 * self.clock.wall_period(self.tick.h_s) and plan is not None and self._planning():
                # this process stalled: the vehicle flew its last setpoint on, as its neighbours
                # assume (its frozen run), and the plan is now history. Its setpoints would pull
                # the vehicle back to where the plan is now; the next step re-plans from the
                # measurement (_dmpc_loop), and the setpoints resume with that plan
                self._stall_plan = plan
            last_wall = now
            if plan is not None and plan is self._stall_plan:
                pass
            elif plan is not None and self.phase in ("forming", "transform", "arrived", "holding", "lost"):
                t_sp = self.clock() + self.cfg.setpoint_lead_s
                p, v, a = plan.sample_pva(t_sp)
                a = a if self.cfg.setpoint_accel_ff else None
                self.last_sp = (p, v, a, t_sp)
                try:
                    await self.link.setpoint(p, v, a)
                except GcsError as exc:
                    self.event("warning", f"vehicle {self.vid}: setpoint refused: {exc}")
            await self._sleep_wall(period)

    def _on_phase(self, h_s: float, after_mono_s: float) -> float:
        """The first monotonic instant [s] after ``after_mono_s`` at which the mission clock is on
        this agent's phase of a step period ``h_s`` [s] (AgentConfig.step_phase, else its place
        in its process): the fleet's agents, in any process or on any host, step at their own
        phases of one clock, not all at once (13 single-agent processes on 2 cores that all
        stepped together took 11.7 ms of wall time a step, p50, for ~1.5 ms of work each)."""
        k, count = self.step_slot
        phase = self.cfg.step_phase if self.cfg.step_phase is not None else k / max(count, 1)
        now_mono, now_t = time.monotonic(), self.clock()
        t_after = now_t + (after_mono_s - now_mono) * self.clock.speedup
        t_step = (math.floor(t_after / h_s - phase) + 1.0 + phase) * h_s
        return now_mono + self.clock.wall_period(t_step - now_t)

    async def _dmpc_loop(self) -> None:
        h = self.tick.h_s
        period_wall = self.clock.wall_period(h)
        t_next = self._on_phase(h, time.monotonic())
        while not self._stop.is_set():
            # the step, dilated while the fleet is slowed (ControlTick.set_speed_bound)
            h = self.tick.h_s
            period_wall = self.clock.wall_period(h)
            now = time.monotonic()
            if now < t_next:
                await asyncio.sleep(t_next - now)
            if self.cfg.delay_step_p and self._fault_rng.random() < self.cfg.delay_step_p:
                time.sleep(self.cfg.delay_step_ms / 1e3)  # injected: blocks the whole process
            started = time.monotonic()
            # whole periods that passed without a step (this process stalled): late, counted
            # once, here, and skipped (no catching up on steps that are already history)
            missed = int((started - t_next) // period_wall)
            if missed > 0:
                self.late_steps += missed
                self.missed_pending += missed
                t_next += missed * period_wall
                if self.plan is not None:
                    # a stall: hold the stale plan's setpoints and let the telemetry queued
                    # meanwhile drain, so that the next step plans from where the vehicle is
                    self._stall_plan = self.plan
                    deadline = time.monotonic() + self.cfg.stall_catch_up_wall_s
                    while not self.link.caught_up() and time.monotonic() < deadline and not self._stop.is_set():
                        await asyncio.sleep(0.01)
                    t_next = time.monotonic()
                    continue
            lateness_wall = started - t_next
            t = self.clock()
            state = self.state_at(t)
            tel = self.link.telemetry()
            tel_age_s = math.inf if tel is None else t - tel.t_s
            if state is None or self.goal_enu_m is None or tel_age_s > max(
                    self.cfg.telemetry_timeout_s, self.cfg.telemetry_timeout_wall_s * self.cfg.speedup):
                # no fresh own state: publish nothing (neighbours see this vehicle go stale
                # rather than a plan made from old data)
                self.skipped_steps += int(state is not None and self.goal_enu_m is not None)
                t_next += period_wall
                continue
            pos, vel = state
            self.exchange.pump()
            views = self.exchange.views(t, self.dmpc_cfg.horizon_k, h)
            out = self.tick.step(t, pos, vel, self.goal_enu_m, views)
            step = out.step
            self.plan = out.plan
            self.exchange.publish(wire.WirePrediction(self.vid, self.step_index, t, out.h_s, out.published_pos_enu_m,
                                                      out.published_vel_enu_mps, out.tube_m,
                                                      setpoint_pos_enu_m=out.setpoint_pos_enu_m,
                                                      setpoint_vel_enu_mps=out.setpoint_vel_enu_mps))
            finished = time.monotonic()
            late = (finished - t_next) > period_wall
            self.late_steps += int(late)
            missed, self.missed_pending = self.missed_pending, 0
            self.fallbacks += int(not step.solved)
            # arrival (the tick's rule); the agent keeps planning, holding the goal
            if self.phase == "transform" and out.arrived:
                self.set_phase("arrived")
            elif self.phase == "arrived" and out.goal_dist_m > 2 * self.cfg.arrive_tol_m:
                self.set_phase("transform", "left the goal")
            d = step.to_dict()
            for k in ("accel_enu_mps2", "plan_pos_enu_m", "plan_vel_enu_mps"):  # the setpoints carry the plan
                d.pop(k, None)
            d.update(type="step", vehicle=self.vid, step=self.step_index, pos_enu_m=pos.tolist(),
                     x0_source=out.x0_source, tracking_error_m=out.tracking_error_m, tube_m=out.tube_m, resets=out.resets,
                     stalled=out.stalled,
                     skipped_steps=self.skipped_steps, vel_enu_mps=vel.tolist(), goal_dist_m=out.goal_dist_m,
                     lateness_s=lateness_wall * self.cfg.speedup, lateness_wall_s=lateness_wall,
                     cycle_wall_ms=(finished - started) * 1e3, late=late, missed_steps=missed,
                     safety=step.safety, neighbours=out.neighbours,
                     stale_neighbours=list(out.stale_neighbours))
            self.send(d)
            self.step_index += 1
            # the next step on this agent's phase of the (maybe dilated) period: after a stall's
            # catch-up step or a change of step the steps come back to their phase
            t_next = self._on_phase(self.tick.h_s, t_next + 0.5 * period_wall)


    # commands
    async def cmd_takeoff(self, slot_enu_m: list[float], airborne: bool = False) -> None:
        """Take off to ``slot_enu_m`` [m, fleet ENU] and hold it. ``airborne``: the vehicle is
        already flying (an attached fleet): no take-off, it is taken over (GUIDED) where it is."""
        async with self._op_lock:
            self.slot_enu_m = np.asarray(slot_enu_m, float)
            self.set_phase("takeoff")
            try:
                if airborne:
                    await self.link.take_over()
                else:
                    await self.link.takeoff(float(self.slot_enu_m[2]))
                # climb until the altitude is reached (ArduCopter's takeoff ends ~0.1–0.5 m short)
                deadline = time.monotonic() + self.clock.wall_period(self.cfg.takeoff_timeout_s)
                while True:
                    tel = self.link.telemetry()
                    if tel is not None and tel.pos_enu_m[2] >= self.slot_enu_m[2] - 1.0:
                        break
                    if time.monotonic() > deadline:
                        raise GcsError(f"vehicle {self.vid}: takeoff to {self.slot_enu_m[2]:.1f} m timed out")
                    await self._sleep_wall(self.clock.wall_period(0.1))
                # facts: first setpoint after reaching altitude, then start offboard (GUIDED)
                self.plan = Plan.hold(self.clock(), self.slot_enu_m, self.dmpc_cfg.h_s)
                await self.link.start_offboard(self.slot_enu_m)
                self.set_phase("forming")
            except GcsError as exc:
                self.set_phase("failed", str(exc))
                self.event("error", str(exc))

    def cmd_goal(self, goal_enu_m: list[float], fleet: list[dict] | None = None,
                 vel_max_xy_mps: float | None = None) -> None:
        """Fly to ``goal_enu_m`` [m, fleet ENU]. ``fleet``: the orchestrator's last word on every
        vehicle (``vehicle``, ``t_s``, ``pos_enu_m``, ``vel_enu_mps``), seeding neighbours not
        heard since (:meth:`PredictionExchange.seed`). ``vel_max_xy_mps``: this leg's horizontal
        speed bound [m/s] (None: the planner's own)."""
        self.goal_enu_m = np.asarray(goal_enu_m, float)
        self.leg_vel_max_xy_mps = vel_max_xy_mps
        self.tick.set_speed_bound(vel_max_xy_mps, self.speed_scale)
        if self.exchange is not None:
            for f in fleet or ():
                if f.get("pos_enu_m") is not None and f.get("t_s") is not None:
                    self.exchange.seed(int(f["vehicle"]), float(f["t_s"]), f["pos_enu_m"],
                                       f.get("vel_enu_mps") or (0.0, 0.0, 0.0), self.dmpc_cfg.horizon_k,
                                       self.dmpc_cfg.h_s)
        if self.phase in ("forming", "arrived", "transform", "holding"):
            self.set_phase("transform")
        if self._dmpc_task is None:
            self._dmpc_task = asyncio.create_task(self._dmpc_loop())
            self._dmpc_task.add_done_callback(self._on_dmpc_done)

    def cmd_speed(self, scale: float) -> None:
        """The fleet's speed scale (core.governor): the fleet in slow motion from the next step
        on (core.tick.dilated_config)."""
        self.speed_scale = min(max(float(scale), 1e-3), 1.0)
        self.tick.set_speed_bound(self.leg_vel_max_xy_mps, self.speed_scale)

    def _on_dmpc_done(self, task: "asyncio.Task[None]") -> None:
        """The control loop ended. Cancelled (stop, hold, land, link lost) is normal; an exception
        is a bug or a broken vehicle: say so, stop streaming the dead plan, hold where the vehicle
        is, and report the agent failed (the orchestrator then treats the vehicle as lost and pins
        it as an obstacle), instead of silently holding the last plan."""
        if task.cancelled() or self._stop.is_set():
            return
        exc = task.exception()
        if exc is None:
            return
        self.event("error", f"vehicle {self.vid}: control loop crashed: {type(exc).__name__}: {exc}")
        self._dmpc_task = None
        self._hold_here()
        self.set_phase("failed", f"control loop crashed: {type(exc).__name__}: {exc}")

    def _on_periodic_done(self, task: "asyncio.Task[None]") -> None:
        """A periodic task (setpoints, reports) ended. Cancelled is normal; an exception leaves the
        vehicle without new setpoints (it would fly on the last one while the agent kept
        publishing plans it does not follow) or its telemetry unreported: say so, stop planning,
        hold where the vehicle is, and report the agent failed (the orchestrator then treats the
        vehicle as lost and pins it as an obstacle)."""
        if task.cancelled() or self._stop.is_set():
            return
        exc = task.exception()
        if exc is None:
            return
        what = f"{task.get_name()} crashed: {type(exc).__name__}: {exc}"
        self.event("error", f"vehicle {self.vid}: {what}")
        self._tasks.append(asyncio.create_task(self._fail_after_crash(what)))

    async def _fail_after_crash(self, what: str) -> None:
        await self._stop_dmpc()
        self._hold_here()
        try:
            await self.link.hold()
        except GcsError as exc:
            self.event("error", f"vehicle {self.vid}: hold after the crash refused: {exc}")
        self.set_phase("failed", what)

    async def _stop_dmpc(self) -> None:
        if self._dmpc_task is not None:
            self._dmpc_task.cancel()
            try:
                await self._dmpc_task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass
            self._dmpc_task = None

    def _hold_here(self) -> None:
        """Follow a hold at the vehicle's position; the tick forgets its plan, so the next tick
        plans from the measurement."""
        st = self.state_at(self.clock())
        if st is not None:
            self.plan = Plan.hold(self.clock(), st[0], self.dmpc_cfg.h_s)
            self.tick.reset()

    async def cmd_hold(self) -> None:
        await self._stop_dmpc()
        self._hold_here()
        if self.phase not in ("lost", "failed", "connecting", "ready"):
            self.set_phase("holding")

    async def cmd_land(self) -> None:
        await self._stop_dmpc()
        if self.phase in ("lost", "connecting", "landed"):
            return
        self.set_phase("landing")

        async def land() -> None:
            try:
                await self.link.land()
                self.set_phase("landed")
            except GcsError as exc:
                self.event("warning", f"vehicle {self.vid}: landing: {exc}")

        # in the background: the command loop must stay responsive (stop) while descending
        self._tasks.append(asyncio.create_task(land()))

    async def run(self, commands: "asyncio.Queue[dict]") -> None:
        """Connect, then serve orchestrator commands until ``stop`` or the channel closes."""
        try:
            await self.link.start(self.cfg.healthy_timeout_wall_s)
        except GcsError as exc:
            self.set_phase("failed", str(exc))
            self.event("error", str(exc))
        else:
            self.set_phase("ready")
        self._tasks = [asyncio.create_task(self._report_loop(), name="report loop"),
                       asyncio.create_task(self._setpoint_loop(), name="setpoint loop")]
        for task in self._tasks:
            task.add_done_callback(self._on_periodic_done)
        try:
            while True:
                msg = await commands.get()
                kind = msg.get("type")
                if kind == "stop" or kind is None:
                    break
                if self.phase in ("failed", "lost") and kind in ("takeoff", "goal"):
                    continue
                if kind == "takeoff":
                    self._tasks.append(asyncio.create_task(self.cmd_takeoff(msg["slot_enu_m"],
                                                                            bool(msg.get("airborne")))))
                elif kind == "goal":
                    self.cmd_goal(msg["goal_enu_m"], msg.get("fleet"), msg.get("vel_max_xy_mps"))
                elif kind == "speed":
                    self.cmd_speed(float(msg.get("scale", 1.0)))
                elif kind == "obstacle":
                    self.exchange.add_static_obstacle(int(msg["vehicle"]), msg["pos_enu_m"], float(msg.get("tube_m", 0.0)))
                elif kind == "hold":
                    await self.cmd_hold()
                elif kind == "land":
                    await self.cmd_land()
        finally:
            if self.on_stop is not None:
                self.on_stop()
            self._stop.set()
            await self._stop_dmpc()
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            self.set_phase("stopped")
            try:
                await asyncio.wait_for(self.link.close(), timeout=2.0)
            except Exception:  # noqa: BLE001 - closing a dead link must not hang the exit
                pass


# -- process entry point -------------------------------------------------------------------------


def build_exchange(cfg: AgentConfig, clock: MissionClock, decoder=None):
    """The agent's prediction exchange: UDP on the configured addresses, lossy if asked;
    ``decoder``: a :class:`~gcs.live.wire.DecodeCache` shared by the agents of one process."""
    from gcs.live.exchange import LossyTransport, PredictionExchange, UdpTransport

    tcfg = cfg.transport
    tr = UdpTransport(cfg.vehicle_id, tcfg.address_map(cfg.vehicle_ids))
    loss = cfg.loss
    if loss.active:
        # the wall clock drives delays: the transport knows nothing of the mission clock
        tr = LossyTransport(tr, loss, random.Random(cfg.seed * 1000 + cfg.vehicle_id), time.monotonic)
    ex = PredictionExchange(cfg.vehicle_id, bytes.fromhex(cfg.key_hex), tr, clock, tcfg.stale_after_s,
                            decoder=decoder, far_period_s=tcfg.far_period_s)
    if tcfg.select == "near":
        ex.select_near(cfg.dmpc.neighbour_range_m(), cfg.dmpc.scale_m)
    ex.accel_ff = cfg.setpoint_accel_ff
    ex.autopilot = cfg.dmpc.autopilot
    return ex


class _Host:
    """What the agents of one process share: the process's signals and its exit watchdog. One
    agent per process (its vehicle's companion computer) is the general case; on one machine,
    several logical agents may share a process (``--vehicles``), each still with its own control
    channel, MAVLink link and UDP endpoint."""

    def __init__(self, vehicle_ids: list[int], token: str = "", skew_s: float = 0.0,
                 connect_timeout_s: float = 0.0) -> None:
        self.vehicle_ids = list(vehicle_ids)
        self.token = token  #: the run's control token (the orchestrator refuses a hello without it)
        self.skew_s = skew_s  #: fault injection: this host's clock is off by this much [s]
        self.connect_timeout_s = connect_timeout_s  #: retry the control connection this long [s]
        self.stopping: set[int] = set()
        self.queues: list[asyncio.Queue] = []
        self._decoders: dict[bytes, wire.DecodeCache] = {}

    def decoder(self, key: bytes) -> "wire.DecodeCache":
        """The process's one decoder for the run key ``key`` (shared by its agents)."""
        return self._decoders.setdefault(key, wire.DecodeCache(key))

    def slot(self, vehicle_id: int) -> tuple[int, int]:
        """(k, count): where this agent's steps fall in the period among the process's agents."""
        return self.vehicle_ids.index(vehicle_id), len(self.vehicle_ids)

    def register(self, commands: "asyncio.Queue[dict]") -> None:
        self.queues.append(commands)
        if len(self.queues) == 1:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.stop_all)

    def stop_all(self) -> None:
        for q in self.queues:
            q.put_nowait({"type": "stop"})

    def agent_stopping(self, vehicle_id: int) -> None:
        """Agent ``vehicle_id`` began its shutdown (or ended): once all of them have, bound the
        process's exit (SHUTDOWN_DEADLINE_S)."""
        if vehicle_id in self.stopping:
            return
        self.stopping.add(vehicle_id)
        if len(self.stopping) >= len(self.vehicle_ids):
            _exit_after(SHUTDOWN_DEADLINE_S)


async def _main_async(control: str, vehicle_id: int, host_ctx: "_Host | None" = None) -> int:
    host_ctx = host_ctx or _Host([vehicle_id])
    try:
        return await _agent_main(control, vehicle_id, host_ctx)
    finally:
        host_ctx.agent_stopping(vehicle_id)


async def _connect(control: str, timeout_s: float) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """Open the control channel, retrying for ``timeout_s`` [s wall] (an agent on a companion
    computer may start before the orchestrator listens)."""
    host, port = control.rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await asyncio.open_connection(host, int(port))
        except OSError:
            if time.monotonic() >= deadline:
                raise
            await asyncio.sleep(0.5)


async def _agent_main(control: str, vehicle_id: int, host_ctx: "_Host") -> int:
    reader, writer = await _connect(control, host_ctx.connect_timeout_s)

    def send(msg: dict) -> None:
        if not writer.is_closing():
            writer.write(encode_line(msg))

    send({"type": "hello", "vehicle": vehicle_id, "pid": os.getpid(), "token": host_ctx.token})
    while True:
        line = await reader.readline()
        if not line:
            return 1
        first = decode_line(line)
        if first.get("type") != "clock":
            break
        # the orchestrator measures this host's clock against its own (gcs.live.orchestrator)
        send({"type": "clock", "vehicle": vehicle_id, "t_orch_s": first.get("t_orch_s"),
              "t_agent_s": host_wall_s(host_ctx.skew_s)})
    if first.get("type") != "config":
        return 1
    cfg = AgentConfig.from_dict(first["config"])
    clock = MissionClock(cfg.epoch_wall_s, cfg.speedup, host_ctx.skew_s)
    commands: asyncio.Queue[dict] = asyncio.Queue()
    try:
        exchange = build_exchange(cfg, clock, host_ctx.decoder(bytes.fromhex(cfg.key_hex)))

        link = make_link(cfg, clock)
    except GcsError as exc:
        send({"type": "event", "vehicle": vehicle_id, "level": "error", "text": str(exc), "t_s": clock()})
        send({"type": "phase", "vehicle": vehicle_id, "phase": "failed", "t_s": clock(), "detail": str(exc)})
        await writer.drain()
        writer.close()
        return 2
    agent = Agent(cfg, link, exchange, send, clock)
    agent.step_slot = host_ctx.slot(vehicle_id)
    # the agents of this process stall together (DmpcConfig.co_freeze_s)
    exchange.co_frozen_ids = frozenset(v for v in host_ctx.vehicle_ids if v != vehicle_id)
    # The orchestrator may be gone (kill -9) and the vehicle with it: MAVSDK calls on a dead link
    # block in executor threads that asyncio.run() would then wait for. Bound the whole shutdown
    # so no agent process outlives its run by more than a few seconds.
    agent.on_stop = lambda: host_ctx.agent_stopping(vehicle_id)

    async def read_commands() -> None:
        try:
            async for msg in read_json_lines(reader):
                commands.put_nowait(msg)
        finally:
            commands.put_nowait({"type": "stop"})  # channel closed: the orchestrator is gone

    async def drain_loop() -> None:
        while True:
            try:
                await writer.drain()
            except (ConnectionError, RuntimeError):
                commands.put_nowait({"type": "stop"})
                return
            await asyncio.sleep(0.02)

    host_ctx.register(commands)
    rtask = asyncio.create_task(read_commands())
    dtask = asyncio.create_task(drain_loop())
    try:
        await agent.run(commands)
    finally:
        send({"type": "bye", "vehicle": vehicle_id, "steps": agent.step_index, "late_steps": agent.late_steps})
        try:
            await asyncio.wait_for(writer.drain(), 1.0)
        except Exception:  # noqa: BLE001
            pass
        rtask.cancel()
        dtask.cancel()
        writer.close()
        exchange.close()
    return 0




#: Longest an agent may take to shut down once told to stop [s, wall].
SHUTDOWN_DEADLINE_S = 3.0


#: Exit code of an agent whose shutdown overran SHUTDOWN_DEADLINE_S (the watchdog fired).
WATCHDOG_EXIT_CODE = 70


def _exit_after(delay_s: float) -> None:
    """Hard-exit the process ``delay_s`` from now unless it has exited by then (daemon timer),
    with WATCHDOG_EXIT_CODE and a line on stderr: an overrun shutdown is not a clean exit."""
    import threading

    def _bail() -> None:
        sys.stderr.flush()
        sys.stdout.flush()
        print(f"agent: shutdown overran {delay_s:.1f} s; forced exit", file=sys.stderr)
        sys.stderr.flush()
        os._exit(WATCHDOG_EXIT_CODE)

    t = threading.Timer(delay_s, _bail)
    t.daemon = True
    t.start()


def _set_parent_death_signal() -> None:
    """Linux: get SIGTERM when the parent dies (belt and braces with the control channel)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


async def _host_async(control: str, vehicle_ids: list[int], ctx: "_Host") -> int:
    """Several logical agents on one event loop; the worst exit code of theirs."""
    codes = await asyncio.gather(*(_main_async(control, v, ctx) for v in vehicle_ids), return_exceptions=True)
    worst = 0
    for v, c in zip(vehicle_ids, codes):
        if isinstance(c, BaseException):
            print(f"agent {v}: {type(c).__name__}: {c}", file=sys.stderr)
            c = 1
        worst = max(worst, int(c))
    return worst


def _vehicle_list(text: str) -> list[int]:
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--vehicles wants I,J,..., got {text!r}") from None
    if not ids or len(set(ids)) != len(ids) or min(ids) < 0:
        raise argparse.ArgumentTypeError(f"--vehicles wants distinct indices >= 0, got {text!r}")
    return ids


def main(argv: list[str] | None = None) -> int:
    """``python -m gcs.live.agent --control HOST:PORT --vehicle I`` (or ``--vehicles I,J,...``:
    several logical agents in this process, each with its own channel, link and UDP port)."""
    ap = argparse.ArgumentParser(prog="python -m gcs.live.agent", description="formation-gcs DMPC agent (one per vehicle)")
    ap.add_argument("--control", required=True, help="orchestrator control address HOST:PORT")
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--vehicle", type=int, help="vehicle index")
    who.add_argument("--vehicles", type=_vehicle_list, help="vehicle indices I,J,... (one process, many agents)")
    ap.add_argument("--no-pdeathsig", action="store_true", help="keep running if the parent process dies")
    ap.add_argument("--token", default=os.environ.get("GCS_AGENT_TOKEN", ""),
                    help="the run's control token (gcs prints it; default $GCS_AGENT_TOKEN)")
    ap.add_argument("--connect-timeout", type=float, default=0.0,
                    help="retry the control connection this long [s] (start before the orchestrator)")
    ap.add_argument("--fault-clock-offset-ms", type=float, default=0.0,
                    help="fault injection: this host's clock runs this many ms ahead")
    args = ap.parse_args(argv)
    if not args.no_pdeathsig:
        _set_parent_death_signal()
    ids = args.vehicles if args.vehicles is not None else [args.vehicle]
    ctx = _Host(ids, args.token, args.fault_clock_offset_ms / 1e3, max(args.connect_timeout, 0.0))
    try:
        if len(ids) == 1:
            return asyncio.run(_main_async(args.control, ids[0], ctx))
        return asyncio.run(_host_async(args.control, ids, ctx))
    except (ConnectionError, OSError) as exc:
        print(f"agent {','.join(map(str, ids))}: control channel: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    _code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_code)  # don't wait at interpreter exit for MAVSDK's threads on a dead link
