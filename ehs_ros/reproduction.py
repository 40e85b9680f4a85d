"""Reproduction of the seed paper's section 4 and the sampling-period sweep (library part).

``ehs-ros reproduce`` and ``ehs-ros sweep`` (ehs_ros/commands/) are thin wrappers around
this module; it only *calls* the core (:func:`~ehs_ros.simulator.simulate`,
:func:`~ehs_ros.simulator.simulate_chain`, :func:`~ehs_ros.metrics.summarize`) and adds:

- the scenarios of msgs_config/scenarios.yaml and the paper's numbers of
  msgs_config/paper_results.yaml as typed objects;
- one run per (scenario, law): metrics on the full-rate samples, then a reduction of the
  time series for the figures (min/max envelopes per bucket, so that chattering is not
  aliased away, and a short full-rate window), so the full series need not be kept;
- the comparison table (ours beside the paper's), the paper's headline claims recomputed,
  and JSON: ``{"scenario": {"<id>": {"<law>": {"mean_abs_error_m": ..., ...}}}}``;
- the accuracy-vs-sampling-period sweep: steady-state sup|e| per law and tau, least-squares
  log-log slopes, and the optimal-reaching law on the nominal triple integrator for the
  theoretical slope 3 (|e| <= a0*tau^3).

Units are SI throughout: seconds, metres, volts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from .config import ConfigError, load_mapping
from .control import ControllerSettings, Reference, period_ns
from .laws import get_law
from .metrics import DEFAULT_CONVERGENCE_TOLERANCE_M, convergence_time, mean_abs_error, max_abs, summarize
from .model import PlantParameters
from .simulator import SimulationResult, SimulationSettings, simulate, simulate_chain

PAPER_LAWS = ("levant", "quasi_continuous", "optimal_reaching")
DEFAULT_LAWS = PAPER_LAWS
DEFAULT_TAU_S = 1e-5
DEFAULT_MAX_SUBSTEP_S = 1e-5
# Extra convergence tolerances reported in the JSON (the paper does not state its own).
CONVERGENCE_TOLERANCES_M = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
# Points per figure trace (each keeps the min and the max of its bucket of samples).
DEFAULT_FIGURE_POINTS = 3000
# Length of the full-rate window kept for the chattering figure [s], at least this many samples.
DETAIL_WINDOW_S = 2e-3
DETAIL_MIN_SAMPLES = 200
# Transient zoom after activation [s].
TRANSIENT_WINDOW_S = 1.2

DEFAULT_SWEEP_TAUS_S = (1e-6, 2e-6, 5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3)
DEFAULT_SWEEP_DURATION_S = 4.0
DEFAULT_SWEEP_WINDOW_START_S = 2.0
# Only points whose steady-state sup|e| is at most this enter the slope fit: the default
# convergence tolerance, i.e. the loop counts as converged. Beyond it it is not in a sampled
# sliding mode any more (Levant at tau >= 2e-4 s swings to the end stops), and the tau^3 law
# of homogeneous r-sliding modes does not apply.
DEFAULT_FIT_MAX_ERROR_M = 1e-4
# The nominal-chain sweep: OR from rest at e = d (laws.md oracle), steady state after arrival.
CHAIN_INITIAL_ERROR_M = 0.02
CHAIN_DURATION_S = 0.3
CHAIN_WINDOW_START_S = 0.1

_SCENARIO_KEYS = ("description", "amplitude_m", "frequency_rad_per_s", "offset_m",
                  "activation_delay_s", "duration_s", "metrics_window_start_s")
# paper_results.yaml names the same quantities differently per scenario.
_PAPER_MEAN_KEYS = ("mean_abs_error_m", "mean_abs_error_after_0p55s_m")
_PAPER_CONVERGENCE_KEYS = ("convergence_s", "converged_at_s")


# ============================================================================ configuration
@dataclass(frozen=True)
class Scenario:
    """One of the paper's simulated experiments: y_d = A*sin(w*t) + offset, controller on
    from ``activation_delay_s``; mean errors are taken over t >= ``metrics_window_start_s``."""

    id: str
    description: str
    reference: Reference
    activation_delay_s: float
    duration_s: float
    metrics_window_start_s: float

    def check_duration(self, duration_s: float) -> float:
        """``duration_s`` if it leaves a non-empty metrics window, else ConfigError."""
        if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0.0):
            raise ConfigError(f"duration={duration_s!r} s: must be a positive finite number of seconds")
        start = max(self.metrics_window_start_s, self.activation_delay_s)
        if duration_s <= start:
            raise ConfigError(
                f"duration={duration_s!r} s: scenario {self.id} averages over t >= {start:g} s, "
                f"so the duration must be > {start:g} s")
        return float(duration_s)


def _number(source: str, key: str, value: Any, minimum: float | None = 0.0, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{source}: {key}={value!r} must be a finite number")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ConfigError(f"{source}: {key}={value!r} must be {'>' if strict else '>='} {minimum:g}")
    return float(value)


def load_scenarios(path: str | Path = "scenarios.yaml") -> dict[str, Scenario]:
    """The scenarios of ``path`` (keys ``scenario_<id>``), by id ("1", "2")."""
    data = load_mapping(path)
    scenarios: dict[str, Scenario] = {}
    for key, entry in data.items():
        if not (isinstance(key, str) and key.startswith("scenario_") and len(key) > len("scenario_")):
            raise ConfigError(f"{path}: top-level key {key!r} must be 'scenario_<id>'")
        sid = key[len("scenario_"):]
        source = f"{path}: {key}"
        if not isinstance(entry, dict):
            raise ConfigError(f"{source}: must be a mapping with keys {', '.join(_SCENARIO_KEYS)}")
        for k in entry:
            if k not in _SCENARIO_KEYS:
                raise ConfigError(f"{source}: unknown key {k!r}; allowed keys: {', '.join(_SCENARIO_KEYS)}")
        missing = [k for k in _SCENARIO_KEYS[1:] if k not in entry]
        if missing:
            raise ConfigError(f"{source}: missing key(s) {', '.join(missing)}")
        reference = Reference(
            amplitude_m=_number(source, "amplitude_m", entry["amplitude_m"], None),
            frequency_rad_per_s=_number(source, "frequency_rad_per_s", entry["frequency_rad_per_s"]),
            offset_m=_number(source, "offset_m", entry["offset_m"], None))
        scenario = Scenario(
            id=sid, description=str(entry.get("description", "")), reference=reference,
            activation_delay_s=_number(source, "activation_delay_s", entry["activation_delay_s"]),
            duration_s=_number(source, "duration_s", entry["duration_s"], 0.0, strict=True),
            metrics_window_start_s=_number(source, "metrics_window_start_s", entry["metrics_window_start_s"]))
        scenario.check_duration(scenario.duration_s)
        scenarios[sid] = scenario
    if not scenarios:
        raise ConfigError(f"{path}: defines no scenario_<id> entries")
    return scenarios


def select_scenarios(choice: str, scenarios: Mapping[str, Scenario]) -> list[Scenario]:
    """``choice`` is a scenario id or 'all'; an unknown one is refused with the known ids."""
    choice = str(choice).strip()
    if choice == "all":
        return [scenarios[k] for k in sorted(scenarios)]
    if choice not in scenarios:
        raise ConfigError(f"scenario {choice!r} unknown; allowed: {', '.join(sorted(scenarios))}, all")
    return [scenarios[choice]]


def parse_laws(text: str | Sequence[str]) -> list[str]:
    """Comma list (or sequence) of registered law names, order kept, no duplicates."""
    items = [s.strip() for s in text.split(",")] if isinstance(text, str) else [str(s).strip() for s in text]
    items = [s for s in items if s]
    if not items:
        raise ConfigError("laws: give at least one law name (comma separated)")
    for name in items:
        get_law(name)                       # ConfigError naming the known laws
    if len(set(items)) != len(items):
        raise ConfigError(f"laws {','.join(items)!r}: a law is listed twice")
    return items


def check_tau(tau_s: Any) -> float:
    """A control period [s] the kernels accept (positive, finite, a whole number of ns)."""
    if isinstance(tau_s, bool) or not isinstance(tau_s, (int, float)):
        raise ConfigError(f"control period tau={tau_s!r} s: must be a number of seconds")
    period_ns(float(tau_s))
    return float(tau_s)


def parse_taus(text: str | Sequence[float]) -> list[float]:
    """Comma list of control periods [s], sorted ascending, at least two distinct values."""
    if isinstance(text, str):
        values = []
        for item in (s.strip() for s in text.split(",")):
            if not item:
                continue
            try:
                values.append(float(item))
            except ValueError:
                raise ConfigError(f"taus: {item!r} is not a number of seconds") from None
    else:
        values = [float(v) for v in text]
    taus = sorted({check_tau(v) for v in values})
    if len(taus) < 2:
        raise ConfigError(f"taus={text!r}: need at least two distinct periods to fit a slope")
    return taus


def check_tolerance(tolerance_m: Any) -> float:
    if isinstance(tolerance_m, bool) or not isinstance(tolerance_m, (int, float)) \
            or not math.isfinite(tolerance_m) or tolerance_m <= 0.0:
        raise ConfigError(f"convergence tolerance={tolerance_m!r} m: must be a positive finite number of metres")
    return float(tolerance_m)


def load_law_gains(laws: Iterable[str], path: str | Path = "controllers.yaml") -> dict[str, dict[str, float]]:
    """Gains of each law: the file's entry for it (checked by the law), else the law's defaults."""
    data = load_mapping(path)
    gains: dict[str, dict[str, float]] = {}
    for law in laws:
        entry = data.get(law) or {}
        if not isinstance(entry, dict):
            raise ConfigError(f"{path}: entry {law!r} must be a mapping of gain names to numbers")
        gains[law] = get_law(law).resolve(entry)
    return gains


@dataclass(frozen=True)
class PaperNumbers:
    """What the paper publishes for one scenario: mean |e| [m] and convergence time [s] by law."""

    mean_abs_error_m: Mapping[str, float]
    convergence_time_s: Mapping[str, float]


def load_paper_results(path: str | Path = "paper_results.yaml") -> dict[str, PaperNumbers]:
    """The paper's per-scenario numbers, by scenario id."""
    data = load_mapping(path)
    out: dict[str, PaperNumbers] = {}
    for key, entry in data.items():
        if not (isinstance(key, str) and key.startswith("scenario_") and isinstance(entry, dict)):
            continue
        means = next((entry[k] for k in _PAPER_MEAN_KEYS if k in entry), None)
        convs = next((entry[k] for k in _PAPER_CONVERGENCE_KEYS if k in entry), None)
        if not isinstance(means, dict) or not isinstance(convs, dict):
            raise ConfigError(f"{path}: {key} needs one of {', '.join(_PAPER_MEAN_KEYS)} and one of "
                              f"{', '.join(_PAPER_CONVERGENCE_KEYS)}, each a mapping law -> number")
        out[key[len("scenario_"):]] = PaperNumbers(
            mean_abs_error_m={k: _number(f"{path}: {key}", k, v) for k, v in means.items()},
            convergence_time_s={k: _number(f"{path}: {key}", k, v) for k, v in convs.items()})
    return out


