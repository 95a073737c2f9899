"""Target assignment (paper §2): operators one by one, the segment test, baselines, optimality."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from core.assign import (
    METHODS,
    AssignmentResult,
    GaConfig,
    assign,
    bottleneck,
    brute_force_optimum,
    capt,
    cost_model,
    hungarian,
)
from core.assign_cost import min_sync_separation_m, segments_cross
from core.assign_ga import (
    adaptive_probability,
    duplicate_mask,
    pmx_crossover,
    rabin_karp_hash,
    random_population,
    reversal_mutation,
    roulette_select,
    run_ga,
    swap_descent,
    two_cuts,
)
from core.config import LIMITS, SAFETY
from core.errors import ConfigError, InputError


def _instance(n: int, seed: int, planar: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Random starts at z = 10 and targets at z in [30, 40] (or z = 10 when planar)."""
    rng = np.random.default_rng(seed)
    side = 6.0 * np.sqrt(n)
    start = np.column_stack([rng.uniform(0, side, (n, 2)), np.full(n, 10.0)])
    z = np.full(n, 10.0) if planar else rng.uniform(30, 40, n)
    goal = np.column_stack([rng.uniform(0, side, (n, 2)), z])
    return start, goal


def _is_perm(row: np.ndarray) -> bool:
    return sorted(row.tolist()) == list(range(len(row)))


# ---------------------------------------------------------------- segment test, eqs. (4)-(9)


def _seg(a, b, c, d, eps=1.5):
    return bool(segments_cross(np.array(a, float), np.array(b, float), np.array(c, float), np.array(d, float), eps))


def test_segments_crossing_x_in_a_plane():
    assert _seg((0, 0, 0), (4, 4, 0), (0, 4, 0), (4, 0, 0))


def test_segments_whose_lines_meet_outside_the_segments_do_not_cross():
    # Lines meet at (5, 5, 0), beyond both segments (t > 1).
    assert not _seg((0, 0, 0), (2, 2, 0), (10, 0, 0), (8, 2, 0), eps=0.5)


def test_parallel_segments_never_cross_even_when_close():
    # a^T a singular: the paper declares parallel trajectories non-intersecting.
    assert not _seg((0, 0, 0), (5, 0, 0), (0, 0.5, 0), (5, 0.5, 0))
    assert not _seg((0, 0, 0), (5, 0, 0), (1, 0, 0), (6, 0, 0))  # collinear, overlapping


def test_skew_segments_in_3d_cross_only_within_eps():
    # AB along x at z = 0, CD along y at height h: closest points 1 apart in z only.
    assert _seg((0, 0, 0), (4, 0, 0), (2, -2, 1.0), (2, 2, 1.0), eps=1.5)
    assert not _seg((0, 0, 0), (4, 0, 0), (2, -2, 2.0), (2, 2, 2.0), eps=1.5)


def test_touching_at_an_endpoint_counts_as_a_crossing():
    # t1 = 1 and t2 = 0 lie in the closed interval [0, 1] of eq. (5).
    assert _seg((0, 0, 0), (1, 0, 0), (1, 0, 0), (1, 1, 0), eps=1e-6)
    # ... but a gap larger than eps does not.
    assert not _seg((0, 0, 0), (1, 0, 0), (1.5, 0, 0), (1.5, 1, 0), eps=0.1)


def test_zero_length_segment_never_crosses():
    assert not _seg((1, 0, 0), (1, 0, 0), (0, 0, 0), (2, 0, 0))


def test_vectorised_crossing_count_matches_a_pairwise_loop():
    start, goal = _instance(14, 3, planar=True)
    model = cost_model(start, goal)
    pop = random_population(np.random.default_rng(0), 6, 14)
    counts = model.crossings(pop)
    for row, count in zip(pop, counts):
        ref = sum(
            _seg(start[i], goal[row[i]], start[j], goal[row[j]])
            for i, j in itertools.combinations(range(14), 2)
        )
        assert count == ref
    assert counts.max() > 0  # the planar random case does produce crossings


