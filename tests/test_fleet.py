"""Fleet link: Fleet logic over FakeLinks, and MavsdkLink against the embedded simulator."""

import asyncio
import time

import numpy as np
import pytest

from core.errors import ConfigError, VehicleTimeout
from gcs.link.base import LinkConfig, VehicleLink
from gcs.link.fake import FakeLink, FakeVehicleModel
from gcs.link.fleet import Fleet, FleetError


def run(coro):
    return asyncio.run(coro)


def fake_fleet(n=3, models=None):
    models = models or {}
    links = [FakeLink(f"vehicle {i} (sysid {i + 1})", i + 1, (5.0 * i, 0, 0), model=models.get(i)) for i in range(n)]
    return Fleet(links), links


def test_fake_link_is_a_vehicle_link():
    assert isinstance(FakeLink("v", 1), VehicleLink)


def test_full_sequence_in_parallel():
    fleet, links = fake_fleet(3)

    async def go():
        await fleet.wait_healthy(5)
        await fleet.set_guided()
        await fleet.arm(5)
        await fleet.takeoff(10.0, 10)
        targets = np.array([[5.0 * i + 10, 0, 10] for i in range(3)])
        reports = await fleet.goto_enu(targets, speed_mps=2.0, time_scale=10.0, timeout_s=10)
        await fleet.land(10)
        return reports

    reports = run(go())
    assert all(r.arrived and r.error_m <= 0.5 for r in reports)
    for i, link in enumerate(links):
        assert link.calls[:4] == ["wait_healthy", "set_guided", "arm", "takeoff"]
        assert not link.armed and link.pos_enu_m[2] == pytest.approx(0.0)
        # position+velocity setpoints: the ramp carries velocity, the last one is the target at rest
        pos, vel = link.setpoints[-1]
        assert np.allclose(pos, [5.0 * i + 10, 0, 10]) and np.allclose(vel, 0)
        assert any(np.linalg.norm(v) > 1.9 for _, v in link.setpoints)


def test_arm_timeout_names_vehicle_and_statustext_others_landed():
    fleet, links = fake_fleet(3, {1: FakeVehicleModel(arm_refusal="PreArm: Compass not healthy")})

    async def go():
        await fleet.wait_healthy(5)
        await fleet.set_guided()
        with pytest.raises(FleetError) as info:
            await fleet.arm(0.3)
        failures = await fleet.land_all(10)
        return info.value, failures

    err, failures = run(go())
    assert list(err.failures) == [1]
    msg = str(err)
    assert "vehicle 1 (sysid 2)" in msg and "PreArm: Compass not healthy" in msg and "not armed" in msg
    assert failures == {}
    assert not any(l.armed for l in links)          # the armed ones were landed
    assert "land" in links[0].calls and "land" in links[2].calls


def test_operation_timeout_names_vehicle():
    fleet, links = fake_fleet(2, {0: FakeVehicleModel(unresponsive=True, ready_after_s=0.0)})

    async def go():
        with pytest.raises(FleetError) as info:
            await fleet.each("wait for health", lambda i, l: l.wait_healthy(30), timeout_s=0.3)
        return info.value

    err = run(go())
    assert isinstance(err.failures[0], VehicleTimeout)
    assert "vehicle 0 (sysid 1)" in str(err) and "within 0.3 s" in str(err)
    assert 1 not in err.failures


def test_lost_vehicle_fails_at_once():
    fleet, links = fake_fleet(2, {1: FakeVehicleModel(unresponsive=True)})

    async def go():
        async def kill_later():
            await asyncio.sleep(0.2)
            fleet.mark_lost(1, "vehicle 1 exited with code -9")
        asyncio.ensure_future(kill_later())
        t0 = time.monotonic()
        with pytest.raises(FleetError) as info:
            await fleet.wait_healthy(30)
        return info.value, time.monotonic() - t0

    err, dt = run(go())
    assert dt < 2.0
    assert "exited with code -9" in str(err.failures[1])


