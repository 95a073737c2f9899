"""``gcs plan``: offline DMPC transition of a scenario, optional MCAP log and paper-style plots.

The library half of the command (the CLI in ``gcs/cli/plan.py`` only parses options):
:func:`build_scenario` picks the scenario, :func:`run_plan` runs ``core.offline.simulate``,
streams every step into a :class:`gcs.runlog.writer.RunLogger` when a log path is given, and writes the
figures of :mod:`gcs.analysis.plots` when a folder is given. With ``vehicle_model="arducopter"``
the vehicles are the embedded simulator's copters, flown in process (``sitl.builtin.model``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from core.config import LIVE
from core.dmpc import DmpcConfig, MpcStep
from core.errors import InputError, LogError
from core.offline import OfflineConfig, OfflineResult, simulate
from core.scenarios import SCENARIO_NAMES, Scenario, from_formations, get_scenario
from core.tick import live_dmpc_config
from gcs.catalog import check_altitude_applies, library, resolve_formation

#: Progress callback (sim time [s], time limit [s], vehicles arrived).
ProgressFn = Callable[[float, float, int], None]
#: How the vehicles fly the plans offline (``gcs plan --vehicle-model``)
VEHICLE_MODELS = ("double-integrator", "arducopter")


def build_scenario(
    scenario: str | None,
    from_spec: str | None,
    to_spec: str | None,
    n: int | None = None,
    *,
    k_tight: float = 10.0,
    seed: int = 0,
    dmpc: DmpcConfig | None = None,
    altitude_m: float | None = None,
) -> Scenario:
    """The scenario named ``scenario``, or the transition ``from_spec`` → ``to_spec`` (improved-GA
    assignment; generated formations at ``altitude_m`` [m], None: the default 10 m). Raises
    InputError on a bad combination or value."""
    if not (math.isfinite(k_tight) and k_tight > 0):
        raise InputError(f"--k-tight must be a positive number, got {k_tight}")
    if altitude_m is not None and not (math.isfinite(altitude_m) and 2.0 <= altitude_m <= 500.0):
        raise InputError(f"--altitude must be in [2, 500] m, got {altitude_m}")
    if scenario is not None:
        if from_spec is not None or to_spec is not None:
            raise InputError("give either --scenario or --from/--to, not both")
        if n is not None:
            raise InputError("-n applies to --from/--to only (named scenarios have a fixed size)")
        if altitude_m is not None:
            raise InputError("--altitude applies to --from/--to only (named scenarios have their own)")
        if scenario not in SCENARIO_NAMES:
            raise InputError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIO_NAMES)}")
        return _checked(get_scenario(scenario, library=library(), k_tight=k_tight, seed=seed),
                        k_tight if scenario == "n-to-a" else None, dmpc)
    if from_spec is None or to_spec is None:
        raise InputError("give --scenario NAME, or both --from X and --to Y")
    if n is not None and n < 1:
        raise InputError(f"-n must be >= 1, got {n}")
    start = resolve_formation(from_spec, n, k_tight=k_tight, altitude_m=altitude_m)
    goal = resolve_formation(to_spec, n if n is not None else start.n, k_tight=k_tight, altitude_m=altitude_m)
    check_altitude_applies([from_spec, to_spec], start.n, altitude_m, f"{from_spec!r} and {to_spec!r}", k_tight=k_tight)
    scaled = k_tight if any(f.startswith("paper-") for f in (from_spec, to_spec)) else None
    return _checked(from_formations(start, goal, k_tight=k_tight, seed=seed), scaled, dmpc)


def _checked(sc: Scenario, k_tight: float | None, cfg: DmpcConfig | None = None) -> Scenario:
    """``sc``, unless its start or goal has two slots closer than the planner ``cfg`` can fly to
    (one-line FormationError before planning: core.formation.check_flyable)."""
    from core.formation import Formation, check_flyable

    cfg = cfg or DmpcConfig()
    for role, pts in (("start", sc.start_enu_m), ("goal", sc.goal_enu_m)):
        check_flyable(Formation(f"{sc.name} {role}", np.asarray(pts, float)), r_min_m=cfg.r_min_m,
                      need_m=cfg.r_min_m + cfg.collision_margin_m, scale_m=tuple(cfg.scale_m), norm_n=cfg.norm_n,
                      k_tight=k_tight, label=f"{sc.name}: the {role} formation")
    return sc


@dataclass(frozen=True)
class PlanOutcome:
    """What ``gcs plan`` produced."""

    scenario: Scenario
    result: OfflineResult
    log_path: Path | None = None
    plot_paths: tuple[Path, ...] = ()
    summary: dict[str, Any] = field(default_factory=dict)


def _t_ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


class _StepLogger:
    """Streams the offline run into a RunLogger (poses, states, DMPC steps, scene at 2 Hz)."""

    def __init__(self, log: Any, cfg: DmpcConfig, scene_every: int) -> None:
        self.log = log
        self.cfg = cfg
        self.scene_every = max(1, scene_every)
        self.k = 0

    def __call__(self, t_s: float, pos: np.ndarray, vel: np.ndarray, results: Sequence[MpcStep]) -> None:
        t_ns = _t_ns(t_s)
        log = self.log
        for i, r in enumerate(results):
            log.log_pose(i, t_ns, pos[i])
            log.log_state(i, t_ns, vel[i], mode="OFFLINE", armed=True)
            log.log_setpoint(i, t_ns, r.pred_pos_enu_m[0], r.pred_vel_enu_mps[0])
            log.log_dmpc_step(i, t_ns, r)
            if r.status != "solved":
                log.log_event("warning", f"vehicle {i}: {r.status} ({r.solver_status}) at t={t_s:.2f} s", t_ns)
        if self.k % self.scene_every == 0:
            pts = {i: pos[i] for i in range(len(results))}
            log.log_tf(t_ns, pts)
            log.log_scene(
                t_ns, pts, self.cfg.r_min_m, pred_pos_enu_m={i: r.pred_pos_enu_m for i, r in enumerate(results)},
                ellipsoid_c=self.cfg.scale_z_c,
            )
        self.k += 1


def run_plan(
    scenario: Scenario,
    config: DmpcConfig | None = None,
    sim: OfflineConfig | None = None,
    *,
    log_path: str | Path | None = None,
    plots_dir: str | Path | None = None,
    progress: ProgressFn | None = None,
    vehicle_model: str = "double-integrator",
) -> PlanOutcome:
    """Simulate ``scenario`` offline; log to ``log_path`` (MCAP) and plot into ``plots_dir``.

    ``vehicle_model`` (:data:`VEHICLE_MODELS`): "double-integrator", the planner's own model
    (the paper's study); "arducopter", the embedded simulator's copters flying the plans as the
    live ones do (``sitl.builtin.model``), planned as a live fleet plans (its margin and tube
    budget, :func:`core.tick.live_dmpc_config`; setpoints at the live rate and lead).

    Raises LogError when the log cannot be written (checked before the run starts)."""
    cfg = config or DmpcConfig()
    sim = sim or OfflineConfig()
    if vehicle_model not in VEHICLE_MODELS:
        raise InputError(f"--vehicle-model must be one of {', '.join(VEHICLE_MODELS)}, got {vehicle_model!r}")
    model = None
    if vehicle_model == "arducopter":
        from sitl.builtin.model import ArduCopterModel

        cfg = live_dmpc_config(cfg, [scenario.goal_enu_m])
        # no lead with an autopilot model either: live, the setpoints lead by its delay to make up
        # for the MAVLink link, which the copters in process do not have (led by it offline, 4
        # vehicles swapping with the planes' rows came to 1.18 m: docs/architecture.md, "The live default")
        model = ArduCopterModel(lead_s=LIVE.setpoint_lead_s if cfg.jerk_max_mps3 is None else 0.0)
    logger = None
    on_step = None
    if log_path is not None:
        try:
            from gcs.runlog.writer import RunLogger
        except ImportError as exc:  # pragma: no cover - the logging module ships with gcs
            raise LogError(f"MCAP logging unavailable: {exc}") from exc
        logger = RunLogger(
            Path(log_path),
            {
                "mission": {"kind": "plan", **scenario.to_dict()},
                "config": {"dmpc": dataclasses.asdict(cfg), "offline": dataclasses.asdict(sim),
                           "run": cfg.run_config(arrival=sim.arrival).to_dict()},
                "backend": {"name": "offline", "model": "double integrator, eq. (24)" if model is None else
                            "the embedded simulator's copters (sitl.builtin.model.ArduCopterModel)"},
            },
        )
        on_step = _StepLogger(logger, cfg, scene_every=max(1, int(round(0.5 / cfg.h_s))))
    try:
        if logger is not None:
            logger.log_event("info", f"plan {scenario.name}: {scenario.n} vehicles, offline DMPC", 0)
            logger.log_assignment(
                0,
                {"method": scenario.assign_method, "assignment": list(scenario.assignment or range(scenario.n))},
                start_enu_m=scenario.start_enu_m,
                goal_enu_m=scenario.goal_enu_m[np.argsort(np.asarray(scenario.assignment))]
                if scenario.assignment
                else scenario.goal_enu_m,
            )
        result = simulate(scenario, cfg, sim, progress=progress, on_step=on_step, model=model)
        summary = result.summary()
        summary["collision_margin_m"] = cfg.collision_margin_m
        if logger is not None:
            t_end = _t_ns(float(result.times_s[-1]))
            for i in range(scenario.n):
                logger.log_pose(i, t_end, result.pos_enu_m[-1, i])
            level = "info" if (result.collision_free and result.all_arrived) else "warning"
            logger.log_event(level, f"plan finished: {summary}", t_end)
            logger.add_metadata("result", summary)
    finally:
        if logger is not None:
            logger.close()
    plot_paths: tuple[Path, ...] = ()
    if plots_dir is not None:
        plot_paths = tuple(plot_result(result, plots_dir))
    return PlanOutcome(scenario, result, Path(log_path) if log_path is not None else None, plot_paths, summary)


def plot_result(result: OfflineResult, plots_dir: str | Path) -> list[Path]:
    """The paper-style figures of an offline result (see :func:`gcs.analysis.plots.save_figures`)."""
    from gcs.analysis.plots import save_figures

    try:
        return save_figures(
            plots_dir,
            result.times_s,
            result.pos_enu_m,
            result.vel_enu_mps,
            result.r_min_m,
            goal_enu_m=result.goal_enu_m,
            scale_z_c=result.scale_z_c,
            dense_times_s=result.dense_times_s,
            dense_min_m=result.dense_min_scaled_sep_m,
            title=result.scenario,
        )
    except OSError as exc:
        raise InputError(f"cannot write plots to {plots_dir}: {exc.strerror or exc}") from None