def test_lazy_table_and_direct_evaluation_agree():
    # n = 40 uses the lazily filled table; a fresh model with the table removed evaluates directly.
    start, goal = _instance(40, 5, planar=True)
    model = cost_model(start, goal)
    assert model.cross_table is not None
    direct = dataclasses.replace(model, cross_table=None)
    pop = random_population(np.random.default_rng(1), 5, 40)
    assert np.array_equal(model.crossings(pop), direct.crossings(pop))
    assert np.array_equal(model.crossings(pop), direct.crossings(pop))  # second call: from table


# ---------------------------------------------------------------- synchronous separation


def test_min_sync_separation_head_on_swap_is_zero():
    start = np.array([[0.0, 0, 10], [10.0, 0, 10]])
    assert min_sync_separation_m(start, start[::-1]) == pytest.approx(0.0, abs=1e-12)


def test_min_sync_separation_parallel_translation_keeps_distance():
    start = np.array([[0.0, 0, 10], [0.0, 3, 10]])
    assert min_sync_separation_m(start, start + [20.0, 0, 5]) == pytest.approx(3.0)


def test_min_sync_separation_matches_dense_sampling():
    start, goal = _instance(9, 11)
    s = np.linspace(0, 1, 4001)[:, None, None]
    pos = start[None] + s * (goal - start)[None]
    i, j = np.triu_indices(9, 1)
    sampled = np.linalg.norm(pos[:, i] - pos[:, j], axis=-1).min()
    exact = min_sync_separation_m(start, goal)
    assert exact <= sampled + 1e-12
    assert exact == pytest.approx(sampled, abs=1e-2)


# ---------------------------------------------------------------- hash de-duplication, eqs. (12)-(13)


def test_rabin_karp_hash_follows_eq_12_and_13():
    chrom = np.array([[2, 0, 1]])  # base max+1 = 3: 2*3^0 + 0*3^1 + 1*3^2 = 11
    assert rabin_karp_hash(chrom)[0] == 11
    assert rabin_karp_hash(chrom, prime=7)[0] == 11 % 7


def test_hash_detects_duplicates_and_keeps_first():
    pop = np.array([[0, 1, 2, 3], [3, 2, 1, 0], [0, 1, 2, 3], [1, 0, 2, 3], [3, 2, 1, 0]])
    dup = duplicate_mask(pop, rabin_karp_hash(pop))
    assert dup.tolist() == [False, False, True, False, True]


def test_hash_dedup_survives_a_forced_collision():
    pop = random_population(np.random.default_rng(4), 30, 8)
    pop = np.concatenate([pop, pop[:5]])  # 5 true duplicates at the end
    distinct = len({tuple(r) for r in pop})
    for hashes in (np.zeros(len(pop), dtype=np.int64), rabin_karp_hash(pop, prime=3)):
        dup = duplicate_mask(pop, hashes)
        assert dup.sum() == len(pop) - distinct == 5
        assert len({tuple(r) for r in pop[~dup]}) == distinct  # no distinct individual lost
        assert dup[-5:].all()


def test_ga_runs_with_a_tiny_hash_prime():
    start, goal = _instance(6, 2)
    res = assign(start, goal, config=GaConfig(hash_prime=2, generations=30))
    assert _is_perm(np.array(res.assignment))


# ---------------------------------------------------------------- crossover and mutation (§2.4)


def test_pmx_textbook_example():
    p1 = np.array([[1, 2, 3, 4, 5, 6, 7, 8, 9]]) - 1
    p2 = np.array([[9, 3, 7, 8, 2, 6, 5, 1, 4]]) - 1
    child = pmx_crossover(p1, p2, np.array([3]), np.array([7]))
    assert (child[0] + 1).tolist() == [1, 7, 3, 8, 2, 6, 5, 4, 9]


