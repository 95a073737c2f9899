"""Prediction exchange between DMPC agents: datagram transports and the neighbour store.

Layers, each small and swappable:

* :class:`DatagramTransport` — moves opaque datagrams between vehicle ids. Implementations:
  :class:`UdpTransport` (one UDP socket per agent; addresses from :class:`TransportConfig`,
  loopback by default), :class:`MemoryNetwork`/:class:`MemoryTransport` (in-memory fake for
  tests) and :class:`LossyTransport` (wraps any transport and injects loss, delay and duplication
  from an injected, seeded random source, applied on the receiving side).
* :class:`PredictionExchange` — encodes/authenticates predictions (:mod:`gcs.live.wire`), rejects
  replays, keeps the latest prediction of each neighbour, counts drops by reason, measures ages,
  and applies the stale-neighbour rule.

Stale-neighbour rule: :func:`core.tick.neighbour_views` (the control tick's, shared with the
offline simulator); this module only keeps what was heard and when.
:meth:`PredictionExchange.add_static_obstacle` lets the orchestrator pin a lost vehicle's last
telemetry position as an obstacle (fresher than its last datagram).
"""

from __future__ import annotations

import dataclasses
import heapq
import random
import socket
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Protocol, Sequence

import numpy as np

from core.autopilot import AutopilotModel
from core.config import PORTS, TIMING
from core.errors import ConfigError, TransportError
from core.reach import ReachConfig, dilation_allowance_s, near_mask, quiet_allowance_s
from core.tick import HeardPrediction, NeighbourView, is_stale, neighbour_views
from gcs.live import wire





@dataclass(frozen=True)
class TransportConfig:
    """Where each agent listens for predictions.

    ``addresses`` maps vehicle id → (host, UDP port); when empty, vehicle i uses
    ``(host, port_base + i)``. ``stale_after_s`` [s, mission clock] is the silence after which a
    neighbour counts as stale (``core.config.TIMING``: 5 missed steps).
    """

    host: str = "127.0.0.1"
    port_base: int = PORTS.exchange_udp_base
    addresses: tuple[tuple[int, str, int], ...] = ()
    stale_after_s: float = TIMING.stale_after_s
    #: "near": every step only to the vehicles that could need it soon, the others every
    #: ``far_period_s`` (core.reach); "all": every step to everyone
    select: str = "near"
    far_period_s: float = 1.0

    def __post_init__(self) -> None:
        if not 1 <= self.port_base <= 65535:
            raise ConfigError(f"transport port_base {self.port_base} is not a UDP port")
        if self.stale_after_s <= 0:
            raise ConfigError(f"stale_after_s must be > 0, got {self.stale_after_s}")
        if self.select not in ("near", "all"):
            raise ConfigError(f"exchange selection must be 'near' or 'all', got {self.select!r}")
        if not self.far_period_s > 0:
            raise ConfigError(f"far_period_s must be > 0, got {self.far_period_s}")
        for vid, _host, port in self.addresses:
            if vid < 0 or not 1 <= port <= 65535:
                raise ConfigError(f"bad transport address for vehicle {vid}: port {port}")

    def address_map(self, vehicle_ids: Iterable[int]) -> dict[int, tuple[str, int]]:
        """Address of every vehicle in ``vehicle_ids``."""
        explicit = {vid: (host, port) for vid, host, port in self.addresses}
        out = {}
        for vid in vehicle_ids:
            if vid in explicit:
                out[vid] = explicit[vid]
            else:
                port = self.port_base + vid
                if port > 65535:
                    raise ConfigError(f"vehicle {vid}: UDP port {port} out of range")
                out[vid] = (self.host, port)
        return out


class DatagramTransport(Protocol):
    """Moves datagrams between agents identified by vehicle id."""

    def peers(self) -> Sequence[int]:
        """Vehicle ids this transport sends to (never its own)."""

    def send_to(self, peer_id: int, data: bytes) -> None:
        """Send one datagram to ``peer_id``; must not block or raise on a lost peer."""

    def recv_all(self) -> list[bytes]:
        """Return every datagram received since the last call, without blocking."""

    def fileno(self) -> int | None:
        """A file descriptor that becomes readable on arrival, or None."""

    def close(self) -> None:
        """Release resources."""