def test_setpoints_before_takeoff_do_nothing_like_arducopter():
    link = FakeLink("v", 1, model=FakeVehicleModel(ready_after_s=0))

    async def go():
        await link.set_guided()
        await link.arm()
        await link.set_position_velocity_enu((0, 0, 10))
        await asyncio.sleep(0.1)
        return link.telemetry()

    tel = run(go())
    assert tel.pos_enu_m[2] == pytest.approx(0.0)


def test_goto_rejects_bad_targets():
    fleet, _ = fake_fleet(2)
    with pytest.raises(ConfigError):
        run(fleet.goto_enu(np.zeros((3, 3))))
    with pytest.raises(ConfigError):
        run(fleet.goto_enu([[0, 0, float("nan")], [0, 0, 0]]))


def test_link_config_validated():
    with pytest.raises(ConfigError):
        LinkConfig(rate_local_hz=0)


# ---------------------------------------------------------------------------------------------
# MAVSDK against the embedded simulator (instances 20-39 are for tests)
# ---------------------------------------------------------------------------------------------
@pytest.mark.timeout(150)
def test_mavsdk_link_against_embedded_simulator(tmp_path):
    import sitl.builtin.__main__  # noqa: F401  (the simulator the test runs)
    from sitl_instances import lease

    with lease(2) as first:
        _mavsdk_link(tmp_path, first)


def _mavsdk_link(tmp_path, first):
    from core.frames import FleetFrame, GeoPoint, homes_for_formation
    from sitl.backend import BuiltinBackend, make_specs

    frame = FleetFrame(GeoPoint(47.397742, 8.545594, 488.0))
    pts = np.array([[0.0, 0.0, 10.0], [6.0, 3.0, 10.0]])
    # speedup 8 (7.1 s where speedup 5 took 9.4 s), the boot as long in wall time as at 5 with 15 s
    specs = make_specs(homes_for_formation(frame, pts), speedup=8.0, first_instance=first, first_sysid=31)
    backend = BuiltinBackend(extra_args=["--ready-s", "24"])  # pre-arm passes 3 s (wall) after boot
    backend.start(specs, tmp_path)

    async def go():
        fleet = await Fleet.connect([s.port for s in specs], frame, names=[s.name for s in specs], timeout_s=20)
        try:
            assert [l.sysid for l in fleet.links] == [31, 32]
            # before the position estimate is ready, arming is refused with a PreArm reason
            with pytest.raises(FleetError) as info:
                await fleet.arm(0.5)
            assert "not armed within 0.5 s" in str(info.value) and "Arm" in str(info.value), str(info.value)
            await fleet.wait_healthy(30)
            # a parameter set through the link, confirmed by the vehicle, the other's untouched
            from mavsdk.asyncio.plugins.param import ParamAsync

            other = await ParamAsync(fleet.links[1]._system).get_param_float("GUID_TIMEOUT")
            await fleet.links[0].set_param_float("GUID_TIMEOUT", other + 1.5)
            assert await ParamAsync(fleet.links[0]._system).get_param_float("GUID_TIMEOUT") == pytest.approx(other + 1.5)
            assert await ParamAsync(fleet.links[1]._system).get_param_float("GUID_TIMEOUT") == pytest.approx(other)
            tel = fleet.telemetry()
            # frames: each vehicle reports its own NED about its own home; the fleet frame puts
            # them where their homes are.
            assert np.allclose(tel[0].pos_enu_m, [0, 0, 0], atol=0.3)
            assert np.allclose(tel[1].pos_enu_m, [6, 3, 0], atol=0.3)
            assert all(t.healthy and not t.armed for t in tel)
            await fleet.set_guided()
            assert all(t.mode == "GUIDED" for t in fleet.telemetry())
            await fleet.arm(20)
            await fleet.takeoff(5.0, 30)
            targets = np.array([[2.0, -2.0, 6.0], [9.0, 3.0, 5.0]])
            reports = await fleet.goto_enu(targets, speed_mps=2.0, time_scale=8.0, timeout_s=30)
            assert all(r.arrived for r in reports)
            for t, target in zip(fleet.telemetry(), targets):
                assert np.linalg.norm(t.pos_enu_m - target) < 0.5
                assert t.in_air and t.armed and t.age_s < 1.0
                assert t.lat_deg == pytest.approx(frame.geodetic_from_enu(target).lat_deg, abs=1e-5)
            await fleet.land(40)
            assert not any(t.armed for t in fleet.telemetry())
        finally:
            await fleet.close()

    try:
        asyncio.run(go())
    finally:
        backend.stop()
    assert all(p.returncode is not None for p in backend.procs)


