"""Gain tuning for a stated criterion, evaluated through the campaign engine.

Criterion (smaller is better), on one scenario, duration and control period::

    J = mean |e| over the scenario's window [m]  +  weight * TV(u) [V/s]

with TV(u) the total variation of u per second over the same window (the chattering cost)
and ``weight`` in m/(V/s). The valve limit is a hard constraint: alpha <= valve limit and the
controller's output clamp is the valve limit, so |u| <= valve limit in every run. A run that
fails (an error, a stroke end hit) gets J = 1 m.

The search is scipy.optimize.differential_evolution (seeded, deterministic) over the log10
of the gains (optimal reaching: alpha, Km and C as a fraction of alpha*Km, so that
alpha_r = alpha*Km - C > 0 holds everywhere), with the starting gains in the initial
population, so the result is never worse than the start. Each generation's candidates are
campaign runs (hash, configuration) mapped over the Dask engine and cached like any
campaign's: a repeated or extended tuning recomputes nothing it has seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Mapping, Sequence

import numpy as np

from ..config import ConfigError
from ..errors import RunError
from ..laws import get_law
from ..model import PlantParameters
from .engine import Engine, ResultCache, git_revision
from .runner import core_fingerprint
from .spec import run_hash

TUNABLE_LAWS = ("levant", "quasi_continuous", "optimal_reaching")
FAILED_J_M = 1.0
DEFAULT_WEIGHT = 1e-14          # m per V/s: TV(u) = 1e7 V/s costs 1e-7 m


@dataclass(frozen=True)
class Variable:
    name: str
    low: float
    high: float


def variables(law: str, valve_limit_V: float) -> list[Variable]:
    top = math.log10(valve_limit_V)
    if law in ("levant", "quasi_continuous"):
        return [Variable("log10_alpha", top - 1.0, top), Variable("log10_beta1", -1.0, 2.0),
                Variable("log10_beta2", -1.0, 3.0), Variable("log10_jerk_scale", -1.0, 7.0)]
    if law == "optimal_reaching":
        return [Variable("log10_alpha", top - 1.0, top), Variable("log10_Km", 1.0, 5.0),
                Variable("C_fraction", 0.0, 0.95)]
    raise ConfigError(f"tune: law {law!r} not tunable here; allowed: {', '.join(TUNABLE_LAWS)}")


def gains_of(law: str, x: Sequence[float] | np.ndarray, base: Mapping[str, float]) -> dict[str, float]:
    """Gains from the search vector x (see :func:`variables`)."""
    g = dict(base)
    g["alpha"] = float(10.0 ** x[0])
    if law == "optimal_reaching":
        g["Km"] = float(10.0 ** x[1])
        g["C"] = float(x[2] * g["alpha"] * g["Km"])
        g["KM"] = max(float(base.get("KM", g["Km"])), g["Km"])
    else:
        g["beta1"] = float(10.0 ** x[1])
        g["beta2"] = float(10.0 ** x[2])
        g["jerk_scale"] = float(10.0 ** x[3])
    return get_law(law).resolve(g)


def vector_of(law: str, gains: Mapping[str, float], bounds: Sequence[Variable]) -> np.ndarray:
    if law == "optimal_reaching":
        x = [math.log10(gains["alpha"]), math.log10(gains["Km"]), gains["C"] / (gains["alpha"] * gains["Km"])]
    else:
        x = [math.log10(gains["alpha"]), math.log10(gains["beta1"]), math.log10(gains["beta2"]),
             math.log10(gains["jerk_scale"])]
    return np.clip(np.array(x, dtype=float), [v.low for v in bounds], [v.high for v in bounds])


@dataclass
class TuneProblem:
    law: str
    scenario_id: str
    duration_s: float
    tau_s: float
    weight: float = DEFAULT_WEIGHT
    valve_limit_V: float = 100.0
    derivative_source: str = "ideal"
    tolerance_m: float = 1e-4
    max_substep_s: float = 1e-5
    start_gains: dict[str, float] = field(default_factory=dict)
    plant: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ..reproduction import check_period, check_tolerance, load_law_gains, load_scenarios, select_scenarios
        if self.law not in TUNABLE_LAWS:
            raise ConfigError(f"tune: law {self.law!r} not tunable here; allowed: {', '.join(TUNABLE_LAWS)}")
        (self.scenario,) = select_scenarios(self.scenario_id, load_scenarios())
        self.duration_s = self.scenario.check_duration(self.duration_s)
        self.tau_s = check_period(self.tau_s, tau_name="--tau").tau_s
        self.tolerance_m = check_tolerance(self.tolerance_m)
        if not (math.isfinite(self.weight) and self.weight >= 0.0):
            raise ConfigError(f"--weight={self.weight!r} m/(V/s): must be >= 0")
        from ..nodes.parameters import plant_specs      # the plant's own check of its valve limit
        from ..validation import by_name
        self.valve_limit_V = by_name(plant_specs())["valve_limit_V"].check(self.valve_limit_V, "--valve-limit")
        start = load_law_gains([self.law])[self.law]
        alpha_given = "alpha" in self.start_gains
        start.update(self.start_gains)
        self.start_gains = get_law(self.law).resolve(start)
        self.bounds = variables(self.law, self.valve_limit_V)
        self.start_note = ""
        if self.start_gains["alpha"] > self.valve_limit_V:
            if alpha_given:           # the user's own start: not changed behind their back
                raise ConfigError(f"starting alpha={self.start_gains['alpha']!r} V exceeds the valve limit "
                                  f"{self.valve_limit_V!r} V")
            # The paper's alpha above the limit: start from the paper's gains brought into the
            # search space (alpha = the limit; optimal reaching keeps C / (alpha*Km), so alpha_r > 0).
            paper_alpha = self.start_gains["alpha"]
            self.start_gains = gains_of(self.law, vector_of(self.law, self.start_gains, self.bounds),
                                        self.start_gains)
            self.start_note = (f"the paper's alpha = {paper_alpha:g} V is above the valve limit: the start is the "
                               f"paper's gains with alpha = {self.start_gains['alpha']:g} V"
                               + (" (C scaled with it, C/(alpha*Km) kept)" if self.law == "optimal_reaching" else ""))
        if not self.plant:
            self.plant = PlantParameters.from_yaml().as_dict()
        self.fingerprint = core_fingerprint()

    def config(self, gains: Mapping[str, float]) -> dict[str, Any]:
        s = self.scenario
        return {"law": self.law, "gains": dict(gains), "scenario": s.id, "tau_s": self.tau_s,
                "derivative_source": self.derivative_source,
                "reference": {"amplitude_m": s.reference.amplitude_m,
                              "frequency_rad_per_s": s.reference.frequency_rad_per_s,
                              "offset_m": s.reference.offset_m},
                "activation_delay_s": s.activation_delay_s, "duration_s": self.duration_s,
                "window_start_s": s.metrics_window_start_s, "tolerance_m": self.tolerance_m,
                "max_substep_s": self.max_substep_s, "u_max_V": self.valve_limit_V, "plant": dict(self.plant),
                "steady_state_from_s": s.metrics_window_start_s}

    def criterion(self, outcome: Mapping[str, Any]) -> float:
        """J [m] of a run's outcome (FAILED_J_M for a failed run)."""
        mean = outcome.get("mean_abs_error_m")
        tv = outcome.get("u_total_variation_per_s")
        if outcome.get("error") or outcome.get("end_stop_samples") or mean is None or tv is None:
            return FAILED_J_M
        return min(FAILED_J_M, float(mean) + self.weight * float(tv))