def test_pmx_child_is_always_a_permutation_and_keeps_the_segment():
    rng = np.random.default_rng(7)
    for n in (2, 3, 9, 31):
        p1 = random_population(rng, 200, n)
        p2 = random_population(rng, 200, n)
        lo, hi = two_cuts(rng, 200, n)
        child = pmx_crossover(p1, p2, lo, hi)
        assert all(_is_perm(r) for r in child)
        for k in range(200):
            assert np.array_equal(child[k, lo[k]:hi[k]], p2[k, lo[k]:hi[k]])
            outside_free = [
                pos for pos in range(n)
                if not lo[k] <= pos < hi[k] and p1[k, pos] not in p2[k, lo[k]:hi[k]]
            ]
            assert all(child[k, pos] == p1[k, pos] for pos in outside_free)


def test_reversal_mutation_reverses_the_segment_only():
    pop = np.array([[0, 1, 2, 3, 4, 5]])
    out = reversal_mutation(pop, np.array([1]), np.array([5]))
    assert out[0].tolist() == [0, 4, 3, 2, 1, 5]
    rng = np.random.default_rng(3)
    pop = random_population(rng, 100, 12)
    lo, hi = two_cuts(rng, 100, 12)
    assert all(_is_perm(r) for r in reversal_mutation(pop, lo, hi))


def test_two_cuts_are_in_range_and_distinct():
    lo, hi = two_cuts(np.random.default_rng(0), 5000, 7)
    assert (0 <= lo).all() and (lo < hi).all() and (hi <= 7).all()


# ---------------------------------------------------------------- adaptive P_c, P_m, eqs. (14)-(15)


def test_adaptive_probability_at_f_max_and_f_avg():
    f_max, f_avg = 3.0, 2.0
    pc = adaptive_probability(np.array([f_max, f_avg, 1.0, 2.5]), f_max, f_avg, 0.9, 0.6)
    assert pc[0] == pytest.approx(0.6)  # f = f_max -> Pc2
    assert pc[1] == pytest.approx(0.9)  # f = f_avg -> Pc1
    assert pc[2] == pytest.approx(0.9)  # below average -> Pc1
    assert pc[3] == pytest.approx(0.75)  # linear in between
    pm = adaptive_probability(np.array([f_max, f_avg]), f_max, f_avg, 0.2, 0.05)
    assert pm.tolist() == pytest.approx([0.05, 0.2])


def test_adaptive_probability_converged_population():
    assert adaptive_probability(np.array([2.0, 2.0]), 2.0, 2.0, 0.9, 0.6).tolist() == [0.6, 0.6]


def test_roulette_selection_is_fitness_proportional():
    fit = np.array([1.0, 3.0, 0.0, 6.0])
    idx = roulette_select(np.random.default_rng(0), fit, 20000)
    share = np.bincount(idx, minlength=4) / 20000
    assert share == pytest.approx([0.1, 0.3, 0.0, 0.6], abs=0.015)


# ---------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    "kwargs",
    [
        {"population": 3},
        {"generations": 0},
        {"pc1": 1.2},
        {"pc1": 0.5, "pc2": 0.7},
        {"pm1": 0.01, "pm2": 0.1},
        {"elite_fraction": 0.0},
        {"a1": -1.0},
        {"a1": 0.0, "a2": 0.0, "a3": 0.0},
        {"eps_m": 0.0},
        {"speed_mps": float("nan")},
        {"stall_generations": -1},
        {"dedup_stage": "later"},
        {"fitness_k": -2.0},
    ],
)
def test_ga_config_rejects_bad_values(kwargs):
    with pytest.raises(ConfigError):
        GaConfig(**kwargs)


def test_ga_config_defaults_and_elites():
    cfg = GaConfig()
    # eps and speed come from core.config (the DMPC safety radius and the horizontal speed limit).
    assert (cfg.eps_m, cfg.speed_mps) == (SAFETY.r_min_m, LIMITS.vel_max_xy_mps)
    assert (cfg.a1, cfg.a2, cfg.a3, cfg.elite_fraction) == (1, 1, 1, 0.05)
    assert GaConfig(population=60).n_elite == 3 and GaConfig(population=10).n_elite == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.population = 5  # type: ignore[misc]