class UdpTransport:
    """One non-blocking UDP socket bound to this agent's address, unicasting to each peer."""

    def __init__(self, own_id: int, addresses: dict[int, tuple[str, int]]) -> None:
        if own_id not in addresses:
            raise ConfigError(f"no transport address for vehicle {own_id}")
        self.own_id = own_id
        self._peers = {vid: addr for vid, addr in addresses.items() if vid != own_id}
        self.send_errors = 0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(addresses[own_id])
        except OSError as exc:
            self._sock.close()
            raise TransportError(f"vehicle {own_id}: cannot bind UDP {addresses[own_id][0]}:{addresses[own_id][1]}: {exc.strerror or exc}") from None
        self._sock.setblocking(False)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self._sock.getsockname()

    def peers(self) -> Sequence[int]:
        return tuple(self._peers)

    def set_peer_address(self, peer_id: int, address: tuple[str, int]) -> None:
        """Add or change where ``peer_id`` is reached."""
        if peer_id != self.own_id:
            self._peers[peer_id] = address

    def send_to(self, peer_id: int, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._peers[peer_id])
        except OSError:  # full buffer, ICMP refused from a dead peer: count, never raise
            self.send_errors += 1

    def recv_all(self) -> list[bytes]:
        out = []
        while True:
            try:
                data = self._sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # ECONNREFUSED reported late by the kernel for an earlier send
                self.send_errors += 1
                continue
            out.append(data)

    def fileno(self) -> int | None:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()


class MemoryNetwork:
    """In-memory fake network connecting :class:`MemoryTransport` endpoints (tests)."""

    def __init__(self) -> None:
        self.queues: dict[int, deque[bytes]] = {}

    def endpoint(self, own_id: int) -> "MemoryTransport":
        """Create the endpoint of ``own_id``."""
        self.queues.setdefault(own_id, deque())
        return MemoryTransport(self, own_id)

    def inject(self, dest_id: int, data: bytes) -> None:
        """Deliver raw bytes to ``dest_id`` (e.g. an attacker's datagram)."""
        self.queues.setdefault(dest_id, deque()).append(bytes(data))


class MemoryTransport:
    """Endpoint of a :class:`MemoryNetwork`; peers are all other endpoints."""

    def __init__(self, net: MemoryNetwork, own_id: int) -> None:
        self.net = net
        self.own_id = own_id

    def peers(self) -> Sequence[int]:
        return tuple(v for v in self.net.queues if v != self.own_id)

    def send_to(self, peer_id: int, data: bytes) -> None:
        self.net.inject(peer_id, data)

    def recv_all(self) -> list[bytes]:
        q = self.net.queues[self.own_id]
        out = list(q)
        q.clear()
        return out

    def fileno(self) -> int | None:
        return None

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class LossConfig:
    """Injected faults per received datagram: loss probability, extra copies, delay [s]."""

    loss_p: float = 0.0
    dup_p: float = 0.0
    delay_min_s: float = 0.0
    delay_max_s: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.loss_p <= 1.0 and 0.0 <= self.dup_p <= 1.0):
            raise ConfigError(f"loss and duplication probabilities must be in [0, 1], got {self.loss_p}, {self.dup_p}")
        if not 0.0 <= self.delay_min_s <= self.delay_max_s:
            raise ConfigError(f"bad delay range [{self.delay_min_s}, {self.delay_max_s}] s")

    @property
    def active(self) -> bool:
        return self.loss_p > 0 or self.dup_p > 0 or self.delay_max_s > 0


