"""Simulated runs of the studies: one law on one scenario, metrics on every sample, reduced traces.

Only *calls* the core (:func:`~ehs_ros.simulator.simulate`); the metrics are
:func:`~.scoring.series_metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any
from collections.abc import Callable, Mapping, Sequence

from ..config import ConfigError
from ..control import ControllerSettings
from ..metrics import DEFAULT_CONVERGENCE_TOLERANCE_M
from ..model import PlantParameters
from ..simulator import SimulationResult, SimulationSettings, simulate
from ..validation import STUDY_SAMPLING_PERIOD_S, ControlPeriod, check_period
from .scenarios import Scenario, check_tolerance
from .scoring import series_metrics
from .traces import DEFAULT_FIGURE_POINTS, FigureTraces, reduce_for_figures

STUDY_PERIOD = check_period(STUDY_SAMPLING_PERIOD_S)
DEFAULT_MAX_SUBSTEP_S = 1e-5


_METHODS = {"rk4": "RK4", "rk3": "RK3 (Kutta)", "rk2": "RK2 (Heun)"}     # SimulationSettings.integrator


def solver_description(settings: SimulationSettings) -> dict[str, Any]:
    """How the plant was integrated, for every reported number."""
    n_sub = settings.n_substeps
    return {"method": f"{_METHODS[settings.integrator]} (fixed step), zero-order hold of u over each control period",
            "max_substep_s": settings.max_substep_s, "substeps_per_period": n_sub,
            "substep_s": settings.controller.tau_s / n_sub}


def solver_label(settings: SimulationSettings) -> str:
    n_sub = settings.n_substeps
    return f"{_METHODS[settings.integrator]} {n_sub}x{settings.controller.tau_s / n_sub:.3g} s"


@dataclass
class LawRun:
    """One law on one scenario: its settings, metrics (full-rate), and reduced traces."""

    scenario: Scenario
    law: str
    settings: SimulationSettings
    metrics: dict[str, Any]
    traces: FigureTraces
    wall_time_s: float

    @property
    def tau_s(self) -> float:
        return self.settings.controller.tau_s

    @property
    def solver(self) -> str:
        return solver_label(self.settings)


def run_metrics(result: SimulationResult, scenario: Scenario, tolerance_m: float) -> dict[str, Any]:
    """The reported metric set of a simulated run (:func:`~.scoring.series_metrics`)."""
    return series_metrics(result.t, result.e, result.u, result.e_ddot,
                          window_start_s=scenario.metrics_window_start_s,
                          activation_s=scenario.activation_delay_s, tolerance_m=tolerance_m,
                          tau_s=result.settings.controller.tau_s)


def run_law(scenario: Scenario, law: str, period: ControlPeriod = STUDY_PERIOD, *, duration_s: float | None = None,
            tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M, gains: Mapping[str, float] | None = None,
            plant: PlantParameters | None = None, max_substep_s: float = DEFAULT_MAX_SUBSTEP_S,
            figure_bucket: int | None = None, figure_points: int = DEFAULT_FIGURE_POINTS,
            progress_factory: Callable[[int, str], Any] | None = None) -> LawRun:
    """Simulate ``law`` on ``scenario`` with control ``period`` (ideal derivatives,
    as in the paper), compute the metrics on every sample, keep only reduced traces.

    ``progress_factory(total_samples, label)`` may return a tqdm-like bar (or None)."""
    tolerance_m = check_tolerance(tolerance_m)
    duration_s = scenario.check_duration(scenario.duration_s if duration_s is None else duration_s)
    if period.tau_s > duration_s:
        raise ConfigError(f"control period tau={period.tau_s!r} s: must not exceed the duration {duration_s!r} s")
    controller = ControllerSettings(law=law, gains=dict(gains or {}), period=period, derivative_source="ideal",
                                    reference=scenario.reference, activation_delay_s=scenario.activation_delay_s)
    settings = SimulationSettings(controller=controller, plant=plant or PlantParameters.from_yaml(),
                                  duration_s=duration_s, max_substep_s=max_substep_s)
    bar = progress_factory(settings.n_steps, f"scenario {scenario.id} {law}") if progress_factory else None
    try:
        chunks = max(1, min(200, settings.n_steps // 20000)) if bar is not None else 1
        result = simulate(settings, progress=bar, chunks=chunks)
    finally:
        if bar is not None:
            bar.close()
    metrics = run_metrics(result, scenario, tolerance_m)
    metrics.update({
        "law": law, "scenario": scenario.id, "duration_s": duration_s, "n_samples": settings.n_steps,
        "solver": solver_description(settings), "derivative_source": "ideal",
        "gains": dict(controller.gains), "wall_time_s": result.wall_time_s})
    traces = reduce_for_figures(result, scenario.activation_delay_s, figure_points, figure_bucket)
    del result
    return LawRun(scenario=scenario, law=law, settings=settings, metrics=metrics, traces=traces,
                  wall_time_s=metrics["wall_time_s"])


def run_scenario(scenario: Scenario, laws: Sequence[str], period: ControlPeriod = STUDY_PERIOD, *,
                 gains: Mapping[str, Mapping[str, float]] | None = None, **kwargs: Any) -> list[LawRun]:
    """:func:`run_law` for each law, in order, one at a time (memory: one full run at once)."""
    gains = gains or {}
    return [run_law(scenario, law, period, gains=gains.get(law), **kwargs) for law in laws]


