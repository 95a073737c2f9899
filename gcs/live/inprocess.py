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
    live = [a for a in agents if not a.link.dead]
    if len(live) < 2:
        return np.inf, np.inf
    pos = np.array([a.link.pos for a in live])
    rel = pos[:, None] - pos[None]
    big = np.eye(len(live)) * 1e9
    return (float((np.linalg.norm(rel, axis=2) + big).min()),
            float((np.linalg.norm(rel / SAFETY.scale_m, axis=2) + big).min()))
