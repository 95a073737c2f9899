"""A fleet of live agents in this process on point-mass vehicles, for tests and benches.

Each :class:`gcs.live.agent.Agent` is the live one (its control tick, its exchange, its setpoint
and step loops on the mission clock); only its I/O is faked: the vehicles are
:class:`gcs.live.vehicle_link.FakeAgentLink` point masses and the predictions go through a
:class:`gcs.live.exchange.MemoryNetwork` (optionally lossy). Everything runs on one asyncio loop
at the given speed-up, so a stall of this process stalls agents and vehicles alike (the point
masses fly their last setpoints through it, as autopilots do).
"""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from core.config import SAFETY
from core.separation import pairwise_distances
from gcs.live.agent import Agent
from gcs.live.agent_config import AgentConfig
from gcs.live.clock import MissionClock
from gcs.live.exchange import LossConfig, LossyTransport, MemoryNetwork, PredictionExchange
from gcs.live.vehicle_link import FakeAgentLink

#: ``on_tick(t_s, agents, queues)``: called every ~5 ms of wall time while the fleet flies
#: (t_s: mission time since the goals went out [s])
OnTick = Callable[[float, list, list], None]


@dataclass
class InProcessFleet:
    """Agents, their command queues and every message they reported (in order)."""

    clock: MissionClock
    agents: list[Agent]
    queues: list[asyncio.Queue]
    msgs: list[dict[str, Any]] = field(default_factory=list)


def fake_fleet(starts_enu_m: Sequence[Sequence[float]], speedup: float, loss: LossConfig | None = None,
               seed: int = 0, select_near: bool = False, far_period_s: float = 1.0,
               configure: Callable[[AgentConfig], AgentConfig] | None = None) -> InProcessFleet:
    """One agent per start slot [m, ENU], its vehicle on the ground below it. ``loss``: the
    predictions' channel (seeded per agent by ``seed``); ``select_near``: the exchange sends
    each prediction every step only to the vehicles within reach; ``configure``: edits each
    agent's config (e.g. its planner) before the agent is made."""
    clock = MissionClock(time.time(), speedup)
    net = MemoryNetwork()
    eps = [net.endpoint(i) for i in range(len(starts_enu_m))]
    msgs: list[dict[str, Any]] = []
    agents, queues = [], []
    ids = tuple(range(len(starts_enu_m)))
    for i, s in enumerate(starts_enu_m):
        cfg = AgentConfig(i, ids, f"fake://{s[0]},{s[1]}", (0.0, 0.0, 0.0), "00" * 32, clock.epoch_wall_s, speedup)
        if configure is not None:
            cfg = configure(cfg)
        tr = eps[i] if loss is None else LossyTransport(eps[i], loss, random.Random(seed * 100 + i), time.monotonic)
        ex = PredictionExchange(i, b"k" * 32, tr, clock, stale_after_s=1.0, far_period_s=far_period_s)
        if select_near:
            ex.select_near(cfg.dmpc.neighbour_range_m(), cfg.dmpc.scale_m)
        link = FakeAgentLink(np.array([s[0], s[1], 0.0]), clock)
        agents.append(Agent(cfg, link, ex, msgs.append, clock))
        queues.append(asyncio.Queue())
    return InProcessFleet(clock, agents, queues, msgs)


async def run_and_form(fleet: InProcessFleet, starts_enu_m: Sequence[Sequence[float]]) -> list[asyncio.Task]:
    """Start the agents' tasks and take every vehicle off to its start slot; returns the tasks."""
    tasks = [asyncio.create_task(a.run(q)) for a, q in zip(fleet.agents, fleet.queues)]
    await asyncio.sleep(0.05)
    for q, s in zip(fleet.queues, starts_enu_m):
        q.put_nowait({"type": "takeoff", "slot_enu_m": list(s)})
    while not all(a.phase == "forming" for a in fleet.agents):
        await asyncio.sleep(0.02)
    return tasks


async def fly(fleet: InProcessFleet, starts_enu_m: Sequence[Sequence[float]], goals_enu_m: Sequence[Sequence[float]],
              timeout_s: float = 60.0, on_tick: OnTick | None = None) -> float:
    """Form at the starts, send the goals, and fly until every live vehicle arrived (or
    ``timeout_s`` of mission time); stops the agents. Returns the smallest Euclidean distance
    between two live vehicles seen [m]."""
    tasks = await run_and_form(fleet, starts_enu_m)
    clock = fleet.clock
    for q, g in zip(fleet.queues, goals_enu_m):
        q.put_nowait({"type": "goal", "goal_enu_m": list(g)})
    t0, min_sep = clock(), np.inf
    while clock() - t0 < timeout_s:
        min_sep = min(min_sep, min_separations(fleet.agents)[0])
        if on_tick:
            on_tick(clock() - t0, fleet.agents, fleet.queues)
        if all(a.phase == "arrived" for a in fleet.agents if not a.link.dead):
            break
        await asyncio.sleep(0.005)
    for q in fleet.queues:
        q.put_nowait({"type": "stop"})
    await asyncio.gather(*tasks)
    return min_sep


