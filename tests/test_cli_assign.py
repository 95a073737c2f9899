"""``gcs assign`` and ``gcs bench assign`` through Typer's CliRunner."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from core.assign import assign
from gcs.catalog import resolve_formation
from gcs.cli.main import app

runner = CliRunner()

JSON_KEYS = {"method", "assignment", "d_sum_m", "t_max_s", "crossings", "cost", "min_sync_sep_m", "weights",
             "solve_ms", "startup_ms"}


def _one_line_error(result) -> str:
    assert result.exit_code == 2, (result.stdout, result.stderr)
    assert "Traceback" not in result.stdout + result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error:")
    return lines[0]


@pytest.mark.parametrize("method", ["improved-ga", "paper-ga", "ga", "hungarian", "capt", "bottleneck"])
def test_assign_json_m_to_a(method):
    result = runner.invoke(app, ["assign", "--from", "M", "--to", "A", "--method", method, "--seed", "3", "--json"])
    assert result.exit_code == 0, result.stderr
    data = json.loads(result.stdout)
    assert JSON_KEYS <= set(data)
    assert data["method"] == method
    assert sorted(data["assignment"]) == list(range(13))
    assert data["weights"] == {"a1": 1.0, "a2": 1.0, "a3": 1.0}
    # Same figures as the library on the same formations.
    m, a = resolve_formation("M"), resolve_formation("A")
    lib = assign(m.points_enu_m, a.points_enu_m, method, seed=3)
    assert data["assignment"] == list(lib.assignment)
    assert data["cost"] == pytest.approx(lib.cost)
    assert data["d_sum_m"] == pytest.approx(lib.d_sum_m)


def test_assign_json_improved_not_worse_than_hungarian_on_paper_sets():
    out = {}
    for method in ("improved-ga", "hungarian"):
        r = runner.invoke(app, ["assign", "--from", "M", "--to", "A", "-m", method, "--json"])
        out[method] = json.loads(r.stdout)["cost"]
    assert out["improved-ga"] <= out["hungarian"]


def test_assign_table_output_and_count_option():
    result = runner.invoke(app, ["assign", "--from", "H", "--to", "circle", "-n", "8", "-m", "hungarian"])
    assert result.exit_code == 0, result.stderr
    assert "d_sum" in result.stdout and "min sync separation" in result.stdout
    assert "8 vehicles" in result.stdout


def test_assign_options_reach_the_cost():
    r = runner.invoke(app, ["assign", "--from", "M", "--to", "A", "-m", "hungarian", "--json",
                            "--a1", "2", "--a2", "0", "--a3", "0", "--speed", "10"])
    data = json.loads(r.stdout)
    assert data["weights"] == {"a1": 2.0, "a2": 0.0, "a3": 0.0}
    assert data["cost"] == pytest.approx(2.0)
    assert data["speed_mps"] == 10.0


def test_assign_from_a_file(tmp_path):
    pts = resolve_formation("A").points_enu_m + np.array([5.0, 0.0, 0.0])
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"points_enu_m": pts.tolist()}))
    r = runner.invoke(app, ["assign", "--from", "M", "--to", str(path), "--json", "-m", "capt"])
    assert r.exit_code == 0, r.stderr
    assert sorted(json.loads(r.stdout)["assignment"]) == list(range(13))


def test_unknown_formation_lists_known_names():
    line = _one_line_error(runner.invoke(app, ["assign", "--from", "M", "--to", "NOPE"]))
    assert "NOPE" in line and "paper-N" in line and "circle" in line


def test_unknown_method_exits_2():
    line = _one_line_error(runner.invoke(app, ["assign", "--from", "M", "--to", "A", "--method", "annealing"]))
    assert "annealing" in line and "improved-ga" in line


def test_count_mismatch_exits_2(tmp_path):
    path = tmp_path / "ten.json"
    path.write_text(json.dumps({"points_enu_m": [[4.0 * i, 0.0, 20.0] for i in range(10)]}))
    line = _one_line_error(runner.invoke(app, ["assign", "--from", "M", "--to", str(path)]))
    assert "13" in line and "10" in line and "mismatch" in line


def test_bad_ga_option_exits_2():
    line = _one_line_error(runner.invoke(app, ["assign", "--from", "M", "--to", "A", "--population", "2"]))
    assert "population" in line
    line = _one_line_error(runner.invoke(app, ["assign", "--from", "M", "--to", "A", "--eps", "-1"]))
    assert "eps" in line


def test_bench_assign_small_run_writes_outputs(tmp_path):
    out = tmp_path / "bench"
    r = runner.invoke(app, ["bench", "assign", "--sizes", "5,6", "--seeds", "1", "--random", "1",
                            "--optimality-sizes", "4", "--optimality-instances", "1",
                            "--optimality-seeds", "2", "--out", str(out)])
    assert r.exit_code == 0, r.stderr
    for name in ("runs.csv", "summary.csv", "optimality.csv", "fig7.png"):
        assert (out / name).stat().st_size > 0
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    # 2 sizes x (2 letter + 1 random) instances x (3 exact + 3 GA methods x 1 seed)
    assert len(rows) == 2 * 3 * 6
    assert {r["method"] for r in rows} == {"improved-ga", "paper-ga", "ga", "hungarian", "capt", "bottleneck"}
    # Both variants in the optimality check, on the same instance and seeds.
    with (out / "optimality.csv").open() as f:
        opt = list(csv.DictReader(f))
    assert sorted((o["method"], o["seed"]) for o in opt) == [
        ("improved-ga", "0"), ("improved-ga", "1"), ("paper-ga", "0"), ("paper-ga", "1")]
    # Paired comparison of each variant with each baseline: wins + ties + losses = runs.
    with (out / "compare.csv").open() as f:
        comp = list(csv.DictReader(f))
    assert {(c["method"], c["baseline"]) for c in comp} == {
        (v, b) for v in ("paper-ga", "improved-ga") for b in ("hungarian", "capt", "bottleneck", "ga")}
    for c in comp:
        assert int(c["wins"]) + int(c["ties"]) + int(c["losses"]) == int(c["runs"]) > 0
    # The seeded <= baseline property is labelled as holding by construction, never as a PASS.
    line = next(ln for ln in r.stdout.splitlines() if "seeded with their answers" in ln)
    assert "BY CONSTRUCTION" in line or "FAIL" in line
    assert "PASS" not in line
    assert "paper-ga reaches the brute-force optimum" in r.stdout
    assert "paper-ga composite cost vs the ordinary GA" in r.stdout
    assert "23 %" in r.stdout


@pytest.mark.parametrize("args", [["--sizes", "a,b"], ["--sizes", "1"], ["--optimality-sizes", "12"], ["--seeds", "0"]])
def test_bench_assign_bad_options_exit_2(args, tmp_path):
    _one_line_error(runner.invoke(app, ["bench", "assign", *args, "--out", str(tmp_path)]))
