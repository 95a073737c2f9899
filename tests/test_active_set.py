"""core.active_set: the optimum on a guessed active set, certified by its KKT conditions,
against PIQP on the same QPs; and the DMPC planner's hot start against PIQP every step."""

from __future__ import annotations

import dataclasses

import numpy as np
import piqp
import pytest

from core.active_set import solve_on_active_set
from core.dmpc import DmpcConfig, DmpcPlanner
from core.offline import simulate
from core.scenarios import get_scenario
from gcs.catalog import library

INF = 1e30


def _random_qp(rng: np.random.Generator, n: int = 12, m: int = 20):
    a = rng.normal(size=(n, n))
    p = a @ a.T + 0.5 * np.eye(n)
    c = rng.normal(size=n) * 5.0
    g = rng.normal(size=(m, n))
    h_l = np.where(rng.random(m) < 0.5, -INF, -rng.random(m) * 2.0)
    h_u = rng.random(m) * 2.0
    x_l = -np.full(n, 1.0)
    x_u = np.where(rng.random(n) < 0.3, INF, 1.0)
    return p, c, g, h_l, h_u, x_l, x_u


def _piqp(p, c, g, h_l, h_u, x_l, x_u):
    s = piqp.DenseSolver()
    s.settings.verbose = False
    s.setup(np.asfortranarray(p), c, None, None, np.asfortranarray(g), h_l, h_u, x_l, x_u)
    assert s.solve() == piqp.PIQP_SOLVED
    r = s.result
    tol = 1e-7
    return (np.array(r.x), np.concatenate([np.asarray(r.z_l) > tol, np.asarray(r.z_bl) > tol]),
            np.concatenate([np.asarray(r.z_u) > tol, np.asarray(r.z_bu) > tol]))


def _args(p, c, g, h_l, h_u, x_l, x_u):
    return (np.linalg.inv(p), c, np.vstack([g, np.eye(c.size)]), np.concatenate([h_l, x_l]),
            np.concatenate([h_u, x_u]))


def test_piqps_own_active_set_gives_piqps_optimum_and_a_feasible_point():
    rng = np.random.default_rng(3)
    certified = 0
    for _ in range(60):
        qp = _random_qp(rng)
        x_ref, lo_set, hi_set = _piqp(*qp)
        p_inv, c, rows, lo, hi = _args(*qp)
        sol = solve_on_active_set(p_inv, c, rows, lo, hi, lo_set, hi_set, max_fixups=0)
        if sol is None:
            continue  # a weakly active row PIQP's multipliers leave out: not certified, no harm
        certified += 1
        assert np.abs(sol.x - x_ref).max() < 1e-5
        cx = rows @ sol.x
        assert (cx >= lo - 1e-7).all() and (cx <= hi + 1e-7).all()
        p = qp[0]
        # the certified point is at least as good as PIQP's (which stops at its tolerance)
        assert 0.5 * sol.x @ p @ sol.x + c @ sol.x <= 0.5 * x_ref @ p @ x_ref + c @ x_ref + 1e-7
    assert certified >= 45


def test_a_guess_one_row_short_is_refused_then_fixed_up_to_the_same_optimum():
    rng = np.random.default_rng(11)
    refused = fixed = 0
    for _ in range(40):
        qp = _random_qp(rng)
        x_ref, lo_set, hi_set = _piqp(*qp)
        p_inv, c, rows, lo, hi = _args(*qp)
        if solve_on_active_set(p_inv, c, rows, lo, hi, lo_set, hi_set, max_fixups=0) is None:
            continue
        act = np.flatnonzero(lo_set | hi_set)
        if act.size == 0:
            continue
        short_lo, short_hi = lo_set.copy(), hi_set.copy()
        short_lo[act[0]] = short_hi[act[0]] = False  # the previous step's set, one row short
        # without that row its bound is crossed (or its multiplier was ~0): never a wrong optimum
        sol0 = solve_on_active_set(p_inv, c, rows, lo, hi, short_lo, short_hi, max_fixups=0)
        if sol0 is not None:
            assert np.abs(sol0.x - x_ref).max() < 1e-5
            continue
        refused += 1
        sol = solve_on_active_set(p_inv, c, rows, lo, hi, short_lo, short_hi, max_fixups=3)
        if sol is not None:
            fixed += 1
            assert sol.fixups >= 1 and np.abs(sol.x - x_ref).max() < 1e-5
    assert refused >= 20 and fixed >= refused // 2, (refused, fixed)


def test_dependent_active_rows_are_refused_not_solved():
    p = np.eye(2)
    c = np.array([-4.0, -4.0])
    g = np.array([[1.0, 0.0], [1.0, 0.0]])  # the same row twice: x0 <= 1 both times
    rows = np.vstack([g, np.eye(2)])
    lo = np.array([-INF, -INF, -INF, -INF])
    hi = np.array([1.0, 1.0, INF, INF])
    both = np.array([False, False, False, False]), np.array([True, True, False, False])
    assert solve_on_active_set(np.linalg.inv(p), c, rows, lo, hi, *both, max_fixups=0) is None
    one = np.array([False, False, False, False]), np.array([True, False, False, False])
    sol = solve_on_active_set(np.linalg.inv(p), c, rows, lo, hi, *one, max_fixups=0)
    assert sol is not None and np.allclose(sol.x, [1.0, 4.0])


@pytest.mark.parametrize("name", ["swap4", "m-to-a"])
def test_the_planners_hot_start_flies_piqps_plans(name):
    sc = get_scenario(name, library=library(), k_tight=10.0)
    base = DmpcConfig()
    on = simulate(sc, base)
    off = simulate(sc, dataclasses.replace(base, hot_start=False))
    assert (off.iterations > 0).all()
    hot = float(np.mean(on.iterations == 0))
    assert hot > 0.5, hot  # most steps solved on the last step's active set
    # the same fleet, to PIQP's tolerance: positions within 0.1 mm over the whole flight
    assert on.pos_enu_m.shape == off.pos_enu_m.shape
    assert np.abs(on.pos_enu_m - off.pos_enu_m).max() < 1e-4
    assert on.all_arrived and off.all_arrived
    assert abs(on.separation.min_scaled_m - off.separation.min_scaled_m) < 1e-4


def test_hot_start_counts_and_needs_piqp_first():
    cfg = DmpcConfig()
    pl = DmpcPlanner(0, cfg)
    goal = np.array([20.0, 0.0, 10.0])
    pos, vel = np.array([0.0, 0.0, 10.0]), np.zeros(3)
    first = pl.step(0.0, pos, vel, goal)
    assert first.iterations > 0 and first.solver_status != "hot-start"  # no guess yet: PIQP
    statuses = [pl.step(cfg.h_s * (k + 1), pos, vel, goal).solver_status for k in range(5)]
    assert "hot-start" in statuses and pl.hot_starts == statuses.count("hot-start")
