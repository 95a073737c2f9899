"""Neighbour selection of the prediction exchange (core.reach) and its use in the exchange."""

from __future__ import annotations

import numpy as np
import pytest

from core.dmpc import DmpcConfig
from core.errors import ConfigError
from core.reach import REACH, ReachConfig, near_mask
from core.tick import is_stale
from gcs.live import wire
from gcs.live.exchange import MemoryNetwork, PredictionExchange

KEY = b"run-key-0123456789abcdef"
CFG = DmpcConfig()
RANGE_M = CFG.neighbour_range_m()
SCALE = CFG.scale_m


def test_never_leaves_out_a_vehicle_that_could_come_within_range_over_the_window():
    """Property: whenever the rule says far, no motion at or under the reach speed (the
    receiver's since it was last heard, then both vehicles' over the window W) brings the pair
    within the planner's neighbour range plus tubes, in the scaled metric."""
    rng = np.random.default_rng(7)
    v = REACH.reach_speed_mps
    w = REACH.window_s
    far_seen = near_seen = 0
    for _ in range(1500):
        own = rng.uniform(-120, 120, 3)
        heard = rng.uniform(-120, 120, 3)
        age = rng.choice([0.0, rng.uniform(0, 2.0)])
        own_tube, tube = rng.uniform(0, 1.5), rng.uniform(0, 1.5)
        near = near_mask(own, own_tube, heard[None], np.array([age]), np.array([tube]),
                         range_m=RANGE_M, scale=SCALE)[0]
        if near:
            near_seen += 1
            continue
        far_seen += 1
        # adversarial motions: the receiver flew for `age` since it was heard, then both fly
        # for W; each leg at the reach speed, along random directions and straight at the other
        for trial in range(6):
            def unit() -> np.ndarray:
                u = rng.normal(size=3)
                return u / np.linalg.norm(u)
            toward = (own - heard) / np.linalg.norm(own - heard)
            d1 = toward if trial == 0 else unit()
            d2 = -toward if trial == 0 else unit()
            d3 = toward if trial == 0 else unit()
            receiver_now = heard + d1 * v * age
            for tau in np.linspace(0.0, w, 12):
                r = receiver_now + d3 * v * tau
                s = own + d2 * v * tau
                dist = np.linalg.norm((r - s) / SCALE)
                assert dist >= RANGE_M + own_tube + tube - 1e-9, (own, heard, age, tau)
    assert far_seen > 150 and near_seen > 150  # both verdicts were exercised


def test_within_range_unheard_or_undated_receivers_are_near():
    own = np.zeros(3)
    others = np.array([[RANGE_M * 0.5, 0, 0], [500.0, 0, 0], [500.0, 0, 0], [np.nan] * 3, [500.0, 0, 0]])
    age = np.array([0.0, 0.0, np.inf, np.inf, np.nan])
    near = near_mask(own, 0.0, others, age, np.zeros(5), range_m=RANGE_M, scale=SCALE)
    assert near.tolist() == [True, False, True, True, True]
    # the same far receiver becomes near once it is within range plus what the window allows
    edge = RANGE_M + 2 * REACH.reach_speed_mps * REACH.window_s
    near = near_mask(own, 0.0, np.array([[edge - 0.1, 0, 0], [edge + 0.1, 0, 0]]), np.zeros(2), np.zeros(2),
                     range_m=RANGE_M, scale=SCALE)
    assert near.tolist() == [True, False]


def test_reach_config_rejects_nonsense():
    with pytest.raises(ConfigError):
        ReachConfig(reach_speed_mps=0.0)
    with pytest.raises(ConfigError):
        ReachConfig(far_period_s=float("nan"))


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _pred(vid: int, step: int, t0: float, pos, k: int = 16, h: float = 0.2) -> wire.WirePrediction:
    p = np.tile(np.asarray(pos, float), (k, 1))
    return wire.WirePrediction(vid, step, t0, h, p, np.zeros((k, 3)))


