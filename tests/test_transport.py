"""Prediction exchange: UDP loopback round trip, fakes, injected faults, the stale rule."""

from __future__ import annotations

import dataclasses

import random
import time

import numpy as np
import pytest

from core.errors import ConfigError, TransportError
from gcs.live import wire
from core.tick import STATIC_ID_BASE
from gcs.live.exchange import (
    LossConfig,
    LossyTransport,
    MemoryNetwork,
    PredictionExchange,
    TransportConfig,
    UdpTransport,
)

KEY = b"run-key-0123456789abcdef"


class Clock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def _pred(vid, step, t0, k=5, h=0.2, start=(0.0, 0.0, 10.0), vel=(1.0, 0.0, 0.0)):
    v = np.tile(np.asarray(vel, float), (k, 1))
    p = np.asarray(start, float) + np.arange(k)[:, None] * h * v
    return wire.WirePrediction(vid, step, t0, h, p, v)


def _udp_pair():
    a = UdpTransport(0, {0: ("127.0.0.1", 0)})
    b = UdpTransport(1, {1: ("127.0.0.1", 0)})
    a.set_peer_address(1, b.address)
    b.set_peer_address(0, a.address)
    return a, b


def _recv_until(tr, n, timeout=2.0):
    got, end = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < end:
        got += tr.recv_all()
        time.sleep(0.002)
    return got


def test_udp_loopback_round_trip_through_exchange():
    a, b = _udp_pair()
    clock = Clock(10.0)
    ea = PredictionExchange(0, KEY, a, clock)
    eb = PredictionExchange(1, KEY, b, clock)
    ea.publish(_pred(0, 1, 9.9))
    end = time.monotonic() + 2
    while not eb.pump() and time.monotonic() < end:
        time.sleep(0.002)
    assert eb.known() == (0,)
    assert eb.latest(0).step == 1
    st = eb.stats.to_dict()
    assert st["received"] == 1 and st["dropped_total"] == 0
    assert st["age_s_max"] == pytest.approx(0.1)
    assert ea.stats.sent == 1
    a.close(), b.close()


def test_udp_bind_clash_is_transport_error():
    a = UdpTransport(0, {0: ("127.0.0.1", 0)})
    with pytest.raises(TransportError, match="cannot bind"):
        UdpTransport(1, {1: a.address})
    a.close()


def test_send_to_dead_peer_never_raises():
    a, b = _udp_pair()
    b.close()
    for _ in range(5):
        a.send_to(1, b"x")
        a.recv_all()
    a.close()


def test_config_addresses_default_loopback_and_explicit():
    cfg = TransportConfig(port_base=20000, addresses=((2, "127.0.0.5", 30000),))
    assert cfg.address_map([0, 2]) == {0: ("127.0.0.1", 20000), 2: ("127.0.0.5", 30000)}
    with pytest.raises(ConfigError):
        TransportConfig(port_base=0)
    with pytest.raises(ConfigError):
        TransportConfig(port_base=65535).address_map([3])


def test_exchange_counts_every_drop_reason_and_keeps_latest():
    net = MemoryNetwork()
    ta, tb = net.endpoint(0), net.endpoint(1)
    clock = Clock(5.0)
    eb = PredictionExchange(1, KEY, tb, clock)
    good = wire.encode(_pred(0, 3, 4.9), KEY)
    net.inject(1, good)
    net.inject(1, good)  # replayed
    net.inject(1, wire.encode(_pred(0, 2, 4.7), KEY))  # out-of-order
    net.inject(1, wire.encode(_pred(1, 9, 4.9), KEY))  # from-self
    net.inject(1, wire.encode(_pred(0, 4, 4.9), b"other"))  # bad-mac
    net.inject(1, good[:50])  # truncated
    net.inject(1, b"garbage!")  # malformed
    net.inject(1, good[:4] + b"\x07" + good[5:])  # bad-version
    assert eb.pump() == 1
    assert eb.stats.dropped == {"malformed": 1, "truncated": 1, "bad-version": 1, "bad-mac": 1,
                                "replayed": 1, "out-of-order": 1, "from-self": 1}
    ea = PredictionExchange(0, KEY, ta, clock)
    ea.publish(_pred(0, 10, 5.0))
    assert eb.pump() == 1 and eb.latest(0).step == 10
    # the setpoint (a sender planning with an autopilot model) reaches the tick's view of it
    assert eb.heard()[0].setpoint is None
    ea.publish(dataclasses.replace(_pred(0, 11, 5.2), setpoint_pos_enu_m=np.array([1.0, 2.0, 10.0]),
                                   setpoint_vel_enu_mps=np.array([0.5, 0.0, 0.0])))
    assert eb.pump() == 1
    sp_pos, sp_vel = eb.heard()[0].setpoint
    np.testing.assert_allclose(sp_pos, [1.0, 2.0, 10.0])
    np.testing.assert_allclose(sp_vel, [0.5, 0.0, 0.0])
    assert eb.views(5.2, 4, 0.2)[0].pred.setpoint is not None