# ---------------------------------------------------------------- baselines


def test_hungarian_and_capt_match_scipy_and_brute_force():
    start, goal = _instance(7, 8)
    dist = np.linalg.norm(start[:, None] - goal[None], axis=-1)
    r, c = linear_sum_assignment(dist)
    assert dist[r, c].sum() == pytest.approx(dist[np.arange(7), hungarian(dist)].sum())
    perms = np.array(list(itertools.permutations(range(7))))
    rows = np.arange(7)
    assert dist[rows, hungarian(dist)].sum() == pytest.approx(dist[rows, perms].sum(axis=1).min())
    assert (dist[rows, capt(dist)] ** 2).sum() == pytest.approx((dist[rows, perms] ** 2).sum(axis=1).min())


def test_bottleneck_minimises_makespan_then_distance():
    for seed in range(3):
        start, goal = _instance(7, 20 + seed)
        dist = np.linalg.norm(start[:, None] - goal[None], axis=-1)
        rows = np.arange(7)
        perms = np.array(list(itertools.permutations(range(7))))
        dmax = dist[rows, perms].max(axis=1)
        best_max = dmax.min()
        b = bottleneck(dist)
        assert _is_perm(b)
        assert dist[rows, b].max() == pytest.approx(best_max)
        tied = perms[np.isclose(dmax, best_max)]
        assert dist[rows, b].sum() == pytest.approx(dist[rows, tied].sum(axis=1).min())


def test_every_method_reports_metrics_on_the_same_cost():
    start, goal = _instance(10, 1, planar=True)
    model = cost_model(start, goal)
    for m in METHODS:
        r = assign(start, goal, m, seed=2)
        assert isinstance(r, AssignmentResult) and r.method == m
        perm = np.array(r.assignment)
        assert _is_perm(perm)
        d, t, x, c = (v[0] for v in model.evaluate(perm[None]))
        assert (r.d_sum_m, r.t_max_s, r.crossings, r.cost) == pytest.approx((d, t, x, c))
        assert r.min_sync_sep_m == pytest.approx(min_sync_separation_m(start, goal[perm]))
        assert r.weights == {"a1": 1.0, "a2": 1.0, "a3": 1.0}
    # The Hungarian answer is the normaliser: its distance and time terms are exactly 1.
    h = assign(start, goal, "hungarian")
    assert h.cost == pytest.approx(2.0 + h.crossings / 10)


def test_ordinary_ga_fitness_ignores_crossings_but_report_does_not():
    start, goal = _instance(8, 4, planar=True)
    model = cost_model(start, goal)
    run = run_ga(model, GaConfig(generations=50), np.random.default_rng(0), improved=False)
    d, t, x, c = model.evaluate(run.best[None])
    assert run.best_cost == pytest.approx((d / model.norm_d_m + t / model.norm_t_s)[0])
    r = assign(start, goal, "ga", seed=0)
    assert r.cost == pytest.approx(model.cost(np.array(r.assignment)[None])[0])


# ---------------------------------------------------------------- improved GA: optimality, guarantees


def test_brute_force_matches_an_explicit_loop():
    start, goal = _instance(5, 9, planar=True)
    model = cost_model(start, goal)
    perm, cost = brute_force_optimum(start, goal)
    loop = min(model.cost(np.array([p]))[0] for p in itertools.permutations(range(5)))
    assert cost == pytest.approx(loop)
    assert model.cost(perm[None])[0] == pytest.approx(cost)


@pytest.mark.parametrize("n", [4, 5, 6, 7])
def test_improved_ga_reaches_brute_force_optimum_small_n(n):
    for inst in range(3):
        start, goal = _instance(n, 100 * n + inst, planar=inst % 2 == 0)
        _, best = brute_force_optimum(start, goal)
        r = assign(start, goal, "improved-ga", seed=inst)
        assert r.cost == pytest.approx(best, abs=1e-9)