@dataclass
class Evaluation:
    gains: dict[str, float]
    criterion_m: float
    outcome: dict[str, Any]
    hash: str


class _EngineMap:
    """The map-like ``workers`` of differential_evolution: one campaign batch per generation."""

    def __init__(self, problem: TuneProblem, engine: Engine, cache: ResultCache):
        self.problem, self.engine, self.cache = problem, engine, cache
        self.revision = git_revision()
        self.evaluations = 0

    def evaluate(self, gain_sets: Sequence[Mapping[str, float]]) -> list[Evaluation]:
        configs = [self.problem.config(g) for g in gain_sets]
        keys = [run_hash(c, self.problem.fingerprint) for c in configs]
        todo = {}
        for k, c in zip(keys, configs):
            if k not in todo and k not in self.cache:
                todo[k] = c
        if todo:
            try:
                self.engine.map(list(todo.items()), lambda key, outcome, timing: self.cache.put(
                    key, {"config": todo[key], "outcome": outcome, "git_revision": self.revision, **timing}))
            finally:
                self.cache.flush()
        self.evaluations += len(configs)
        out = []
        for g, k in zip(gain_sets, keys):
            entry = self.cache.get(k)
            if entry is None:   # put() failed (a full disk) or the file was removed meanwhile
                raise RunError(f"tune: the result of run {k} is not in the cache {self.cache.path(k)}")
            outcome = entry["outcome"]
            out.append(Evaluation(dict(g), self.problem.criterion(outcome), outcome, k))
        return out

    def __call__(self, func: Any, population: Any) -> list[float]:
        xs = [np.asarray(x, dtype=float) for x in population]
        gains = [gains_of(self.problem.law, x, self.problem.start_gains) for x in xs]
        return [math.log10(e.criterion_m) for e in self.evaluate(gains)]