def test_lossy_transport_is_seeded_and_injects_loss_dup_delay():
    def run(seed):
        net = MemoryNetwork()
        tx, rx = net.endpoint(0), net.endpoint(1)
        clock = Clock(0.0)
        lossy = LossyTransport(rx, LossConfig(loss_p=0.2, dup_p=0.1, delay_min_s=0.0, delay_max_s=0.05),
                               random.Random(seed), clock)
        got = []
        for i in range(1000):
            tx.send_to(1, i.to_bytes(4, "little"))
            clock.t += 0.01
            got += lossy.recv_all()
        clock.t += 1.0
        got += lossy.recv_all()
        return [int.from_bytes(g, "little") for g in got], lossy.injected

    got1, inj1 = run(7)
    got2, _ = run(7)
    got3, _ = run(8)
    assert got1 == got2 and got1 != got3
    assert 150 <= inj1["lost"] <= 250  # ~20 %
    assert inj1["duplicated"] > 40 and inj1["delayed"] > 500
    assert len(got1) == 1000 - inj1["lost"] + inj1["duplicated"]
    assert any(b < a for a, b in zip(got1, got1[1:]))  # delays reorder
    with pytest.raises(ConfigError):
        LossConfig(loss_p=1.5)


def test_lossy_delivery_to_exchange_drops_duplicates_as_replayed():
    net = MemoryNetwork()
    tx, rx = net.endpoint(0), net.endpoint(1)
    clock = Clock(0.0)
    lossy = LossyTransport(rx, LossConfig(dup_p=1.0), random.Random(1), clock)
    ex = PredictionExchange(1, KEY, lossy, clock)
    tx.send_to(1, wire.encode(_pred(0, 1, 0.0), KEY))
    assert ex.pump() == 1
    assert ex.stats.dropped["replayed"] == 1


def test_stale_neighbour_follows_last_prediction_then_holds_its_end():
    net = MemoryNetwork()
    tx, rx = net.endpoint(0), net.endpoint(1)
    clock = Clock(0.0)
    ex = PredictionExchange(1, KEY, rx, clock, stale_after_s=1.0)
    tx.send_to(1, wire.encode(_pred(0, 1, 0.0, k=5, vel=(1.0, 0, 0)), KEY))  # x = 0 .. 0.8 over 0.8 s
    ex.pump()
    clock.t = 0.25
    (fresh,) = ex.views(clock.t, horizon_k=4, h_s=0.2)
    assert not fresh.stale and fresh.t0_s == 0.0 and ex.stale_ids(0.25) == ()
    clock.t = 0.5  # late (past its step and the grace): also its frozen run, not yet stale
    late, frozen = ex.views(clock.t, horizon_k=4, h_s=0.2)
    assert not late.stale and late.pred.quiet_m > 0 and frozen.vehicle_id == 3 * STATIC_ID_BASE + 0
    assert ex.stale_ids(0.5) == ()
    clock.t = 0.3 + 1.0  # silent for 1.3 s > 1.0 s
    # Too late to be fresh; still inside the prediction? No: t=1.3 is past its end at 0.8 s.
    v, ghost, stopped, _frozen = ex.views(1.3, horizon_k=4, h_s=0.2)
    assert v.stale and v.t0_s == 1.3 and ex.stale_ids(1.3) == (0,)
    # plus where its last setpoint takes it (core.tick.silent_prediction), from the first sample
    # of its last datagram, at 1 m/s
    from core.tick import HeardPrediction, silent_prediction

    assert ghost.vehicle_id == STATIC_ID_BASE + 0 and ghost.stale
    last = ex.heard()[0]
    np.testing.assert_allclose(ghost.pos_enu_m, silent_prediction(last, 1.3 + 0.2 * np.arange(5))[0])
    np.testing.assert_allclose(v.pos_enu_m[:, 0], 0.8, atol=1e-6)  # held at its last position
    np.testing.assert_allclose(stopped.pos_enu_m[:, 0], 0.0, atol=1e-6)  # or stopped where last measured
    np.testing.assert_allclose(v.vel_enu_mps, 0.0)
    ex.stale_after_s = 0.1
    v, *_ = ex.views(0.4, horizon_k=4, h_s=0.2)  # stale but inside the prediction: along it
    np.testing.assert_allclose(v.pos_enu_m[:, 0], [0.4, 0.6, 0.8, 0.8, 0.8], atol=1e-6)
    np.testing.assert_allclose(v.vel_enu_mps[:, 0], [1, 1, 0, 0, 0], atol=1e-6)