def test_mavsdk_telemetry_is_live_only_once_updates_come_a_stream_period_apart(monkeypatch):
    """After its process stalled, the LOCAL_POSITION_NED updates queued meanwhile arrive
    microseconds apart, each stamped on arrival, the first of them as long after the last one
    before the stall as the stall lasted: all are seconds old. The stream is live again only
    once one comes about one stream period after the one before."""
    from types import SimpleNamespace

    from core.frames import FleetFrame, GeoPoint
    from gcs.link import mavsdk as link_mod

    link = link_mod.MavsdkLink("v0", 5760, FleetFrame(GeoPoint(47.0, 8.0, 400.0)), LinkConfig(rate_local_hz=10.0))
    now = {"t": 100.0}
    monkeypatch.setattr(link_mod.time, "monotonic", lambda: now["t"])
    pv = SimpleNamespace(position=SimpleNamespace(north_m=1.0, east_m=2.0, down_m=-10.0),
                         velocity=SimpleNamespace(north_m_s=0.0, east_m_s=0.0, down_m_s=0.0))

    def update(after_s: float) -> bool:
        now["t"] += after_s
        link._on_local(pv)
        return link.local_streaming()

    assert not link.local_streaming()  # nothing heard yet
    assert not update(0.0) and update(0.1)  # the first one has no gap; then 10 Hz ...
    assert update(0.06) and update(0.14)  # ... with jitter
    assert not update(3.3)  # the head of a backlog queued over a 3.3 s stall
    assert not update(2.5e-5) and not update(3e-5)  # ... draining
    assert update(0.09)  # live again
    assert not update(0.4)  # four periods (a link that came back): not yet ...
    assert update(0.1)  # ... but the next one
    # a simulator at speedup 6 streams 10 Hz of its time at 60 Hz of wall time
    assert not update(1.0 / 60.0) and link.local_streaming(6.0)


@pytest.mark.parametrize("before_s", [3.0, 1.0])
def test_the_agent_sets_guid_timeout_and_puts_the_vehicles_own_value_back(before_s, monkeypatch):
    """Every agent sets GUID_TIMEOUT = 1 s on its vehicle (its frozen run assumes it); a vehicle
    it did not start gets its own value back when the agent closes (nothing is written when the
    vehicle already has 1 s)."""
    import asyncio

    from core.config import LIVE
    from gcs.link import mavsdk as mv
    from gcs.live.agent_config import AgentConfig
    from gcs.live.clock import MissionClock
    from gcs.live.vehicle_link import MavsdkAgentLink

    class ParamLink:
        def __init__(self):
            self.params, self.writes = {"GUID_TIMEOUT": before_s}, []

        async def wait_healthy(self, timeout_s):
            pass

        async def get_param_float(self, name, timeout_s=5.0):
            return self.params[name]

        async def set_param_float(self, name, value, timeout_s=5.0):
            self.params[name] = value
            self.writes.append((name, value))

        async def close(self):
            pass

    fake = ParamLink()

    async def connect(*a, **k):
        return fake

    monkeypatch.setattr(mv.MavsdkLink, "connect", staticmethod(connect))
    clock = MissionClock(time.time(), 1.0)
    cfg = AgentConfig(0, (0,), "tcpout://127.0.0.1:5760", (0.0, 0.0, 0.0), "00" * 32, clock.epoch_wall_s, 1.0)

    async def go():
        link = MavsdkAgentLink(cfg, clock)
        await link.start(5.0)
        during = fake.params["GUID_TIMEOUT"]
        await link.close()
        return during

    assert asyncio.run(go()) == pytest.approx(LIVE.guid_timeout_s)
    assert fake.params["GUID_TIMEOUT"] == pytest.approx(before_s)
    if before_s == LIVE.guid_timeout_s:
        assert fake.writes == []
    else:
        assert fake.writes == [("GUID_TIMEOUT", LIVE.guid_timeout_s), ("GUID_TIMEOUT", before_s)]