def min_separations(agents: Sequence[Agent]) -> tuple[float, float]:
    """Smallest pairwise distance between the live vehicles now, Euclidean and ellipsoid [m]."""
    e, c, _ = _separations_now(agents)
    return e, c


def _separations_now(agents: Sequence[Agent]) -> tuple[float, float, tuple[int, int] | None]:
    """Euclidean and ellipsoid minima between the live vehicles now [m], and the ellipsoid's pair
    (indices into ``agents``)."""
    live = [k for k, a in enumerate(agents) if not a.link.dead]
    if len(live) < 2:
        return np.inf, np.inf, None
    pos = np.array([agents[k].link.pos for k in live])
    d_c = pairwise_distances(pos, SAFETY.scale_m)
    i, j = np.unravel_index(np.argmin(d_c), d_c.shape)
    return float(pairwise_distances(pos).min()), float(d_c[i, j]), (live[int(i)], live[int(j)])


#: the four-vehicle diagonal swap of a 16 m square at 10 m (paper §4.2 style): starts, goals [m]
SWAP4_STARTS_ENU_M = ((0, 0, 10), (16, 16, 10), (16, 0, 10), (0, 16, 10))
SWAP4_GOALS_ENU_M = (SWAP4_STARTS_ENU_M[1], SWAP4_STARTS_ENU_M[0], SWAP4_STARTS_ENU_M[3], SWAP4_STARTS_ENU_M[2])


@dataclass
class SilentNeighbourRun:
    """What :func:`fly_with_a_silent_neighbour` saw: minima [m], the closest ellipsoid pair and
    when [s since the goals], whether vehicle 0 held vehicle 1 stale while it was silent, this
    process's longest gap between two looks near the silence and the stalls injected [s, wall]."""

    fleet: InProcessFleet
    min_separation_m: float = np.inf
    min_scaled_separation_m: float = np.inf
    closest: tuple[float, tuple[int, int]] | None = None
    stale_seen: bool = False
    muted_s: float | None = None
    back_s: float | None = None
    longest_stall_wall_s: float = 0.0
    injected_stall_wall_s: float = 0.0

    @property
    def all_arrived(self) -> bool:
        return all(float(np.linalg.norm(a.link.pos - np.array(g))) < 0.5
                   for a, g in zip(self.fleet.agents, SWAP4_GOALS_ENU_M))


def fly_with_a_silent_neighbour(seed: int, *, speedup: float = 3.0, mute_at_s: float = 2.0, mute_s: float = 2.0,
                                stall_ms: float = 0.0, stall_seed: int = 0,
                                configure: Callable[[AgentConfig], AgentConfig] | None = None) -> SilentNeighbourRun:
    """The swap (:data:`SWAP4_STARTS_ENU_M`) with vehicle 1's agent silent for ``mute_s`` from
    ``mute_at_s`` [s of mission time]: no predictions out, no new setpoints (its vehicle flies
    the last one), as a frozen companion computer. ``stall_ms`` > 0: this whole process also
    stalls 20 ms to ``stall_ms`` of wall time every 20-80 ms from 0.2 s before the silence for
    2.5 s (seeded by ``stall_seed``). ``seed``: the fleet's."""
    fleet = fake_fleet(SWAP4_STARTS_ENU_M, speedup, seed=seed, configure=configure)
    a1 = fleet.agents[1]
    real_publish, real_setpoint = a1.exchange.publish, a1.link.setpoint
    run = SilentNeighbourRun(fleet)
    rng = random.Random(stall_seed)
    wall = {"last": None, "next_stall": 0.0}

    async def no_setpoint(p, v, a=None):
        return None

    def on_tick(t, agents, queues):
        now = time.monotonic()
        if wall["last"] is not None and mute_at_s - 0.5 <= t <= mute_at_s + mute_s + 1.5:
            run.longest_stall_wall_s = max(run.longest_stall_wall_s, now - wall["last"])
        wall["last"] = now
        e, c, pair = _separations_now(agents)
        if c < run.min_scaled_separation_m and pair is not None:
            run.closest = (round(t, 2), pair)
        run.min_separation_m, run.min_scaled_separation_m = min(run.min_separation_m, e), min(run.min_scaled_separation_m, c)
        if run.muted_s is None and t >= mute_at_s:
            run.muted_s = t
            a1.exchange.publish = lambda pred: None
            a1.link.setpoint = no_setpoint
        if run.muted_s is not None and run.back_s is None:
            run.stale_seen |= 1 in agents[0].exchange.stale_ids(fleet.clock())
            if t >= run.muted_s + mute_s:
                run.back_s = t
                a1.exchange.publish, a1.link.setpoint = real_publish, real_setpoint
        if stall_ms > 0 and mute_at_s - 0.2 <= t <= mute_at_s + 2.3 and now >= wall["next_stall"]:
            d = rng.uniform(0.02, max(0.02, stall_ms / 1e3))
            run.injected_stall_wall_s += d
            time.sleep(d)
            wall["next_stall"] = time.monotonic() + rng.uniform(0.02, 0.08)
            wall["last"] = time.monotonic()  # an injected stall is not one this process suffered

    asyncio.run(fly(fleet, SWAP4_STARTS_ENU_M, SWAP4_GOALS_ENU_M, on_tick=on_tick))
    return run