def test_orchestrator_obstacle_replaces_the_last_datagram_position():
    net = MemoryNetwork()
    tx, rx = net.endpoint(0), net.endpoint(1)
    clock = Clock(0.0)
    ex = PredictionExchange(1, KEY, rx, clock, stale_after_s=1.0)
    tx.send_to(1, wire.encode(_pred(0, 1, 0.0), KEY))
    ex.pump()
    ex.add_static_obstacle(0, (5.0, 5.0, 5.0), tube_m=1.5)
    views = ex.views(3.0, horizon_k=2, h_s=0.2)
    assert [v.vehicle_id for v in views] == [STATIC_ID_BASE]  # the pin replaces the stale plan
    np.testing.assert_allclose(views[0].pos_enu_m, [[5.0, 5.0, 5.0]] * 3)
    assert views[0].pred.tube_m == 1.5


def test_static_obstacle_is_reported_with_synthetic_id():
    net = MemoryNetwork()
    ex = PredictionExchange(1, KEY, net.endpoint(1), Clock(0.0))
    ex.add_static_obstacle(4, (1.0, 2.0, 3.0))
    (v,) = ex.views(2.0, horizon_k=3, h_s=0.2)
    assert v.vehicle_id == STATIC_ID_BASE + 4 and v.stale and v.pos_enu_m.shape == (4, 3)
    np.testing.assert_allclose(v.pos_enu_m, [[1, 2, 3]] * 4)


def test_seeded_neighbour_is_an_obstacle_until_heard_and_never_replaces_newer_news():
    net = MemoryNetwork()
    tx, rx = net.endpoint(0), net.endpoint(1)
    clock = Clock(2.0)
    ex = PredictionExchange(1, KEY, rx, clock, stale_after_s=1.0)
    assert ex.views(2.0, horizon_k=4, h_s=0.2) == []  # never heard: no obstacle at all
    assert not ex.seed(1, 2.0, (0, 0, 0), (0, 0, 0), 4, 0.2)  # not itself
    assert ex.seed(0, 2.0, (5.0, 0, 10), (0, 0, 0), 4, 0.2)
    (v,) = ex.views(2.25, horizon_k=4, h_s=0.2)
    assert v.vehicle_id == 0 and not v.stale
    np.testing.assert_allclose(v.pos_enu_m, np.tile([5.0, 0, 10], (5, 1)))
    # silent past stale_after_s: the stale rule applies to the seed as to a datagram
    assert ex.stale_ids(3.5) == (0,)
    # a datagram heard from the vehicle itself replaces the seed; an older seed does not undo it
    tx.send_to(1, wire.encode(_pred(0, 1, 2.2, k=5, start=(6.0, 0, 10)), KEY))
    clock.t = 2.3
    ex.pump()
    assert not ex.seed(0, 2.1, (5.0, 0, 10), (0, 0, 0), 4, 0.2)
    assert ex.latest(0).t0_s == 2.2 and ex.latest(0).pos_enu_m[0][0] == 6.0
