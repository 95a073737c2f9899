"""``paper-ga`` (the improved GA exactly as published) and honest solve timing (issue 9)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_assign import _instance

import core.assign
import core.assign_ga
from core.assign import (
    EXACT_METHODS,
    GaConfig,
    assign,
    bottleneck,
    brute_force_optimum,
    capt,
    cost_model,
    hungarian,
    load_solvers,
)
from core.assign_ga import run_ga

REPO = Path(__file__).resolve().parents[1]


def _baseline_answers(start: np.ndarray, goal: np.ndarray) -> list[tuple[int, ...]]:
    dist = np.linalg.norm(start[:, None] - goal[None], axis=-1)
    return [tuple(int(x) for x in f(dist)) for f in (hungarian, capt, bottleneck)]


def test_paper_ga_finds_the_brute_force_optimum_small_n():
    # 12 instances (n = 5, 6, 7; planar and 3-D) x 2 seeds. Measured: paper-ga 24/24, while on
    # the same runs the ordinary GA reaches 17/24 and Hungarian 20/24, so the bound below does
    # separate a GA that searches the composite cost from one that does not.
    hits = runs = 0
    for n in (5, 6, 7):
        for inst in range(4):
            start, goal = _instance(n, 7000 + 10 * n + inst, planar=inst % 2 == 0)
            _, best = brute_force_optimum(start, goal)
            for seed in range(2):
                runs += 1
                hits += assign(start, goal, "paper-ga", seed=seed).cost <= best + 1e-9
    assert runs == 24
    assert hits >= 21, f"paper-ga optimal on {hits}/{runs}"


def test_paper_ga_ignores_the_seed_and_descent_flags(monkeypatch):
    calls = []
    real_run_ga = core.assign.run_ga

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real_run_ga(*args, **kwargs)

    def no_descent(*args, **kwargs):
        raise AssertionError("paper-ga must not run the swap descent")

    monkeypatch.setattr(core.assign, "run_ga", spy)
    monkeypatch.setattr(core.assign, "swap_descent", no_descent)
    start, goal = _instance(9, 4, planar=True)
    cfg = GaConfig(seed_with_baselines=True, local_search=True, generations=30)
    assign(start, goal, "paper-ga", cfg, seed=1)
    assert len(calls) == 1
    assert not calls[0]["seeds"] and calls[0]["polish"] is None and calls[0]["improved"]


def _initial_population(monkeypatch, start, goal, method, cfg) -> np.ndarray:
    """The initial population run_ga builds: the array of its first random_population call,
    which run_ga overwrites in place with any seeds."""
    captured = []
    real = core.assign_ga.random_population

    def capture(rng, size, n):
        pop = real(rng, size, n)
        if not captured:
            captured.append(pop)
        return pop

    monkeypatch.setattr(core.assign_ga, "random_population", capture)
    assign(start, goal, method, cfg, seed=0)
    return captured[0]


def test_paper_ga_population_holds_no_baseline_answer(monkeypatch):
    # n = 12: a random permutation equals a given one with probability 1/12! (~2e-9).
    start, goal = _instance(12, 8, planar=True)
    answers = set(_baseline_answers(start, goal))
    cfg = GaConfig(generations=5)
    pop = _initial_population(monkeypatch, start, goal, "paper-ga", cfg)
    assert answers.isdisjoint(tuple(int(x) for x in row) for row in pop)
    # The same capture does see the seeds when they are on (so the check above can fail).
    pop = _initial_population(monkeypatch, start, goal, "improved-ga", cfg)
    assert answers <= {tuple(int(x) for x in row) for row in pop}


def test_paper_ga_answer_is_the_unseeded_runs_best_not_a_baseline():
    # One generation at n = 30 is far from converged: with no seeds and no guard against them,
    # paper-ga is costlier than every exact baseline, while ours is not (by construction).
    start, goal = _instance(30, 3, planar=True)
    cfg = GaConfig(generations=1)
    paper = assign(start, goal, "paper-ga", cfg, seed=0)
    ours = assign(start, goal, "improved-ga", cfg, seed=0)
    exact = {m: assign(start, goal, m).cost for m in EXACT_METHODS}
    assert paper.cost > max(exact.values()), (paper.cost, exact)
    assert ours.cost <= min(exact.values()) + 1e-12
    assert paper.assignment not in _baseline_answers(start, goal)
    # ... and it is exactly the best of a plain run_ga with the same seed.
    plain = dataclasses.replace(cfg, seed_with_baselines=False, local_search=False)
    run = run_ga(cost_model(start, goal), plain, np.random.default_rng(0), improved=True)
    assert paper.assignment == tuple(int(x) for x in run.best)


def test_load_solvers_is_free_once_loaded():
    load_solvers()
    assert load_solvers() == 0.0
    start, goal = _instance(6, 1)
    assert assign(start, goal, "hungarian").startup_ms == 0.0


#: Run in a fresh interpreter (scipy not yet imported): replace core.assign's clock by one that
#: records, for every read from assign(), whether the solver modules were already imported.
_CLOCK_PROBE = r"""
import json, sys, time
import core.assign as a
cold = not any(m in sys.modules for m in a.SOLVER_MODULES)
reads = []
class Clock:
    @staticmethod
    def perf_counter():
        caller = sys._getframe(1).f_code.co_name
        if caller == "assign":
            reads.append(all(m in sys.modules for m in a.SOLVER_MODULES))
        return time.perf_counter()
a.time = Clock
if sys.argv[1] == "cli":
    from gcs.cli.main import app
    app(["assign", "--from", "M", "--to", "A", "-m", sys.argv[2], "--json"], standalone_mode=False)
else:
    from gcs.catalog import resolve_formation
    r = a.assign(resolve_formation("M").points_enu_m, resolve_formation("A").points_enu_m, sys.argv[2])
    print(json.dumps(r.to_dict()))
print(json.dumps({"cold": cold, "reads": reads}), file=sys.stderr)
"""


@pytest.mark.parametrize("entry", ["library", "cli"])
@pytest.mark.parametrize("method", ["hungarian", "improved-ga"])
def test_solve_clock_starts_after_the_solver_imports(entry, method):
    proc = subprocess.run(
        [sys.executable, "-c", _CLOCK_PROBE, entry, method],
        cwd=REPO, capture_output=True, text=True, timeout=120, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    probe = json.loads(proc.stderr.strip().splitlines()[-1])
    result = json.loads(proc.stdout)
    # core.assign keeps scipy out of its import (every gcs command imports it) ...
    assert probe["cold"]
    # ... and imports it before assign() reads its clock, reporting that apart as startup_ms.
    assert probe["reads"] and all(probe["reads"]), probe
    assert result["startup_ms"] > 0.0
    assert result["method"] == method
