"""Versioned binary wire format of the DMPC agents' predicted trajectories.

One UDP datagram carries one prediction of one vehicle. All integers and floats are
little-endian; the layout of version 3 is::

    offset  size     field
    0       4        magic            b"GCSP"
    4       1        version          3 (2 had no flags; 1 a reserved u16 where ``tube_mm`` is)
    5       1        flags            bit 0 ``FLAG_FAR``: the sender judged this receiver far
                                      (:mod:`core.reach`) and may stay quiet towards it for
                                      ``far_period_s``; bit 1 ``FLAG_SETPOINT``: the setpoint
                                      block follows the velocities; other bits reserved (a
                                      receiver rejects them as malformed)
    6       2        vehicle_id       u16, the sender's fleet index (0-based)
    8       4        step             u32, the sender's DMPC step index (0, 1, 2, ... per run)
    12      8        t0_s             f64, time of the first sample in [s] on the run's shared
                                      mission clock (see ``gcs.live.agent``: scaled wall clock)
    20      8        h_s              f64, sample spacing in [s] (the sender's DMPC step h)
    28      2        k                u16, number of samples K (1..MAX_K)
    30      2        tube_mm          u16, the sender's tracking-error tube [mm, scaled metric]
                                      (``core.tick``; 65535 = 65.5 m or more)
    32      12·K     pos_enu_m        K×3 f32, positions in the fleet ENU frame [m], sample k at
                                      t0_s + k·h_s, row-major (x0 y0 z0 x1 ...)
    32+12K  12·K     vel_enu_mps      K×3 f32, velocities in the fleet ENU frame [m/s]
    32+24K  24       setpoint         only with ``FLAG_SETPOINT``: 3 f32 position [m] and 3 f32
                                      velocity [m/s], fleet ENU, of the setpoint the sender's
                                      autopilot is tracking at t0_s (a sender planning with an
                                      autopilot model publishes the vehicle's predicted flight,
                                      which lags its setpoints: if its computer freezes, the
                                      vehicle runs on after the setpoint, not after sample 0)
    32+24K  32       tag              HMAC-SHA256 under the run key over bytes [0, 32+24K)
     (+24)

Total length is ``32 + 24·K + 32`` bytes (424 B for K = 15), 24 more with the setpoint. Positions are float32: 1 mm
resolution out to ~16 km from the fleet origin, plenty for collision checks. The key is a random per-run secret
that the orchestrator hands to each agent at start; a datagram from another run, a forged one or a
corrupted one fails the tag check (``bad-mac``).

:func:`decode` checks a single datagram (``malformed``, ``truncated``, ``bad-version``,
``bad-mac``); :class:`ReplayGuard` adds the checks that need the receiver's state
(``from-self``, ``replayed``, ``out-of-order``). Both raise :class:`WireError` whose ``reason`` is
one of :data:`REASONS`; they never raise anything else on any input.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from dataclasses import dataclass, field

import numpy as np

from core.errors import TransportError

MAGIC = b"GCSP"
VERSION = 3
#: flags bit 0: sent to a receiver the sender judged far (core.reach)
FLAG_FAR = 0x01
#: flags bit 1: the setpoint block (6 f32) follows the velocities
FLAG_SETPOINT = 0x02
SETPOINT_LEN = 24
MAX_K = 256
#: Header: magic, version, flags, vehicle_id, step, t0_s, h_s, k, tube_mm.
_HEADER = struct.Struct("<4sBBHIddHH")
HEADER_LEN = _HEADER.size  # 32
TAG_LEN = 32
MIN_LEN = HEADER_LEN + TAG_LEN

#: Every reason a datagram can be dropped for.
REASONS = ("malformed", "truncated", "bad-version", "bad-mac", "replayed", "out-of-order", "from-self")


class WireError(TransportError):
    """A datagram was rejected; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        assert reason in REASONS, reason
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class WirePrediction:
    """One vehicle's predicted trajectory as carried on the wire.

    ``pos_enu_m`` and ``vel_enu_mps`` are (K, 3) float arrays in the fleet ENU frame, sample k at
    ``t0_s + k * h_s`` [s] on the mission clock.
    """

    vehicle_id: int
    step: int
    t0_s: float
    h_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    tube_m: float = 0.0  #: tracking-error tube [m, scaled metric], carried in mm
    far: bool = False  #: the far mark (``FLAG_FAR``): the sender may stay quiet for a while
    #: the setpoint the sender's autopilot tracks at ``t0_s`` (``FLAG_SETPOINT``): position [m]
    #: and velocity [m/s], (3,) each, fleet ENU; None when not carried
    setpoint_pos_enu_m: np.ndarray | None = None
    setpoint_vel_enu_mps: np.ndarray | None = None

    @property
    def k(self) -> int:
        """Number of samples K."""
        return int(self.pos_enu_m.shape[0])


