"""Attach (``--fleet``) and missions (``gcs mission run``): fleets gcs did not start, several
formations in one run, each leg marked in the log and analysed on its own."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from core.errors import InputError
from gcs.link.fleetfile import load_fleet_file, probe_vehicle
from gcs.live.mission import load_mission
from sitl.ardupilot import serial0_port
from sitl_instances import lease

ROOT = Path(__file__).resolve().parent.parent
GCS = [sys.executable, "-m", "gcs"]
# these runs test other things than the capacity check, and low (a take-off to 4 m and a
# landing from it take ~15 s less of mission time than from the default 10 m)
FLY = ("--force", "--altitude", "4")


def _gcs(args, cwd, timeout=240, env=None):
    e = dict(os.environ, PYTHONPATH=str(ROOT), **(env or {}))
    return subprocess.run([*GCS, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=e)


def _summary(r) -> dict:
    return json.loads(r.stdout[r.stdout.index("{"):])


# -- files ------------------------------------------------------------------------------------


@pytest.mark.parametrize("text, match", [
    ('vehicles = 4\n[[leg]]\nformation = "grid"\nhold = 3\n', r"leg 1: unknown field 'hold'"),
    ('vehicles = 4\n[[leg]]\nformation = "grid"\n[[leg]]\nformation = "line"\nspeed_mps = 9\n',
     r"leg 2: field 'speed_mps' must be in"),
    ('[[leg]]\nformation = "M"\n[[leg]]\nformation = "grid"\nhold_s = -1\n', r"leg 2: field 'hold_s'"),
    ('[[leg]]\nformation = "M"\n[[leg]]\nformation = "no-such-shape"\n', r"leg 2: field 'formation'"),
    ('[[leg]]\nformation = "M"\n[[leg]]\nformation = "paper-N"\nassign = "magic"\n', r"leg 2: field 'assign'"),
    ('vehicles = 4\nend = "crash"\n[[leg]]\nformation = "grid"\n', r"end must be one of"),
    ('vehicles = 4\n', r"no \[\[leg\]\] entries"),
    ('vehicles = 4\n[[leg]\n', r"not valid TOML"),
])
def test_bad_mission_file_names_the_leg_and_field(tmp_path, text, match):
    p = tmp_path / "m.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        load_mission(p, known_methods=("improved-ga", "hungarian"))


def test_bad_mission_file_is_one_line_and_nothing_starts(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text('vehicles = 4\n[[leg]]\nformation = "grid"\nhold_s = "long"\n')
    r = _gcs(["mission", "run", str(p), "--backend", "builtin", *FLY], cwd=tmp_path, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "leg 1: field 'hold_s'" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "logs").exists()


def test_mission_run_takes_the_planner_options_of_transform(tmp_path, monkeypatch):
    """`gcs mission run --rows planes --autopilot-model prior` flies the mission with that
    planner (the preflight's DMPC config, which the agents get) and warns as transform does; by
    default the paper's planner; a bad --rows is one line, exit 2, before anything starts."""
    from typer.testing import CliRunner

    import gcs.cli.transform as tr
    from gcs.cli.main import app
    from gcs.live.orchestrator import preflight

    p = tmp_path / "m.toml"
    p.write_text('vehicles = 4\nstart = "line"\n[[leg]]\nformation = "grid"\n')
    seen = []
    monkeypatch.setattr(tr, "run_live", lambda cfg, **kw: seen.append(cfg))
    runner = CliRunner()
    base = ["mission", "run", str(p), "--backend", "fake", "--log", str(tmp_path / "x.mcap"), "--quiet", *FLY]
    r = runner.invoke(app, [*base, "--rows", "planes", "--autopilot-model", "prior"])
    assert r.exit_code == 0, r.output
    assert "--rows planes is experimental" in " ".join(seen[-1].planner_warnings(4))
    dmpc = preflight(seen[-1]).dmpc_cfg
    assert (dmpc.collision_share, dmpc.rows_every_step, dmpc.max_neighbour_slots) == (0.5, True, 30)
    assert dmpc.autopilot is not None
    r = runner.invoke(app, base)
    assert r.exit_code == 0, r.output
    assert seen[-1].planner_warnings(4) == []
    dmpc = preflight(seen[-1]).dmpc_cfg
    assert dmpc.autopilot is None and not dmpc.rows_every_step
    monkeypatch.undo()
    r = runner.invoke(app, [*base, "--rows", "bogus"])
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert r.exit_code == 2 and lines[-1].startswith("error:") and "--rows" in r.output and "bogus" in r.output, r.output
    assert "Traceback" not in r.output and not (tmp_path / "x.mcap").exists()


def test_shipped_demo_mission_resolves_by_name_and_path():
    m = load_mission("demo", known_methods=("improved-ga",))
    assert m.n == 13 and [leg.name for leg in m.legs] == ["G", "C", "S"]
    assert [leg.vel_max_xy_mps for leg in m.legs] == [2.5, 2.5, 2.5]
    assert load_mission(ROOT / "missions" / "demo.toml").legs[2].name == "S"


@pytest.mark.parametrize("text, match", [
    ('[[vehicle]]\nurl = "http://x:1"\n', "not a MAVSDK connection URL"),
    ('[[vehicle]]\nport = 5760\n', "unknown field 'port'"),
    ('origin = [1, 2]\n[[vehicle]]\nurl = "tcpout://127.0.0.1:5760"\n', "origin must be"),
    ('[[vehicle]]\nurl = "tcpout://127.0.0.1:5760"\n[[vehicle]]\nurl = "tcpout://127.0.0.1:5760"\n',
     "vehicle 1: url tcpout://127.0.0.1:5760 is vehicle 0's too"),
    ('origin = [1, 2, 3]\n', "no \\[\\[vehicle\\]\\] entries"),
])
def test_bad_fleet_file_names_the_entry(tmp_path, text, match):
    p = tmp_path / "fleet.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        load_fleet_file(p)


# -- missions on point masses ---------------------------------------------------------------------


def test_mission_flies_every_leg_marks_it_and_analyze_reports_each(tmp_path):
    """Three legs, the second with a 2 m/s speed bound: all flown in order, each marked in the
    MCAP, and `gcs analyze` finds per-leg separation, arrival and final error matching the run."""
    mission = tmp_path / "m.toml"
    mission.write_text('vehicles = 4\nstart = "line"\n'
                       '[[leg]]\nformation = "grid"\nhold_s = 1\n'
                       '[[leg]]\nformation = "circle"\nhold_s = 1\nspeed_mps = 2.0\n'
                       '[[leg]]\nformation = "line"\nhold_s = 1\nassign = "hungarian"\n')
    # speedup 8 (point masses: 0 % late, each leg 2.57-3.65 m apart, as at 4 2.61-3.67 m; the
    # test took 13.1 s at 4, 10.0 s at 8, side by side on a loaded machine)
    with lease(4) as first:
        r = _gcs(["mission", "run", str(mission), "--backend", "fake", "--speedup", "8", "--instance", str(first),
                  "--json", "--quiet", "--log", "run.mcap", *FLY], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    s = _summary(r)
    # (no descent before landing: at 4 m they are less than 2 m above LIVE.descend_to_m)
    assert s["ok"] and [leg["name"] for leg in s["legs"]] == ["grid", "circle", "line"]
    assert all(leg["max_final_error_m"] <= 0.5 for leg in s["legs"])
    starts = [leg["t_start_s"] for leg in s["legs"]]
    assert starts == sorted(starts) and all(b["t_start_s"] >= a["t_end_s"] for a, b in zip(s["legs"], s["legs"][1:]))
    a = subprocess.run([*GCS, "analyze", "run.mcap", "--json", "--no-baselines"], capture_output=True, text=True,
                       cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)
    assert a.returncode == 0, a.stderr
    legs = json.loads(a.stdout)["legs"]
    assert [leg["name"] for leg in legs] == ["grid", "circle", "line"]
    for leg, run_leg in zip(legs, s["legs"]):
        assert leg["completed"] and leg["collision_free"]
        assert leg["min_separation_m"] >= s["r_min_m"] and leg["min_separation_ellipsoid_m"] >= s["r_min_m"]
        assert abs(leg["max_final_error_m"] - run_leg["max_final_error_m"]) < 0.25
        # the lowest any vehicle came in the leg: formations at 4 m, the planner's floor at 2 m
        assert leg["floor_z_enu_m"] == pytest.approx(2.0) and 2.0 - 0.5 < leg["min_z_enu_m"] <= 4.5, leg
        assert leg["min_z_vehicle"] in range(4)
    # the speed bound held in its leg, and was not in force in the others (so it was applied)
    from gcs.analysis.analyze import load_run

    run = load_run(tmp_path / "run.mcap")
    speeds = []
    for leg in run.legs:
        vmax = 0.0
        for i in run.vehicle_ids:
            v = run.vel[i]
            w = (v.t_s >= leg["t_start_s"]) & (v.t_s <= leg["t_end_s"])
            if w.any():
                vmax = max(vmax, float(np.linalg.norm(v.v[w][:, :2], axis=1).max()))
        speeds.append(vmax)
    assert speeds[1] <= 2.0 * 1.1, speeds
    assert max(speeds[0], speeds[2]) > 2.5, speeds


def test_vertical_formations_take_off_from_and_land_at_distinct_spots(tmp_path):
    """Slots above each other (columns), at the start and at the end: homes on a ground layout,
    a vertical climb, the DMPC into the start formation; at the end the vehicles slide level to
    distinct landing spots and land there. No two vehicles ever closer than r_min, the first
    pose to the last (one run: both ends of a flight)."""
    col = tmp_path / "col.json"
    col.write_text(json.dumps({"points_enu_m": [[0, 0, 4], [0, 0, 10], [0, 0, 16], [5, 0, 4]]}))
    col2 = tmp_path / "col2.json"
    col2.write_text(json.dumps({"points_enu_m": [[8, 0, 4], [8, 0, 10], [8, 0, 16], [13, 0, 4]]}))
    with lease(4) as first:
        r = _gcs(["transform", "--from", str(col), "--to", str(col2), "-n", "4", "--backend", "fake", "--speedup", "8",
                  "--instance", str(first), "--json", "--quiet", "--log", "run.mcap", "--force"], cwd=tmp_path)  # files: their own heights
    assert r.returncode == 0, r.stderr[-2000:]
    s = _summary(r)
    assert s["ok"] and s["collision_free"]
    assert s["min_separation_m"] >= s["r_min_m"] and s["min_scaled_separation_m"] >= s["r_min_m"]
    assert [leg["name"] for leg in s["legs"]] == [str(col), str(col2), "landing spots", "descent"], s["legs"]
    assert s["max_final_error_m"] <= 0.5  # the last column's, not the return's
    from gcs.analysis.analyze import load_run
    from gcs.runlog.reader import read_log

    homes = np.asarray(read_log(tmp_path / "run.mcap").meta("mission")["homes_enu_m"], float)
    d = np.linalg.norm(homes[:, None, :2] - homes[None, :, :2], axis=2) + np.eye(4) * 1e9
    assert d.min() >= s["r_min_m"]
    run = load_run(tmp_path / "run.mcap")
    last = np.stack([run.pose[i].v[-1] for i in run.vehicle_ids])
    assert np.all(last[:, 2] < 0.5), last
    d = np.linalg.norm(last[:, None, :2] - last[None, :, :2], axis=2) + np.eye(4) * 1e9
    assert d.min() >= s["r_min_m"], d.min()
    # the DMPC brought them down from 4-16 m to 3 m over their homes; LAND only did the rest
    from core.config import ARRIVAL, LIVE

    t_land = next(e["t_s"] for e in run.events if e["message"] == "phase landing")
    at_land = np.array([np.interp(t_land, run.pose[i].t_s, run.pose[i].v[:, 2]) for i in run.vehicle_ids])
    assert np.all(np.abs(at_land - homes[:, 2] - LIVE.descend_to_m) <= ARRIVAL.tol_m), at_land


# -- attach -------------------------------------------------------------------------------------------


#: the attached fleets fly at speedup 10 (three vehicles: 0 % of steps late, 2.92-3.13 m apart in
#: two runs of both tests, as at 8 0.4-0.5 %, 2.82-3.13 m; the two tests 24.7-25.2 s together
#: where at 8 they took 29-30 s; at 12 no faster here and up to 5.7 % late)
def _sim(instance: int, sysid: int, home: str, workdir: Path) -> subprocess.Popen:
    workdir.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen([sys.executable, "-m", "sitl.builtin", "-I", str(instance), "--sysid", str(sysid),
                             "--home", home, "--speedup", "10"], cwd=workdir, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            start_new_session=True)


def _wait_port(port: int, timeout_s: float = 20.0) -> None:
    from sitl.backend import listening_tcp_ports

    deadline = time.monotonic() + timeout_s
    while port not in listening_tcp_ports():
        assert time.monotonic() < deadline, f"port {port} never listened"
        time.sleep(0.05)


def test_attach_to_a_sitl_up_fleet_flies_it_and_leaves_it_running(tmp_path):
    env = {"GCS_SITL_DIR": str(tmp_path / "sitl")}
    with lease(3) as first:
        up = _gcs(["sitl", "up", "-n", "3", "--backend", "builtin", "--speedup", "10", "--first-instance", str(first),
                   "--formation", "line", "--json"], cwd=tmp_path, env=env, timeout=90)
        assert up.returncode == 0, up.stderr
        st = json.loads(up.stdout[up.stdout.index("{"):])
        fleet = st["fleet_file"]
        assert [v.url for v in load_fleet_file(fleet).vehicles] == [
            f"tcpout://127.0.0.1:{serial0_port(first + k)}" for k in range(3)]
        try:
            status = _gcs(["sitl", "status"], cwd=tmp_path, env=env, timeout=60)
            assert f"fleet file: {fleet}" in status.stdout
            r = _gcs(["transform", "--fleet", fleet, "--from", "line", "--to", "circle", "-n", "3", "--speedup", "10",
                      "--instance", str(first), "--json", "--quiet", "--log", "run.mcap", *FLY], cwd=tmp_path, env=env)
            assert r.returncode == 0, r.stderr[-2000:]
            s = _summary(r)
            assert s["ok"] and s["attached"] and s["backend"] == "attached"
            assert [leg["name"] for leg in s["legs"]] == ["line", "circle"]
            # landed, disarmed, and still running: not ours to stop
            after = json.loads(_gcs(["sitl", "status", "--json"], cwd=tmp_path, env=env, timeout=60).stdout)
            assert [v["process"] for v in after["vehicles"]] == ["running"] * 3
            assert [v["armed"] for v in after["vehicles"]] == [False] * 3
            assert all(v["pos_enu_m"][2] < 0.5 for v in after["vehicles"])
        finally:
            _gcs(["sitl", "down"], cwd=tmp_path, env=env, timeout=60)


def test_attach_to_hand_started_simulators_airborne_and_duplicate_sysid(tmp_path):
    """Simulators started by hand, with homes 3 m higher than the fleet origin's: a first run
    leaves them holding in the air, a second takes them over airborne (no take-off) and lands
    them. A duplicate sysid is refused with one line naming both vehicles, nothing armed."""
    HIGH = ("--force", "--altitude", "6")  # the formations 6 m above the origin: 3 m above the homes
    with lease(4) as first:
        homes = [f"-35.363261,{149.165230 + 4e-5 * k:.6f},587,0" for k in range(3)]
        sims = [_sim(first + k, 11 + k, homes[k], tmp_path / f"v{k}") for k in range(3)]
        dup = _sim(first + 3, 12, "-35.363300,149.165230,587,0", tmp_path / "v3")
        try:
            for k in range(4):
                _wait_port(serial0_port(first + k))
            urls = [f"tcpout://127.0.0.1:{serial0_port(first + k)}" for k in range(4)]
            (tmp_path / "dup.toml").write_text("".join(f'[[vehicle]]\nurl = "{u}"\n' for u in urls[1:]))
            r = _gcs(["transform", "--fleet", "dup.toml", "--from", "line", "--to", "circle", "-n", "3",
                      "--speedup", "10", "--instance", str(first), "--quiet", *HIGH], cwd=tmp_path, timeout=120)
            assert r.returncode != 0 and "duplicate sysid 12" in r.stderr and "Traceback" not in r.stderr, r.stderr
            assert r.stderr.strip().count("\n") == 0
            assert not probe_vehicle(3, urls[3]).armed and not probe_vehicle(1, urls[1]).armed
            # the fleet origin 3 m below the homes: a formation 4 m above the origin is 1 m above
            # the homes, refused in one line before anything is armed
            (tmp_path / "fleet.toml").write_text("origin = [-35.363261, 149.165230, 584.0]\n" + "".join(
                f'[[vehicle]]\nurl = "{u}"\n' for u in urls[:3]))
            r = _gcs(["transform", "--fleet", "fleet.toml", "--from", "line", "--to", "circle", "-n", "3",
                      "--instance", str(first), "--quiet", *FLY], cwd=tmp_path, timeout=120)
            err = r.stderr.strip()
            assert r.returncode == 2 and err.count("\n") == 0 and "Traceback" not in err, err
            assert "1.00 m above vehicle 0" in err and "2 m above every vehicle's home" in err, err
            assert not any(probe_vehicle(k, urls[k]).armed for k in range(3))
            # the fleet origin 3 m below the homes: take-off altitudes are above each home
            r = _gcs(["transform", "--fleet", "fleet.toml", "--from", "line", "--to", "circle", "-n", "3",
                      "--speedup", "10", "--instance", str(first), "--no-land", "--json", "--quiet", *HIGH],
                     cwd=tmp_path)
            assert r.returncode == 0, r.stderr[-2000:]
            s = _summary(r)
            assert s["ok"] and s["end"] == "hold"
            # ... and the planner's floor is 2 m above the homes (the ground), not above the origin
            from gcs.runlog.reader import read_log

            floor = read_log(Path(s["log"]) if Path(s["log"]).is_absolute() else tmp_path / s["log"]).meta(
                "config")["dmpc"]["workspace_min_enu_m"][2]
            assert floor == pytest.approx(3.0 + 2.0, abs=0.05), floor
            held = [probe_vehicle(k, urls[k]) for k in range(3)]
            # the line's slots are 6 m above the origin, 3 m above these homes
            assert all(p.armed and abs(p.rel_alt_m - 3.0) < 0.6 for p in held), [(p.armed, p.rel_alt_m) for p in held]
            r = _gcs(["transform", "--fleet", "fleet.toml", "--from", "circle", "--to", "line", "-n", "3",
                      "--speedup", "10", "--instance", str(first), "--json", "--quiet", *HIGH], cwd=tmp_path)
            assert r.returncode == 0, r.stderr[-2000:]
            s2 = _summary(r)
            assert s2["ok"] and "3 already airborne" in s2["takeoff"], s2["takeoff"]
            landed = [probe_vehicle(k, urls[k]) for k in range(3)]
            assert not any(p.armed for p in landed) and all(abs(p.rel_alt_m) < 0.5 for p in landed)
            assert all(p.poll() is None for p in sims), "the vehicles are not ours to stop"
        finally:
            for p in [*sims, dup]:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
                p.wait(timeout=10)


def test_transform_refuses_a_formation_it_cannot_fly_before_anything_starts(tmp_path):
    r = _gcs(["transform", "--from", "paper-N", "--to", "paper-A", "--k-tight", "1", "--backend", "builtin", "--force"],
             cwd=tmp_path, timeout=60)
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip()
    assert err.count("\n") == 0 and "paper-N" in err and "smallest --k-tight that flies is 1.85" in err, err
    assert not (tmp_path / "logs").exists()


# -- agent processes carrying several agents ------------------------------------------------------


def _children(pid: int) -> list[tuple[int, str]]:
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
            if ppid == pid:
                out.append((int(d.name), (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()))
        except (OSError, ValueError):
            continue
    return out


def test_a_crashed_agent_process_loses_every_vehicle_it_carried_and_only_those(tmp_path):
    """Four agents in two processes: SIGKILL of the one carrying vehicles 0 and 1 mid-transform
    reports both lost (and no other), the other two keep flying and arrive, exit code 3."""
    with lease(4) as first:
        proc = subprocess.Popen([*GCS, "transform", "--from", "line", "--to", "circle", "-n", "4", "--backend", "fake",
                                 "--speedup", "4", "--instance", str(first), "--agents-per-process", "2", "--json",
                                 "--quiet", "--log", "run.mcap", *FLY], cwd=tmp_path, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        try:
            hosts = []
            for line in proc.stderr:
                if "phase transform" in line:
                    hosts = [(pid, cmd) for pid, cmd in _children(proc.pid) if "gcs.live.agent" in cmd]
                    break
            assert len(hosts) == 2, hosts
            victim = next(pid for pid, cmd in hosts if "--vehicles 0,1" in cmd)
            # 2 s of mission time into the transform (at speedup 4; the legs's ~5.4 s): mid-flight
            time.sleep(0.5)
            os.kill(victim, signal.SIGKILL)
            out, _ = proc.communicate(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
    s = json.loads(out[out.index("{"):])
    assert proc.returncode == 3, s.get("error")
    assert sorted(v["vehicle"] for v in s["lost_vehicles"]) == [0, 1], s["lost_vehicles"]
    assert all("agent process exited" in v["reason"] or "control channel closed" in v["reason"]
               for v in s["lost_vehicles"]), s["lost_vehicles"]
    assert set(s["final_error_m"]) == {"2", "3"} and max(s["final_error_m"].values()) <= 0.5, s["final_error_m"]
    assert s["cpu_s"]["agent_processes"] == 2
