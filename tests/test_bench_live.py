"""`gcs bench live`: rows from a real run summary, the bench loop, the CLI on the fake backend.

The runs fly the fake backend (point masses inside the agents) on UDP ports from SITL instance
``$GCS_TEST_INSTANCE`` (default 70) + 50, so that they do not clash with other suites' runs.
No figure here is a timed assertion: a row must say what its summary says.
"""

from __future__ import annotations

import copy
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from core.errors import ConfigError
from gcs.bench import live as bench
from gcs.bench.live import LiveBenchConfig, failed_row, notes, parse_sizes, render_table, row_from_summary, table_cells

ROOT = Path(__file__).resolve().parent.parent
INSTANCE = int(os.environ.get("GCS_TEST_INSTANCE", "70")) + 50
GCS = [sys.executable, "-m", "gcs"]


def _gcs(args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([*GCS, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


@pytest.fixture(scope="module")
def bench_cli(tmp_path_factory):
    """`gcs bench live -n 2,3` on the fake backend, line → circle at speedup 8: (its completed
    process, its log folder). Its 3-vehicle run is the summary below: one flight for both (the
    module flew a run of its own for the summary before, ~6 s more)."""
    log_dir = tmp_path_factory.mktemp("bench-live")
    r = _gcs(["bench", "live", "-n", "2,3", "--from", "line", "--to", "circle", "--backend", "fake", "--speedup", "8",
              "--instance", str(INSTANCE), "--log-dir", str(log_dir)])
    return r, log_dir


@pytest.fixture(scope="module")
def summary(bench_cli):
    """The summary of a real 3-vehicle line → circle transform on the fake backend, as its log
    keeps it (the summary the run returned, through its JSON copy)."""
    from gcs.runlog.reader import read_log

    r, log_dir = bench_cli
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    s = read_log(log_dir / "live-n3.mcap").meta("summary")
    assert s["exit_code"] == 0, s.get("error")
    return s


# -- the row of a summary (pure) ------------------------------------------------------------------


def test_row_says_what_the_summary_says(summary):
    s = summary
    r = row_from_summary(s)
    cpu, n, dur = s["cpu_s"], s["n"], s["duration_wall_s"]
    assert (r.n, r.backend, r.speedup, r.ok, r.exit_code, r.completed) == (3, "fake", 8.0, True, 0, True)
    assert r.status == "PASS" and r.error is None and r.arrived and r.transform_s == s["transform_s"]
    # prediction datagrams of the fleet over the run's wall duration
    assert r.datagrams_sent_per_s == pytest.approx(s["udp"]["datagrams_sent"] / dur)
    # three vehicles a few metres apart: each prediction went to both others, every step
    assert s["udp"]["datagrams_sent"] == 2 * s["udp"]["sent"] and s["udp"]["far_skipped"] == 0
    assert r.datagrams_received_per_s == pytest.approx(s["udp"]["received"] / dur)
    assert r.datagrams_sent_per_s > 0
    # CPU per vehicle: a part's seconds / N / the window's wall seconds × 100, the summary's own %
    wall = cpu["wall_s"]
    assert r.agent_cpu_pct == pytest.approx(100 * cpu["agents_s"] / n / wall)
    assert r.agent_cpu_pct == pytest.approx(cpu["agent_mean_pct_of_core"])  # one agent per vehicle
    assert r.simulator_cpu_pct == pytest.approx(100 * cpu["simulators_s"] / n / wall) == 0.0  # fake: none
    assert r.orchestrator_cpu_pct == pytest.approx(cpu["orchestrator_pct_of_core"] / n)
    assert r.total_cpu_pct == pytest.approx(r.agent_cpu_pct + r.simulator_cpu_pct + r.orchestrator_cpu_pct)
    # the orchestrator's process also ran what came before the run: the bench subtracts it
    before = 0.5 * cpu["orchestrator_s"]
    r2 = row_from_summary(s, orchestrator_cpu_before_s=before)
    assert r2.orchestrator_cpu_pct == pytest.approx(100 * (cpu["orchestrator_s"] - before) / n / wall)
    assert r2.agent_cpu_pct == r.agent_cpu_pct
    for key in ("solve_ms_p50", "solve_ms_p99", "lateness_ms_p99", "late_pct", "min_separation_m",
                "min_scaled_separation_m", "collision_free", "max_final_error_m", "final_tol_m", "report_lag_ms_p99",
                "log"):
        assert getattr(r, key) == s[key], key
    assert r.verdict == "collision-free" and r.lost_vehicles == () and r.record_tail_missing_s is None
    cap = s["capacity"]
    assert (r.capacity_demand_cores, r.capacity_usable_cores, r.capacity_fits, r.capacity_max_n) == (
        cap["demand_cores"], cap["usable_cores"], cap["fits"], cap["max_n"])
    cells = dict(zip(bench.COLUMNS, table_cells(r)))
    assert cells["n"] == "3" and cells["result"] == "PASS" and cells["separ-\nation"] == "ok"


def test_row_of_a_run_that_did_not_pass(summary):
    s = copy.deepcopy(summary)
    s.update(ok=False, completed=False, exit_code=3, error="timed out after 150 s waiting for every vehicle",
             collision_free=False, transform_s=None, record_tail_missing_s={"2": 7.5, "0": 3.0},
             lost_vehicles=[{"vehicle": 1, "reason": "agent silent"}])
    s["separation"] = dict(s["separation"], judged=True, failed_metrics=["euclidean"])
    del s["cpu_s"]["wall_s"]  # a summary from before cpu_s had it: the run's duration
    r = row_from_summary(s)
    assert not r.ok and r.status == "FAIL" and r.exit_code == 3 and not r.arrived
    assert r.verdict == "too close (euclidean)" and r.lost_vehicles == (1,)
    assert r.record_tail_missing_s == 7.5 and r.record_tail_vehicles == (0, 2)
    assert r.agent_cpu_pct == pytest.approx(100 * s["cpu_s"]["agents_s"] / 3 / s["duration_wall_s"])
    cells = dict(zip(bench.COLUMNS, table_cells(r)))
    assert cells["result"] == "FAIL (exit 3)" and cells["separ-\nation"] == "TOO CLOSE"
    assert cells["record\ntail s"] == "7.5 (2 veh)" and cells["lost"] == "1"
    result = bench.LiveBenchResult(LiveBenchConfig(sizes=(3,)), (r,), "logs/x")
    assert result.exit_code == 1
    text = "\n".join(notes(result))
    assert "n=3: exit 3: timed out" in text and "lost vehicles 1" in text and "record incomplete" in text


def test_rows_of_runs_never_flown_render():
    cfg = LiveBenchConfig(sizes=(13, 100))
    r = failed_row(100, cfg, 2, "UDP port 16000 for vehicle 0's predictions is already in use")
    assert not r.ok and r.verdict == "not flown" and r.total_cpu_pct is None
    assert set(table_cells(r)[2:]) <= {"-", "no"}
    result = bench.LiveBenchResult(cfg, (r,), "logs/x", interrupted=130)
    assert result.exit_code == 130 and render_table(result).row_count == 1
    assert any("1 of 2 sizes begun" in line for line in notes(result))


@pytest.mark.parametrize("text", ["0", "abc", "", "13,", "13,-1", "2.5"])
def test_bad_sizes_are_one_config_error(text):
    with pytest.raises(ConfigError):
        parse_sizes(text)


def test_sizes_parse():
    assert parse_sizes("13, 25,50,100") == (13, 25, 50, 100)


# -- the loop (library, on stand-ins for the run) -----------------------------------------------


def _stub(monkeypatch, summary, outcomes):
    """Preflight and run_transform replaced: each run returns or raises the next of ``outcomes``."""
    import gcs.live.orchestrator as orch

    cap = SimpleNamespace(demand_cores=0.5, usable_cores=1.5, fits=True, max_n=7)
    monkeypatch.setattr(orch, "preflight", lambda cfg: SimpleNamespace(backend=object(), specs=[], n=cfg.n,
                                                                       capacity=cap))
    seen = []

    async def run_transform(cfg, progress=None, echo=None):
        seen.append(cfg)
        out = outcomes.pop(0)
        if isinstance(out, BaseException):
            raise out
        return dict(copy.deepcopy(summary), **out, n=cfg.n)

    monkeypatch.setattr(orch, "run_transform", run_transform)
    return seen


def test_every_size_is_flown_forced_and_in_order(monkeypatch, summary, tmp_path):
    seen = _stub(monkeypatch, summary, [{}, {"ok": False, "exit_code": 1, "error": "timed out"}])
    cfg = LiveBenchConfig(sizes=(3, 5), start="line", goal="circle", backend="fake", first_instance=INSTANCE,
                          transform_timeout_s=40.0, log_dir=str(tmp_path))
    res = bench.run_live_bench(cfg)
    assert [r.n for r in res.rows] == [3, 5] and [r.ok for r in res.rows] == [True, False]
    assert res.exit_code == 1 and res.interrupted is None
    assert all(c.force and c.transform_timeout_s == 40.0 and c.first_instance == INSTANCE for c in seen)
    assert [Path(c.log_path).name for c in seen] == ["live-n3.mcap", "live-n5.mcap"]


def test_a_signal_stops_the_bench_with_what_it_has(monkeypatch, summary, tmp_path):
    cfg = LiveBenchConfig(sizes=(3, 4, 5), backend="fake", first_instance=INSTANCE, log_dir=str(tmp_path))
    _stub(monkeypatch, summary, [{}, {"ok": False, "exit_code": 130, "error": "interrupted by SIGINT"}])
    res = bench.run_live_bench(cfg)  # the run's own handler caught it: its summary, then stop
    assert [r.n for r in res.rows] == [3, 4] and res.exit_code == 130
    _stub(monkeypatch, summary, [KeyboardInterrupt()])  # between runs: no summary, still a row
    res = bench.run_live_bench(cfg)
    assert len(res.rows) == 1 and res.rows[0].exit_code == 130 and res.rows[0].capacity_fits is True
    assert res.exit_code == 130


# -- the CLI ----------------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_cli_fake_backend_prints_two_rows(bench_cli):
    r, log_dir = bench_cli
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    rows = [line for line in r.stdout.splitlines() if re.match(r"^\s*[23]\s+PASS\b", line)]
    assert len(rows) == 2, r.stdout
    assert (log_dir / "live-n2.mcap").is_file() and (log_dir / "live-n3.mcap").is_file()
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("args", [["-n", "0"], ["-n", "abc"], ["-n", "3", "--to", "no-such-formation"]])
def test_cli_bad_input_is_one_line(args, tmp_path):
    r = _gcs(["bench", "live", *args, "--backend", "fake", "--log-dir", str(tmp_path / "never")], timeout=60)
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "never").exists()