def test_paper_only_ga_reaches_optimum_at_n5():
    cfg = GaConfig(seed_with_baselines=False, local_search=False)
    for inst in range(3):
        start, goal = _instance(5, 900 + inst, planar=True)
        _, best = brute_force_optimum(start, goal)
        assert assign(start, goal, "improved-ga", cfg, seed=inst).cost == pytest.approx(best, abs=1e-9)
        assert assign(start, goal, "paper-ga", seed=inst).cost == pytest.approx(best, abs=1e-9)


def test_improved_ga_never_worse_than_any_baseline():
    # Against hungarian/capt/bottleneck this holds by construction (they seed the population);
    # this pins the mechanism. Against the ordinary GA it is only what these instances give.
    for n, inst in ((13, 0), (20, 1), (30, 2)):
        start, goal = _instance(n, inst, planar=inst != 1)
        costs = {m: assign(start, goal, m, seed=inst).cost for m in METHODS if m != "paper-ga"}
        assert costs["improved-ga"] <= min(costs.values()) + 1e-12, costs


def test_swap_descent_reaches_a_swap_local_optimum():
    start, goal = _instance(12, 6, planar=True)
    model = cost_model(start, goal)
    perm = swap_descent(model, random_population(np.random.default_rng(2), 1, 12)[0])
    cur = model.cost(perm[None])[0]
    swaps = []
    for i, j in itertools.combinations(range(12), 2):
        q = perm.copy()
        q[i], q[j] = q[j], q[i]
        swaps.append(q)
    assert model.cost(np.array(swaps)).min() >= cur - 1e-12


def test_seeded_runs_are_reproducible():
    start, goal = _instance(15, 3, planar=True)
    for method in ("improved-ga", "ga"):
        a = assign(start, goal, method, seed=42)
        b = assign(start, goal, method, seed=42)
        assert a.assignment == b.assignment and a.generations == b.generations
    cfg = GaConfig(seed_with_baselines=False, local_search=False, stall_generations=0, generations=40)
    runs = {assign(start, goal, "improved-ga", cfg, seed=s).assignment for s in range(4)}
    assert len(runs) > 1  # the seed does drive the search


# ---------------------------------------------------------------- input errors


def test_assign_rejects_bad_inputs():
    start, goal = _instance(5, 0)
    with pytest.raises(InputError, match="mismatch"):
        assign(start, goal[:4])
    bad = goal.copy()
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        assign(start, bad)
    with pytest.raises(InputError, match="shape"):
        assign(start[:, :2], goal[:, :2])
    with pytest.raises(ConfigError, match="unknown assignment method"):
        assign(start, goal, "simulated-annealing")


def test_single_vehicle_is_trivial():
    r = assign(np.zeros((1, 3)), np.ones((1, 3)))
    assert r.assignment == (0,) and r.crossings == 0


@pytest.mark.parametrize("stage", ["offspring", "selection"])
def test_both_dedup_stages_give_valid_reproducible_answers(stage):
    start, goal = _instance(9, 12, planar=True)
    cfg = GaConfig(dedup_stage=stage, seed_with_baselines=False, local_search=False, generations=60)
    a = assign(start, goal, "improved-ga", cfg, seed=5)
    assert _is_perm(np.array(a.assignment))
    assert a.assignment == assign(start, goal, "improved-ga", cfg, seed=5).assignment


def test_score_assignment_matches_assign_and_rejects_non_permutations():
    from core.assign import score_assignment

    start, goal = _instance(8, 30, planar=True)
    h = assign(start, goal, "hungarian")
    s = score_assignment(start, goal, np.array(h.assignment), method="hungarian")
    assert (s.cost, s.crossings, s.min_sync_sep_m) == pytest.approx((h.cost, h.crossings, h.min_sync_sep_m))
    with pytest.raises(InputError, match="permutation"):
        score_assignment(start, goal, np.array([0, 0, 1, 2, 3, 4, 5, 6]))