def encoded_length(k: int, setpoint: bool = False) -> int:
    """Datagram length in bytes for K samples (and the setpoint block)."""
    return HEADER_LEN + 24 * k + (SETPOINT_LEN if setpoint else 0) + TAG_LEN


def encode(pred: WirePrediction, key: bytes) -> bytes:
    """Serialise ``pred`` and append its HMAC-SHA256 tag under ``key``.

    Raises :class:`TransportError` if the prediction cannot be represented (bad shape, id, step,
    non-finite numbers).
    """
    pos = np.ascontiguousarray(pred.pos_enu_m, dtype="<f4")
    vel = np.ascontiguousarray(pred.vel_enu_mps, dtype="<f4")
    if pos.ndim != 2 or pos.shape[1] != 3 or not 1 <= pos.shape[0] <= MAX_K or vel.shape != pos.shape:
        raise TransportError(f"prediction arrays must be (K, 3) with 1 <= K <= {MAX_K}, got {pos.shape}/{vel.shape}")
    if not (0 <= pred.vehicle_id <= 0xFFFF and 0 <= pred.step <= 0xFFFFFFFF):
        raise TransportError(f"vehicle id {pred.vehicle_id} or step {pred.step} out of range")
    if not (math.isfinite(pred.t0_s) and math.isfinite(pred.h_s) and pred.h_s > 0):
        raise TransportError(f"bad time stamp t0={pred.t0_s} h={pred.h_s}")
    if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
        raise TransportError("prediction contains non-finite values")
    if not (math.isfinite(pred.tube_m) and pred.tube_m >= 0):
        raise TransportError(f"bad tube {pred.tube_m}")
    tube_mm = min(int(math.ceil(pred.tube_m * 1000.0)), 0xFFFF)  # rounded up: never smaller
    flags = FLAG_FAR if pred.far else 0
    tail = b""
    if (pred.setpoint_pos_enu_m is None) != (pred.setpoint_vel_enu_mps is None):
        raise TransportError("a setpoint needs both its position and its velocity")
    if pred.setpoint_pos_enu_m is not None:
        sp = np.concatenate([np.asarray(pred.setpoint_pos_enu_m, float).reshape(-1),
                             np.asarray(pred.setpoint_vel_enu_mps, float).reshape(-1)]).astype("<f4")
        if sp.shape != (6,) or not np.isfinite(sp).all():
            raise TransportError("the setpoint must be a finite position (3,) and velocity (3,)")
        flags |= FLAG_SETPOINT
        tail = sp.tobytes()
    header = _HEADER.pack(MAGIC, VERSION, flags, pred.vehicle_id, pred.step, float(pred.t0_s), float(pred.h_s), pos.shape[0], tube_mm)
    body = header + pos.tobytes() + vel.tobytes() + tail
    return body + hmac.new(key, body, hashlib.sha256).digest()