class LossyTransport:
    """Wraps a transport; drops, delays and duplicates what it receives.

    ``rng`` is the injected random source (``random.Random(seed)``) and ``clock`` the time source
    [s] for delays, so tests are deterministic. ``injected`` counts what was done.
    """

    def __init__(self, inner: DatagramTransport, faults: LossConfig, rng: random.Random,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.inner = inner
        self.faults = faults
        self.rng = rng
        self.clock = clock
        self._held: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self.injected = {"lost": 0, "duplicated": 0, "delayed": 0}

    def peers(self) -> Sequence[int]:
        return self.inner.peers()

    def send_to(self, peer_id: int, data: bytes) -> None:
        self.inner.send_to(peer_id, data)

    def _hold(self, now: float, data: bytes) -> None:
        f = self.faults
        delay = self.rng.uniform(f.delay_min_s, f.delay_max_s) if f.delay_max_s > 0 else 0.0
        if delay > 0:
            self.injected["delayed"] += 1
        self._seq += 1
        heapq.heappush(self._held, (now + delay, self._seq, data))

    def recv_all(self) -> list[bytes]:
        now = self.clock()
        f = self.faults
        for data in self.inner.recv_all():
            if self.rng.random() < f.loss_p:
                self.injected["lost"] += 1
                continue
            self._hold(now, data)
            if f.dup_p > 0 and self.rng.random() < f.dup_p:
                self.injected["duplicated"] += 1
                self._hold(now, data)
        out = []
        while self._held and self._held[0][0] <= now:
            out.append(heapq.heappop(self._held)[2])
        return out

    def fileno(self) -> int | None:
        return self.inner.fileno()

    def close(self) -> None:
        self.inner.close()


@dataclass
class _Neighbour:
    pred: wire.WirePrediction
    recv_s: float
    received: int = 0


@dataclass
class ExchangeStats:
    """Counters of one agent's exchange (JSON-loggable via :meth:`to_dict`)."""

    sent: int = 0  #: predictions published
    received: int = 0
    datagrams_sent: int = 0  #: datagrams sent (a prediction goes to several receivers)
    far_skipped: int = 0  #: datagrams not sent to far receivers (core.reach)
    dropped: dict[str, int] = field(default_factory=lambda: {r: 0 for r in wire.REASONS})
    ages_s: deque = field(default_factory=lambda: deque(maxlen=500))
    #: ages [s] per sending peer since the last :meth:`take_peer_ages`
    peer_ages_s: dict = field(default_factory=dict)

    def take_peer_ages(self) -> dict[int, list[float]]:
        """Ages per peer received since the previous call (and forget them)."""
        out, self.peer_ages_s = self.peer_ages_s, {}
        return out

    def to_dict(self) -> dict:
        ages = np.asarray(self.ages_s, dtype=float)
        return {
            "sent": self.sent,
            "received": self.received,
            "datagrams_sent": self.datagrams_sent,
            "far_skipped": self.far_skipped,
            "dropped": dict(self.dropped),
            "dropped_total": int(sum(self.dropped.values())),
            "age_s_mean": float(ages.mean()) if ages.size else None,
            "age_s_p95": float(np.percentile(ages, 95)) if ages.size else None,
            "age_s_max": float(ages.max()) if ages.size else None,
        }


class PredictionExchange:
    """One agent's side of the exchange: publish own predictions, keep neighbours' latest.

    ``clock`` returns the mission-clock time [s] (same clock as the predictions' ``t0_s``); the
    age of a prediction is ``arrival time − t0_s``.
    """

    def __init__(self, own_id: int, key: bytes, transport: DatagramTransport,
                 clock: Callable[[], float], stale_after_s: float = TIMING.stale_after_s,
                 decoder: Callable[[bytes], wire.WirePrediction] | None = None,
                 far_period_s: float = 1.0) -> None:
        self.own_id = own_id
        self.key = key
        self.transport = transport
        self.clock = clock
        self.stale_after_s = stale_after_s
        self.decode = decoder or (lambda data: wire.decode(data, key))
        self.reach = ReachConfig(far_period_s=far_period_s, stale_after_s=stale_after_s)
        self._select: tuple[float, np.ndarray] | None = None
        self._far_sent_s: dict[int, float] = {}
        self.guard = wire.ReplayGuard(own_id)
        self.stats = ExchangeStats()
        self._latest: dict[int, _Neighbour] = {}
        self._static: dict[int, np.ndarray] = {}
        self._static_tube: dict[int, float] = {}
        #: the fleet's setpoints carry acceleration feed-forward: a silent neighbour's target runs
        #: on with its plan's acceleration too (core.tick.frozen_prediction)
        self.accel_ff = False
        #: the vehicles whose agents share this agent's process (core.tick.neighbour_views)
        self.co_frozen_ids: frozenset[int] = frozenset()
        #: the fleet's autopilot model: how a frozen neighbour's copter flies its stopped target
        #: (core.tick.frozen_prediction; None: ArduCopter's defaults)
        self.autopilot: AutopilotModel | None = None

    def select_near(self, range_m: float, scale: np.ndarray) -> None:
        """From now on send each prediction every step only to near receivers, the far ones every
        ``far_period_s`` marked far (:mod:`core.reach`); ``range_m`` [m, scaled]: the planner's
        neighbour range, ``scale``: its metric's axis scales."""
        self._select = (float(range_m), np.asarray(scale, float).reshape(3))

    def publish(self, pred: wire.WirePrediction) -> None:
        """Send ``pred`` (sample 0: the measured position) to every peer, or, with
        :meth:`select_near`, to the near ones and, every ``far_period_s``, the far ones."""
        peers = list(self.transport.peers())
        near = np.ones(len(peers), dtype=bool)
        if self._select is not None and peers:
            range_m, scale = self._select
            pos = np.full((len(peers), 3), np.nan)
            age = np.full(len(peers), np.inf)
            tube = np.zeros(len(peers))
            for i, peer in enumerate(peers):
                nb = self._latest.get(peer)
                if nb is not None and nb.pred.step >= 0:  # heard itself (not a seed)
                    pos[i] = nb.pred.pos_enu_m[0]
                    age[i] = pred.t0_s - nb.pred.t0_s
                    tube[i] = nb.pred.tube_m
            near = near_mask(pred.pos_enu_m[0], pred.tube_m, pos, age, tube, range_m=range_m, scale=scale,
                             cfg=self.reach)
        data = wire.encode(pred, self.key)
        far_data = None
        due = self.reach.far_period_s - 0.5 * pred.h_s
        for peer, is_near in zip(peers, near):
            if is_near:
                self.transport.send_to(peer, data)
                self._far_sent_s.pop(peer, None)
            elif pred.t0_s - self._far_sent_s.get(peer, -np.inf) >= due:
                if far_data is None:
                    far_data = wire.encode(dataclasses.replace(pred, far=True), self.key)
                self.transport.send_to(peer, far_data)
                self._far_sent_s[peer] = pred.t0_s
            else:
                self.stats.far_skipped += 1
                continue
            self.stats.datagrams_sent += 1
        self.stats.sent += 1

    def pump(self) -> int:
        """Drain the transport; return how many predictions were accepted. Never raises on bad
        datagrams: they are counted in ``stats.dropped`` by reason."""
        accepted = 0
        now = self.clock()
        for data in self.transport.recv_all():
            try:
                pred = self.decode(data)
                self.guard.check(pred)
            except wire.WireError as exc:
                self.stats.dropped[exc.reason] += 1
                continue
            nb = self._latest.get(pred.vehicle_id)
            count = nb.received + 1 if nb else 1
            self._latest[pred.vehicle_id] = _Neighbour(pred, now, count)
            self.stats.received += 1
            self.stats.ages_s.append(now - pred.t0_s)
            self.stats.peer_ages_s.setdefault(pred.vehicle_id, []).append(now - pred.t0_s)
            accepted += 1
        return accepted

    def add_static_obstacle(self, vehicle_id: int, pos_enu_m: Sequence[float] | Sequence[Sequence[float]],
                            tube_m: float = 0.0) -> None:
        """Pin an obstacle at ``pos_enu_m`` [m, ENU], a point (3,) or points (P, 3), with tube
        ``tube_m`` [m] for the rest of the run (a lost vehicle's last known position; pinning
        again replaces it); point k is reported with id ``STATIC_ID_BASE·(k + 1) + vehicle_id``."""
        self._static[vehicle_id] = np.asarray(pos_enu_m, dtype=float).reshape(-1, 3)
        self._static_tube[vehicle_id] = float(tube_m)

    def seed(self, vehicle_id: int, t_s: float, pos_enu_m: Sequence[float], vel_enu_mps: Sequence[float],
             horizon_k: int, h_s: float) -> bool:
        """Know neighbour ``vehicle_id`` from someone else's word (the orchestrator's telemetry at
        mission time ``t_s`` [s]: ``pos_enu_m`` [m], ``vel_enu_mps`` [m/s], fleet ENU) until it
        is heard itself: a neighbour never heard from would otherwise be no obstacle at all (at
        the start of a transform, a starved agent may not have published yet). The seed is a
        constant-velocity prediction of K+1 samples stamped ``t_s``, so the stale rule applies to
        it as to any prediction; it never replaces a newer one. True if it was taken."""
        if vehicle_id == self.own_id:
            return False
        nb = self._latest.get(vehicle_id)
        if nb is not None and nb.pred.t0_s >= t_s:
            return False
        p0 = np.asarray(pos_enu_m, float).reshape(3)
        v0 = np.asarray(vel_enu_mps, float).reshape(3)
        k = np.arange(horizon_k + 1)[:, None] * h_s
        pred = wire.WirePrediction(vehicle_id, -1, float(t_s), float(h_s), p0 + k * v0, np.tile(v0, (horizon_k + 1, 1)))
        self._latest[vehicle_id] = _Neighbour(pred, float(t_s), nb.received if nb else 0)
        return True

    def known(self) -> tuple[int, ...]:
        """Ids of neighbours heard from at least once."""
        return tuple(sorted(self._latest))

    def latest(self, vehicle_id: int) -> wire.WirePrediction | None:
        """The newest accepted prediction of ``vehicle_id``."""
        nb = self._latest.get(vehicle_id)
        return nb.pred if nb else None

    def heard(self) -> list[HeardPrediction]:
        """The newest prediction of every neighbour heard from, with its arrival time."""
        return [HeardPrediction(vid, nb.pred.t0_s, nb.pred.h_s, nb.pred.pos_enu_m, nb.pred.vel_enu_mps, nb.recv_s,
                                nb.pred.tube_m, quiet_allowance_s(nb.pred.far, self.reach)
                                + dilation_allowance_s(nb.pred.h_s, self.stale_after_s),
                                nb.pred.setpoint_pos_enu_m, nb.pred.setpoint_vel_enu_mps)
                for vid, nb in sorted(self._latest.items())]

    def views(self, t_s: float, horizon_k: int, h_s: float) -> list[NeighbourView]:
        """Neighbours for a tick at mission time ``t_s`` [s], after the stale rule
        (:func:`core.tick.neighbour_views`), with the pinned obstacles."""
        return neighbour_views(self.heard(), t_s, horizon_k=horizon_k, h_s=h_s,
                               stale_after_s=self.stale_after_s, pinned_enu_m=self._static,
                               pinned_tube_m=self._static_tube, accel_ff=self.accel_ff,
                               co_frozen_ids=self.co_frozen_ids, autopilot=self.autopilot)

    def stale_ids(self, t_s: float) -> tuple[int, ...]:
        """Neighbours stale at mission time ``t_s`` (the tick's rule, :func:`core.tick.is_stale`)."""
        return tuple(h.vehicle_id for h in self.heard() if is_stale(h, t_s, self.stale_after_s))

    def close(self) -> None:
        self.transport.close()