# ============================================================================ trace reduction
def envelope(t: np.ndarray, x: np.ndarray, bucket: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t at each bucket's start, min, max) of x over consecutive buckets of ``bucket`` samples."""
    if bucket < 1:
        raise ValueError(f"bucket={bucket!r}: must be >= 1 sample")
    n = len(t)
    if n == 0:
        empty = np.empty(0)
        return empty, empty, empty
    starts = np.arange(0, n, bucket)
    return t[starts], np.minimum.reduceat(x, starts), np.maximum.reduceat(x, starts)


@dataclass
class Envelope:
    """Min/max per bucket of several signals over a time span (for plotting)."""

    t: np.ndarray
    low: dict[str, np.ndarray]
    high: dict[str, np.ndarray]
    samples_per_point: int

    @classmethod
    def of(cls, t: np.ndarray, signals: Mapping[str, np.ndarray], n_points: int | None = None,
           bucket: int | None = None) -> "Envelope":
        if bucket is None:
            bucket = max(1, int(math.ceil(len(t) / max(1, n_points or DEFAULT_FIGURE_POINTS))))
        low, high = {}, {}
        tb = np.empty(0)
        for name, x in signals.items():
            tb, low[name], high[name] = envelope(t, x, bucket)
        return cls(t=tb, low=low, high=high, samples_per_point=bucket)

    def abs_max(self, name: str) -> np.ndarray:
        """max |x| per bucket (exact: the larger of |min| and |max|)."""
        return np.maximum(np.abs(self.low[name]), np.abs(self.high[name]))


@dataclass
class FigureTraces:
    """What the figures need of one run: envelopes of the whole run and of the transient
    after activation, and a short full-rate window in steady state (chattering)."""

    overview: Envelope
    transient: Envelope
    detail: dict[str, np.ndarray]


_TRACE_SIGNALS = ("y", "y_d", "e", "e_dot", "e_ddot", "u")


def reduce_for_figures(result: SimulationResult, activation_s: float, n_points: int = DEFAULT_FIGURE_POINTS,
                       bucket: int | None = None) -> FigureTraces:
    """Reduce a full-rate run to :class:`FigureTraces` (``bucket``: samples per overview point)."""
    t = result.t
    series = result.as_dict()
    signals = {k: series[k] for k in _TRACE_SIGNALS}
    overview = Envelope.of(t, signals, n_points=n_points, bucket=bucket)
    t0 = max(0.0, activation_s - 0.05)
    mask = (t >= t0) & (t <= activation_s + TRANSIENT_WINDOW_S)
    transient = Envelope.of(t[mask], {k: v[mask] for k, v in signals.items()}, n_points=n_points)
    tau = result.settings.controller.tau_s
    length = max(DETAIL_WINDOW_S, DETAIL_MIN_SAMPLES * tau * result.settings.decimate)
    t_end = t[-1] if len(t) else 0.0
    start = min(max(activation_s + TRANSIENT_WINDOW_S, t_end / 2.0), max(0.0, t_end - length))
    dmask = (t >= start) & (t < start + length)
    detail = {k: series[k][dmask].copy() for k in ("t", "e", "e_dot", "e_ddot", "u")}
    return FigureTraces(overview=overview, transient=transient, detail=detail)


# ============================================================================ running
def solver_description(settings: SimulationSettings) -> dict[str, Any]:
    """How the plant was integrated, for every reported number."""
    n_sub = settings.n_substeps
    return {"method": "RK4 (fixed step), zero-order hold of u over each control period",
            "max_substep_s": settings.max_substep_s, "substeps_per_period": n_sub,
            "substep_s": settings.controller.tau_s / n_sub}


def solver_label(settings: SimulationSettings) -> str:
    n_sub = settings.n_substeps
    return f"RK4 {n_sub}x{settings.controller.tau_s / n_sub:.3g} s"


def finite_or_none(value: Any) -> Any:
    """inf/NaN -> None, recursively through dicts and lists (JSON-ready)."""
    if isinstance(value, dict):
        return {str(k): finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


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


def run_metrics(result: SimulationResult, scenario: Scenario, tolerance_m: float) -> dict[str, Any]:
    """The reported metric set of a run: :func:`~ehs_ros.metrics.summarize` plus the signed
    mean error, the convergence time counted from activation and at several tolerances."""
    t, e = result.t, result.e
    window = scenario.metrics_window_start_s
    act = scenario.activation_delay_s
    m = summarize(t, e, result.u, result.e_ddot, window_start_s=window, tolerance_m=tolerance_m,
                  tau_s=result.settings.controller.tau_s, activation_s=act)
    t_conv = m["convergence_time_s"]
    m["convergence_after_activation_s"] = None if t_conv is None else t_conv - act
    m["activation_delay_s"] = act
    m["mean_error_m"] = float(np.mean(e[t >= window]))       # signed: see docs/results.md
    m["convergence_time_by_tolerance_s"] = {
        f"{tol:.0e}": convergence_time(t, e, tol, act) for tol in CONVERGENCE_TOLERANCES_M}
    return finite_or_none(m)


def run_law(scenario: Scenario, law: str, tau_s: float = DEFAULT_TAU_S, *, duration_s: float | None = None,
            tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M, gains: Mapping[str, float] | None = None,
            plant: PlantParameters | None = None, max_substep_s: float = DEFAULT_MAX_SUBSTEP_S,
            figure_bucket: int | None = None, figure_points: int = DEFAULT_FIGURE_POINTS,
            progress_factory: Callable[[int, str], Any] | None = None) -> LawRun:
    """Simulate ``law`` on ``scenario`` with control period ``tau_s`` [s] (ideal derivatives,
    as in the paper), compute the metrics on every sample, keep only reduced traces.

    ``progress_factory(total_samples, label)`` may return a tqdm-like bar (or None)."""
    tau_s = check_tau(tau_s)
    tolerance_m = check_tolerance(tolerance_m)
    duration_s = scenario.check_duration(scenario.duration_s if duration_s is None else duration_s)
    if tau_s > duration_s:
        raise ConfigError(f"control period tau={tau_s!r} s: must not exceed the duration {duration_s!r} s")
    controller = ControllerSettings(law=law, gains=dict(gains or {}), tau_s=tau_s, derivative_source="ideal",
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


def run_scenario(scenario: Scenario, laws: Sequence[str], tau_s: float = DEFAULT_TAU_S, *,
                 gains: Mapping[str, Mapping[str, float]] | None = None, **kwargs: Any) -> list[LawRun]:
    """:func:`run_law` for each law, in order, one at a time (memory: one full run at once)."""
    gains = gains or {}
    return [run_law(scenario, law, tau_s, gains=gains.get(law), **kwargs) for law in laws]


# ============================================================================ tables and JSON
def reproduction_json(runs: Mapping[str, Sequence[LawRun]],
                      paper: Mapping[str, PaperNumbers] | None = None) -> dict[str, Any]:
    """``{"scenario": {"<id>": {"<law>": {metrics..., "paper": {...} | None}}}}`` (inf/NaN -> None)."""
    out: dict[str, Any] = {"scenario": {}}
    for sid, law_runs in runs.items():
        numbers = (paper or {}).get(sid)
        per_law: dict[str, Any] = {}
        for run in law_runs:
            entry = dict(run.metrics)
            if numbers is not None and run.law in numbers.mean_abs_error_m:
                entry["paper"] = {"mean_abs_error_m": numbers.mean_abs_error_m.get(run.law),
                                  "convergence_time_s": numbers.convergence_time_s.get(run.law)}
            else:
                entry["paper"] = None
            per_law[run.law] = entry
        ratios = headline_ratios({r.law: r.metrics for r in law_runs}, law_runs[0].scenario.activation_delay_s) \
            if law_runs else {}
        if "optimal_reaching" in per_law and ratios:
            per_law["optimal_reaching"]["versus"] = ratios
        out["scenario"][sid] = per_law
    return finite_or_none(out)


def _log_ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or a <= 0.0 or b <= 0.0:
        return None
    return math.log10(a / b)


def _speedup(t_other: float | None, t_or: float | None, activation_s: float) -> float | None:
    if t_other is None or t_or is None:
        return None
    d_or = t_or - activation_s
    d_other = t_other - activation_s
    if d_or <= 0.0:
        return None                      # OR on the reference from the start: no ratio
    return d_other / d_or


def headline_ratios(metrics: Mapping[str, Mapping[str, Any]], activation_s: float) -> dict[str, dict[str, Any]]:
    """OR against each other law: accuracy gain (orders of magnitude of mean |e|) and
    convergence speed-up (time from activation to convergence, other / OR)."""
    if "optimal_reaching" not in metrics:
        return {}
    ref = metrics["optimal_reaching"]
    out = {}
    for law, m in metrics.items():
        if law == "optimal_reaching":
            continue
        out[law] = {
            "accuracy_gain_orders_of_magnitude": _log_ratio(m.get("mean_abs_error_m"), ref.get("mean_abs_error_m")),
            "convergence_speedup": _speedup(m.get("convergence_time_s"), ref.get("convergence_time_s"), activation_s)}
    return out


def paper_headline_ratios(numbers: PaperNumbers, activation_s: float) -> dict[str, dict[str, Any]]:
    """:func:`headline_ratios` computed from the paper's own published numbers."""
    metrics = {law: {"mean_abs_error_m": numbers.mean_abs_error_m.get(law),
                     "convergence_time_s": numbers.convergence_time_s.get(law)}
               for law in set(numbers.mean_abs_error_m) | set(numbers.convergence_time_s)}
    return headline_ratios(metrics, activation_s)


def _fmt(value: Any, spec: str = ".3g") -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "—"
        return format(value, spec)
    return str(value)


TABLE_COLUMNS = (
    ("scenario", "scen."), ("law", "law"), ("tau_s", "τ [s]"), ("solver", "solver"),
    ("mean_abs_error_m", "mean|e| [m]"), ("paper_mean_abs_error_m", "paper mean|e| [m]"),
    ("convergence_time_s", "t_conv [s]"), ("paper_convergence_time_s", "paper t_conv [s]"),
    ("rms_error_m", "RMS e [m]"), ("var_u", "var(u) [V²]"),
    ("u_total_variation_per_s", "TV(u) [V/s]"), ("rms_e_ddot_after_convergence_m_per_s2", "RMS ë after conv [m/s²]"),
)


def comparison_rows(runs: Mapping[str, Sequence[LawRun]],
                    paper: Mapping[str, PaperNumbers] | None = None) -> list[dict[str, Any]]:
    """One row per (scenario, law): ours beside the paper's (None where it gives none)."""
    rows = []
    for sid, law_runs in runs.items():
        numbers = (paper or {}).get(sid)
        for run in law_runs:
            m = run.metrics
            rows.append({
                "scenario": sid, "law": run.law, "tau_s": run.tau_s, "solver": solver_label(run.settings),
                "mean_abs_error_m": m["mean_abs_error_m"],
                "paper_mean_abs_error_m": numbers.mean_abs_error_m.get(run.law) if numbers else None,
                "convergence_time_s": m["convergence_time_s"],
                "paper_convergence_time_s": numbers.convergence_time_s.get(run.law) if numbers else None,
                "rms_error_m": m["rms_error_m"], "var_u": m["var_u"],
                "u_total_variation_per_s": m["u_total_variation_per_s"],
                "rms_e_ddot_after_convergence_m_per_s2": m.get("rms_e_ddot_after_convergence_m_per_s2"),
                "window_start_s": m["window_start_s"], "tolerance_m": m["convergence_tolerance_m"],
            })
    return rows


def format_tau(tau_s: float) -> str:
    """A period in the tables' style: 1e-05, 5.3e-06 (no trailing zeros)."""
    mantissa, exponent = f"{tau_s:.3e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{exponent}"


def _row_cells(row: Mapping[str, Any]) -> list[str]:
    cells = []
    for key, _ in TABLE_COLUMNS:
        value = row[key]
        if isinstance(value, str):
            cells.append(value)
        elif key == "tau_s":
            cells.append(format_tau(value))
        else:
            cells.append(_fmt(value))
    return cells


def _md(text: str) -> str:
    """A Markdown table cell: a literal '|' (as in mean|e|) must be escaped."""
    return text.replace("|", "\\|")


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The comparison as a Markdown table with a note on windows and tolerance."""
    head = "| " + " | ".join(_md(h) for _, h in TABLE_COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|"
    lines = [head, sep] + ["| " + " | ".join(_md(c) for c in _row_cells(r)) + " |" for r in rows]
    notes = sorted({(r["scenario"], r["window_start_s"], r["tolerance_m"]) for r in rows})
    for sid, window, tol in notes:
        lines.append("")
        lines.append(f"Scenario {sid}: mean|e|, RMS e, var(u) and TV(u) over t >= {window:g} s; t_conv = first "
                     f"time after activation from which |e| < {tol:g} m to the end (absolute time); RMS ë over "
                     f"t >= t_conv. Solver 'RK4 n x h': n fixed RK4 substeps of h seconds per control period.")
    return "\n".join(lines) + "\n"


def text_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The comparison as fixed-width text for the terminal."""
    header = [h for _, h in TABLE_COLUMNS]
    body = [_row_cells(r) for r in rows]
    widths = [max(len(header[i]), *(len(b[i]) for b in body)) for i in range(len(header))]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    lines = [fmt.format(*header), fmt.format(*("-" * w for w in widths))] + [fmt.format(*b) for b in body]
    return "\n".join(lines) + "\n"


def claims_markdown(runs: Mapping[str, Sequence[LawRun]], paper: Mapping[str, PaperNumbers]) -> str:
    """The paper's headline claims (7/8 orders of magnitude, 16.6x/10.2x faster convergence)
    next to what the paper's own numbers give and what ours give."""
    lines = ["| scenario | OR versus | accuracy gain, paper's numbers [orders] | ours [orders] | "
             "speed-up, paper's numbers | ours |", "|---|---|---|---|---|---|"]
    for sid, law_runs in runs.items():
        if not law_runs:
            continue
        act = law_runs[0].scenario.activation_delay_s
        ours = headline_ratios({r.law: r.metrics for r in law_runs}, act)
        theirs = paper_headline_ratios(paper[sid], act) if sid in paper else {}
        for law, r in ours.items():
            p = theirs.get(law, {})
            lines.append(f"| {sid} | {law} | {_fmt(p.get('accuracy_gain_orders_of_magnitude'), '.2f')} | "
                         f"{_fmt(r['accuracy_gain_orders_of_magnitude'], '.2f')} | "
                         f"{_fmt(p.get('convergence_speedup'), '.3g')} | {_fmt(r['convergence_speedup'], '.3g')} |")
    lines.append("")
    lines.append("Accuracy gain = log10(mean|e| of the law / mean|e| of OR). Speed-up = (t_conv - t_activation) of "
                 "the law / that of OR; none when OR starts converged (scenario 1). The paper states 7 and 8 orders "
                 "and 16.6x and 10.2x.")
    return "\n".join(lines) + "\n"


# ============================================================================ the sweep
@dataclass(frozen=True)
class SlopeFit:
    """log10(err) = slope*log10(tau) + intercept, fitted on ``taus_s`` (least squares)."""

    slope: float
    intercept: float
    taus_s: tuple[float, ...]

    def predict(self, tau_s: np.ndarray | float) -> np.ndarray:
        return 10.0 ** (self.intercept + self.slope * np.log10(tau_s))


def fit_loglog_slope(taus_s: Sequence[float], errors_m: Sequence[float | None],
                     max_error_m: float | None = None) -> SlopeFit | None:
    """Least-squares slope of log10(error) on log10(tau) over the points with a finite
    positive error (below ``max_error_m`` if given); None with fewer than two such points."""
    pts = [(t, e) for t, e in zip(taus_s, errors_m)
           if e is not None and math.isfinite(e) and e > 0.0 and (max_error_m is None or e <= max_error_m)]
    if len({t for t, _ in pts}) < 2:
        return None
    x = np.log10([t for t, _ in pts])
    y = np.log10([e for _, e in pts])
    slope, intercept = np.polyfit(x, y, 1)
    return SlopeFit(slope=float(slope), intercept=float(intercept), taus_s=tuple(t for t, _ in pts))


@dataclass
class LawSweep:
    """One law across control periods: steady-state sup|e| and mean|e| [m] per tau."""

    law: str
    label: str
    taus_s: list[float]
    sup_abs_error_m: list[float | None]
    mean_abs_error_m: list[float | None]
    wall_time_s: list[float]
    fit: SlopeFit | None = None
    fit_all: SlopeFit | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        def fit_dict(f: SlopeFit | None) -> dict[str, Any] | None:
            return None if f is None else {"slope": f.slope, "intercept_log10": f.intercept, "taus_s": list(f.taus_s)}
        return finite_or_none({
            "label": self.label, "tau_s": self.taus_s, "sup_abs_error_m": self.sup_abs_error_m,
            "mean_abs_error_m": self.mean_abs_error_m, "wall_time_s": self.wall_time_s,
            "slope": None if self.fit is None else self.fit.slope, "fit": fit_dict(self.fit),
            "fit_all_points": fit_dict(self.fit_all), **self.extra})


def steady_state_errors(t: np.ndarray, e: np.ndarray, window_start_s: float) -> tuple[float, float]:
    """(sup|e|, mean|e|) [m] over t >= window_start_s."""
    return max_abs(t, e, window_start_s), mean_abs_error(t, e, window_start_s)


def sweep_law(scenario: Scenario, law: str, taus_s: Sequence[float], *, duration_s: float = DEFAULT_SWEEP_DURATION_S,
              window_start_s: float = DEFAULT_SWEEP_WINDOW_START_S, gains: Mapping[str, float] | None = None,
              plant: PlantParameters | None = None, max_substep_s: float = DEFAULT_MAX_SUBSTEP_S,
              fit_max_error_m: float | None = DEFAULT_FIT_MAX_ERROR_M,
              on_run: Callable[[int], None] | None = None) -> LawSweep:
    """``law`` on ``scenario`` for each tau; steady state = t >= window_start_s."""
    check_sweep_window(duration_s, window_start_s, scenario.activation_delay_s)
    plant = plant or PlantParameters.from_yaml()
    sweep = LawSweep(law=law, label=law, taus_s=[], sup_abs_error_m=[], mean_abs_error_m=[], wall_time_s=[])
    for tau in taus_s:
        tau = check_tau(tau)
        controller = ControllerSettings(law=law, gains=dict(gains or {}), tau_s=tau, reference=scenario.reference,
                                        activation_delay_s=scenario.activation_delay_s)
        settings = SimulationSettings(controller=controller, plant=plant, duration_s=duration_s,
                                      max_substep_s=max_substep_s)
        result = simulate(settings)
        sup, mean = steady_state_errors(result.t, result.e, window_start_s)
        sweep.taus_s.append(tau)
        sweep.sup_abs_error_m.append(sup)
        sweep.mean_abs_error_m.append(mean)
        sweep.wall_time_s.append(result.wall_time_s)
        del result
        if on_run is not None:
            on_run(settings.n_steps)
    sweep.fit = fit_loglog_slope(sweep.taus_s, sweep.sup_abs_error_m, fit_max_error_m)
    sweep.fit_all = fit_loglog_slope(sweep.taus_s, sweep.sup_abs_error_m, None)
    sweep.extra = {"scenario": scenario.id, "duration_s": duration_s, "window_start_s": window_start_s,
                   "fit_max_error_m": fit_max_error_m, "solver_max_substep_s": max_substep_s}
    return sweep


def sweep_chain(taus_s: Sequence[float], *, gains: Mapping[str, float] | None = None,
                initial_error_m: float = CHAIN_INITIAL_ERROR_M, duration_s: float = CHAIN_DURATION_S,
                window_start_s: float = CHAIN_WINDOW_START_S) -> LawSweep:
    """The optimal-reaching law on its nominal triple integrator e''' = alpha_r*U/alpha
    (exact ZOH), from rest at e = initial_error_m; sup|e| after arrival, per tau.
    Theory (laws.md): |e| <= a0*tau^3 with a0 ~ 50*alpha_r, i.e. slope 3."""
    check_sweep_window(duration_s, window_start_s, 0.0)
    resolved = get_law("optimal_reaching").resolve(gains)
    alpha_r = resolved["alpha"] * resolved["Km"] - resolved["C"]
    sweep = LawSweep(law="optimal_reaching", label="optimal_reaching, nominal chain",
                     taus_s=[], sup_abs_error_m=[], mean_abs_error_m=[], wall_time_s=[])
    for tau in taus_s:
        tau = check_tau(tau)
        start = time.perf_counter()
        rows = simulate_chain("optimal_reaching", resolved, (initial_error_m, 0.0, 0.0), tau, duration_s)
        sup, mean = steady_state_errors(rows[:, 0], rows[:, 1], window_start_s)
        sweep.taus_s.append(tau)
        sweep.sup_abs_error_m.append(sup)
        sweep.mean_abs_error_m.append(mean)
        sweep.wall_time_s.append(time.perf_counter() - start)
    sweep.fit = fit_loglog_slope(sweep.taus_s, sweep.sup_abs_error_m)
    sweep.fit_all = sweep.fit
    sweep.extra = {"alpha_r_m_per_s3": alpha_r, "initial_error_m": initial_error_m, "duration_s": duration_s,
                   "window_start_s": window_start_s,
                   "a0_over_alpha_r": [None if s is None or s <= 0 else s / (alpha_r * t ** 3)
                                       for t, s in zip(sweep.taus_s, sweep.sup_abs_error_m)]}
    return sweep


def check_sweep_window(duration_s: float, window_start_s: float, activation_s: float) -> None:
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0.0):
        raise ConfigError(f"duration={duration_s!r} s: must be a positive finite number of seconds")
    if not (isinstance(window_start_s, (int, float)) and math.isfinite(window_start_s)
            and activation_s <= window_start_s < duration_s):
        raise ConfigError(f"steady-state window start={window_start_s!r} s: must lie in "
                          f"[{activation_s:g} s (activation), {duration_s:g} s (duration))")


def sweep_markdown(sweeps: Sequence[LawSweep]) -> str:
    """sup|e| per tau and law, and each law's fitted slope."""
    taus = sorted({t for s in sweeps for t in s.taus_s})
    head = "| τ [s] | " + " | ".join(f"{s.label} sup\\|e\\| [m] | mean\\|e\\| [m]" for s in sweeps) + " |"
    sep = "|---|" + "|".join("---|---" for _ in sweeps) + "|"
    lines = [head, sep]
    for tau in taus:
        cells = []
        for s in sweeps:
            if tau in s.taus_s:
                i = s.taus_s.index(tau)
                cells += [_fmt(s.sup_abs_error_m[i]), _fmt(s.mean_abs_error_m[i])]
            else:
                cells += ["—", "—"]
        lines.append(f"| {format_tau(tau)} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| law | slope of log sup\\|e\\| vs log τ | fitted on τ [s] | slope on all points |")
    lines.append("|---|---|---|---|")
    for s in sweeps:
        fit_taus = "—" if s.fit is None else ", ".join(format_tau(t) for t in s.fit.taus_s)
        lines.append(f"| {s.label} | {_fmt(None if s.fit is None else s.fit.slope, '.2f')} | {fit_taus} | "
                     f"{_fmt(None if s.fit_all is None else s.fit_all.slope, '.2f')} |")
    return "\n".join(lines) + "\n"