@dataclass
class TuneResult:
    problem: TuneProblem
    start: Evaluation
    best: Evaluation
    evaluations: int
    generations: int


def tune(problem: TuneProblem, engine: Engine, cache: ResultCache, *, maxiter: int = 12, popsize: int = 6,
         seed: int = 0, progress: Any = None) -> TuneResult:
    """Minimize J over the law's gains; returns the start and the best evaluation."""
    from scipy.optimize import differential_evolution

    if maxiter < 1 or popsize < 2:
        raise ConfigError(f"tune: maxiter={maxiter!r} must be >= 1 and popsize={popsize!r} >= 2")
    mapper = _EngineMap(problem, engine, cache)
    engine.warm_up([problem.law])
    (start,) = mapper.evaluate([problem.start_gains])
    x0 = vector_of(problem.law, problem.start_gains, problem.bounds)
    generations = 0

    def callback(*_args: Any, **_kw: Any) -> None:
        nonlocal generations
        generations += 1
        if progress is not None:
            progress.update(1)

    result = differential_evolution(
        lambda x: 0.0, bounds=[(v.low, v.high) for v in problem.bounds], x0=x0, seed=seed, maxiter=maxiter,
        popsize=popsize, polish=False, updating="deferred", workers=mapper, init="latinhypercube",
        callback=callback, tol=1e-3)
    (best,) = mapper.evaluate([gains_of(problem.law, result.x, problem.start_gains)])
    if best.criterion_m > start.criterion_m:       # the start is in the population: cannot happen
        best = start
    return TuneResult(problem=problem, start=start, best=best, evaluations=mapper.evaluations,
                      generations=generations)


def params_yaml(result: TuneResult, command: str) -> str:
    """The gains file: ROS 2 parameters of the controller node (msgs_config/controller.params.yaml
    format), usable by the controller node's --params-file, ``reproduce`` and ``run``."""
    p = result.problem
    lines = [
        f"# Gains tuned by: {command}",
        f"# Criterion J = mean|e| over t >= {p.scenario.metrics_window_start_s:g} s + {p.weight:g} m/(V/s) * TV(u), "
        f"scenario {p.scenario.id}, {p.duration_s:g} s at tau = {p.tau_s:g} s, derivative source "
        f"{p.derivative_source}, valve limit {p.valve_limit_V:g} V (|u| clamp).",
        *([f"# Start: {p.start_note}"] if p.start_note else []),
        f"# Start: J = {result.start.criterion_m:.6g} m (mean|e| {result.start.outcome['mean_abs_error_m']:.6g} m, "
        f"TV(u) {result.start.outcome['u_total_variation_per_s']:.6g} V/s)",
        f"# Tuned: J = {result.best.criterion_m:.6g} m (mean|e| {result.best.outcome['mean_abs_error_m']:.6g} m, "
        f"TV(u) {result.best.outcome['u_total_variation_per_s']:.6g} V/s); "
        f"{result.evaluations} runs, git {git_revision()}",
        "controller:",
        "  ros__parameters:",
        f"    law: {p.law}",
        f"    u_max_V: {p.valve_limit_V!r}",
        f"    {p.law}:",
    ]
    for name, value in result.best.gains.items():
        lines.append(f"      {name}: {float(value)!r}")
    return "\n".join(lines) + "\n"