def decode(data: bytes, key: bytes) -> WirePrediction:
    """Parse and authenticate one datagram.

    Raises :class:`WireError` with reason ``malformed`` (not ours / inconsistent fields),
    ``truncated`` (shorter than its header says), ``bad-version`` or ``bad-mac``. Any byte string
    gives either a prediction or a ``WireError``.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("malformed", "not bytes")
    data = bytes(data)
    if len(data) < 6:
        raise WireError("truncated" if MAGIC.startswith(data[:4]) else "malformed", f"{len(data)} bytes")
    if data[:4] != MAGIC:
        raise WireError("malformed", "bad magic")
    if data[4] != VERSION:
        raise WireError("bad-version", f"version {data[4]}, expected {VERSION}")
    if len(data) < MIN_LEN:
        raise WireError("truncated", f"{len(data)} bytes < {MIN_LEN}")
    _magic, _ver, flags, vehicle_id, step, t0_s, h_s, k, tube_mm = _HEADER.unpack_from(data)
    if flags & ~(FLAG_FAR | FLAG_SETPOINT) or not 1 <= k <= MAX_K:
        raise WireError("malformed", f"flags={flags} k={k}")
    has_sp = bool(flags & FLAG_SETPOINT)
    need = encoded_length(k, has_sp)
    if len(data) < need:
        raise WireError("truncated", f"{len(data)} bytes < {need} for K={k}")
    if len(data) > need:
        raise WireError("malformed", f"{len(data) - need} trailing bytes")
    body, tag = data[: need - TAG_LEN], data[need - TAG_LEN :]
    if not hmac.compare_digest(tag, hmac.new(key, body, hashlib.sha256).digest()):
        raise WireError("bad-mac", f"from claimed vehicle {vehicle_id}")
    # Authenticated from here on: the sender is one of ours, but still check the numbers.
    arr = np.frombuffer(body, dtype="<f4", offset=HEADER_LEN).astype(np.float64)
    if not (math.isfinite(t0_s) and math.isfinite(h_s) and h_s > 0 and np.isfinite(arr).all()):
        raise WireError("malformed", "non-finite values")
    arr.setflags(write=False)  # a decoded prediction may be shared (DecodeCache): read-only
    pos = arr[: 3 * k].reshape(k, 3)
    vel = arr[3 * k : 6 * k].reshape(k, 3)
    sp_pos = arr[6 * k : 6 * k + 3] if has_sp else None
    sp_vel = arr[6 * k + 3 : 6 * k + 6] if has_sp else None
    return WirePrediction(int(vehicle_id), int(step), float(t0_s), float(h_s), pos, vel, tube_mm / 1000.0,
                          bool(flags & FLAG_FAR), sp_pos, sp_vel)


class DecodeCache:
    """:func:`decode` under one key, remembering what it decoded: the agents of one process
    receive the same datagram once each (every sender sends the same bytes to all its near
    receivers), and the tag check and the parse are the costly part (~26 µs). A byte-equal copy
    of an authenticated datagram is authentic; replays are still each receiver's
    :class:`ReplayGuard`'s to refuse. Rejected datagrams are not remembered."""

    def __init__(self, key: bytes, max_entries: int = 4096) -> None:
        self.key = key
        self.max_entries = max_entries
        self._memo: dict[bytes, WirePrediction] = {}
        self.hits = 0
        self.misses = 0

    def __call__(self, data: bytes) -> WirePrediction:
        data = bytes(data)
        pred = self._memo.get(data)
        if pred is not None:
            self.hits += 1
            return pred
        pred = decode(data, self.key)
        self.misses += 1
        if len(self._memo) >= self.max_entries:
            self._memo.clear()  # a run's datagrams are all new after a step or two
        self._memo[data] = pred
        return pred


@dataclass
class ReplayGuard:
    """Receiver-side checks that need state: ``from-self``, ``replayed``, ``out-of-order``.

    Per sender it remembers the newest accepted step and the last ``window`` step indices seen.
    A step seen before is ``replayed`` (a duplicate or a captured datagram sent again); an unseen
    step older than the newest accepted is ``out-of-order`` (it would carry an older plan).
    """

    own_id: int
    window: int = 64
    _newest: dict[int, int] = field(default_factory=dict)
    _seen: dict[int, set[int]] = field(default_factory=dict)

    def check(self, pred: WirePrediction) -> None:
        """Accept ``pred`` (and remember it) or raise :class:`WireError`."""
        if pred.vehicle_id == self.own_id:
            raise WireError("from-self", f"vehicle {pred.vehicle_id}")
        seen = self._seen.setdefault(pred.vehicle_id, set())
        if pred.step in seen:
            raise WireError("replayed", f"vehicle {pred.vehicle_id} step {pred.step}")
        newest = self._newest.get(pred.vehicle_id)
        if newest is not None and pred.step < newest:
            raise WireError("out-of-order", f"vehicle {pred.vehicle_id} step {pred.step} < {newest}")
        seen.add(pred.step)
        self._newest[pred.vehicle_id] = pred.step
        if len(seen) > self.window:
            floor = pred.step - self.window
            self._seen[pred.vehicle_id] = {s for s in seen if s > floor}