def test_far_receiver_hears_every_far_period_marked_far_and_does_not_go_stale():
    net, clock = MemoryNetwork(), Clock()
    ex = {i: PredictionExchange(i, KEY, net.endpoint(i), clock) for i in range(3)}
    for e in ex.values():
        e.select_near(RANGE_M, SCALE)
    pos = {0: (0.0, 0.0, 10.0), 1: (5.0, 0.0, 10.0), 2: (200.0, 0.0, 10.0)}
    got = {1: [], 2: []}
    for step in range(26):  # 5 s at h = 0.2
        clock.t = step * 0.2
        for i in (1, 2):
            ex[i].publish(_pred(i, step, clock.t, pos[i]))
        ex[0].pump()
        ex[0].publish(_pred(0, step, clock.t, pos[0]))
        for i in (1, 2):
            ex[i].pump()
            nb = ex[i].latest(0)
            if nb is not None and nb.step == step:
                got[i].append((step, nb.far))
            heard = [h for h in ex[i].heard() if h.vehicle_id == 0]
            if step > 1:
                assert heard and not is_stale(heard[0], clock.t, ex[i].stale_after_s), (i, step)
    assert len(got[1]) == 26 and not any(far for _, far in got[1])  # near: every step, unmarked
    steps_far = [s for s, far in got[2] if far]
    assert 5 <= len(steps_far) <= 7 and len(steps_far) == len(got[2])  # ~every second, marked
    assert ex[0].stats.far_skipped > 0
    # the far vehicle comes close: from its next step it hears every step again
    pos[2] = (20.0, 0.0, 10.0)
    for step in range(26, 30):
        clock.t = step * 0.2
        ex[2].publish(_pred(2, step, clock.t, pos[2]))
        ex[0].pump()
        ex[0].publish(_pred(0, step, clock.t, pos[0]))
        ex[2].pump()
        if step >= 27:
            assert ex[2].latest(0).step == step and not ex[2].latest(0).far


def test_a_far_sender_that_stops_goes_stale_after_its_quiet_allowance():
    net, clock = MemoryNetwork(), Clock()
    a, b = PredictionExchange(0, KEY, net.endpoint(0), clock), PredictionExchange(1, KEY, net.endpoint(1), clock)
    a.select_near(RANGE_M, SCALE)
    b.publish(_pred(1, 0, 0.0, (300.0, 0, 10)))
    a.pump()
    a.publish(_pred(0, 0, 0.0, (0, 0, 10)))
    b.pump()
    assert b.latest(0).far
    (h,) = b.heard()
    allowance = b.stale_after_s + REACH.far_period_s
    assert not is_stale(h, allowance - 0.01, b.stale_after_s)
    assert is_stale(h, allowance + 0.01, b.stale_after_s)


def test_a_slowed_sender_stepping_every_second_is_not_stale_between_its_steps():
    net, clock = MemoryNetwork(), Clock()
    a, b = PredictionExchange(0, KEY, net.endpoint(0), clock), PredictionExchange(1, KEY, net.endpoint(1), clock)
    h = 0.2 / 0.2  # its fleet slowed to 20 %: a prediction every 1 s of mission time
    a.publish(_pred(0, 0, 0.0, (0, 0, 10), h=h))
    b.pump()
    (heard,) = b.heard()
    assert not is_stale(heard, 0.99 * h, b.stale_after_s)  # nominal rule: stale after 0.5 s
    assert not is_stale(heard, 2.4 * h, b.stale_after_s)
    assert is_stale(heard, 2.6 * h, b.stale_after_s)  # 2.5 of its own steps silent: stale


def test_decode_cache_shares_one_decode_and_still_refuses_forgeries_and_replays():
    cache = wire.DecodeCache(KEY)
    data = wire.encode(_pred(3, 1, 0.5, (1, 2, 3)), KEY)
    a, b = cache(data), cache(bytes(data))
    assert a is b and cache.hits == 1 and cache.misses == 1
    with pytest.raises(ValueError):
        a.pos_enu_m[0, 0] = 9.0  # shared between agents: read-only
    with pytest.raises(wire.WireError):
        cache(data[:-1] + bytes([data[-1] ^ 1]))
    guard = wire.ReplayGuard(0)
    guard.check(cache(data))
    with pytest.raises(wire.WireError) as exc:
        guard.check(cache(data))
    assert exc.value.reason == "replayed"
