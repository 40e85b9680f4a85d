"""Campaign specification: what a robustness campaign varies, how, and what counts as a pass.

A spec is a YAML mapping (example: msgs_config/campaign.example.yaml)::

    name: robustness            # optional, names the output directory
    seed: 1                     # required with monte_carlo: the draws are reproducible
    laws: [levant, optimal_reaching]      # axis (a name or a list)
    scenario: [1, 2]            # axis: ids of msgs_config/scenarios.yaml
    tau_s: [1e-5, 1e-4]         # axis: control periods [s]
    derivative_source: ideal    # axis: ideal | model | differentiator
    duration_s: 2.0             # optional: shorter than the scenario's own
    tolerance_m: 1e-4           # convergence tolerance on |e| [m]
    max_substep_s: 1e-5         # largest RK4 substep of the plant [s]
    u_max_V: 100                # valve limit: the controller output clamp [V] (optional)
    plant_file: plant_table1.yaml
    gains:                      # fixed gains per law (over msgs_config/controllers.yaml)
      levant: {jerk_scale: 1.0}
    grid:                       # more axes: "<law>.<gain>" or a plant parameter, value lists
      levant.beta2: [10, 20]
      Ps: [12e6, 14e6]
    monte_carlo:                # `samples` plant draws, each run on every grid point
      samples: 100
      parameters:
        Be: {distribution: uniform, relative: 0.2}          # nominal * U(0.8, 1.2)
        m:  {distribution: normal, relative_std: 0.1}       # nominal * N(1, 0.1)
        Ps: {distribution: uniform, low: 12e6, high: 15e6}  # absolute
        d1_amplitude: {distribution: normal, std: 5.0, min: 0.0}   # mean = nominal, clipped
    criteria:                   # all optional; a run passes when it meets every one given
      converged_within_s: 0.3   # convergence (|e| < tolerance_m) within this after activation
      max_error_after_convergence_m: 1e-4   # sup|e| from the convergence deadline on
      no_end_stop: true         # the piston never touches a stroke end
      max_abs_u_V: 100          # |u| never above this
    report: {worst: 10, metric: mean_abs_error_m}

Plant parameters are named by their PlantParameters field (``beta_e_Pa``...) or a short
alias (:data:`PLANT_ALIASES`: Be, Ct, m, kt, Ps, V01, V02, the disturbance and the initial
state). The Monte Carlo draw of sample i uses ``numpy.random.default_rng([seed, i])``, so the
draws do not depend on how many samples there are: extending ``samples`` keeps the earlier
runs (and their cached results). Every run is built and validated here, before anything runs;
a bad key is refused naming it and what is allowed.

The criterion ``max_error_after_convergence_m`` bounds sup |e| from the convergence deadline
on (activation + ``converged_within_s``; without that criterion, from the scenario's metrics
window start): the outcome ``max_abs_error_steady_m``. (The core's
``max_abs_error_after_convergence_m`` starts at the last sample above the tolerance, so it
is always just below the tolerance and cannot discriminate.)
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import numpy as np

from ..config import ConfigError, load_mapping
from ..control import DERIVATIVE_SOURCES, ControllerSettings, Reference
from ..laws import get_law, law_names
from ..model import PlantParameters
from ..simulator import SimulationSettings
from ..validation import STUDY_SAMPLING_PERIOD_S, ControlPeriod, check_name, check_number, check_period

PLANT_ALIASES = {
    "Be": "beta_e_Pa", "beta_e": "beta_e_Pa", "Ct": "Ct_m3_per_s_Pa", "m": "m_kg",
    "kt": "kt_m3_per_s_V_sqrtPa", "Ps": "Ps_Pa", "Pr": "Pr_Pa", "b": "b_Ns_per_m",
    "V01": "V01_m3", "V02": "V02_m3", "A1": "A1_m2", "A2": "A2_m2", "load_force": "load_force_N",
    "d1_amplitude": "d1_amplitude_m_per_s2", "d1_frequency": "d1_frequency_rad_per_s",
    "d2_amplitude": "d2_amplitude_N_per_s", "d2_frequency": "d2_frequency_rad_per_s",
    "y0": "y0_m", "v0": "v0_m_per_s", "P1_0": "P1_0_Pa", "P2_0": "P2_0_Pa",
}
PLANT_FIELDS = tuple(f.name for f in fields(PlantParameters))
TOP_KEYS = ("name", "seed", "laws", "scenario", "tau_s", "derivative_source", "duration_s", "tolerance_m",
            "max_substep_s", "u_max_V", "plant_file", "gains", "grid", "monte_carlo", "criteria", "report")
CRITERIA_KEYS = ("converged_within_s", "max_error_after_convergence_m", "no_end_stop", "max_abs_u_V")
DISTRIBUTIONS = ("uniform", "normal")
REPORT_KEYS = ("worst", "metric")
DEFAULT_REPORT_METRIC = "mean_abs_error_m"
# Bumped when a run's outcome for the same configuration changes meaning (cache key).
RESULT_SCHEMA = 1


def _where(source: str, key: str) -> str:
    return f"{source}: {key}"


def _as_list(value: Any) -> list[Any]:
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _number(source: str, key: str, value: Any, *, positive: bool = False, minimum: float | None = None) -> float:
    return check_number(_where(source, key), value, minimum=0.0 if positive else minimum, min_open=positive)


def plant_field(source: str, key: str, name: str) -> str:
    """The PlantParameters field for ``name`` (a field name or an alias), else ConfigError."""
    if name in PLANT_FIELDS:
        return name
    if name in PLANT_ALIASES:
        return PLANT_ALIASES[name]
    raise ConfigError(f"{_where(source, key)}: unknown plant parameter {name!r}; allowed: "
                      f"{', '.join(PLANT_ALIASES)} or a field of PlantParameters ({', '.join(PLANT_FIELDS)})")


@dataclass(frozen=True)
class Distribution:
    """One uncertain plant parameter: uniform or normal, absolute or relative to the nominal."""

    parameter: str          # PlantParameters field
    kind: str               # uniform | normal
    low: float | None = None
    high: float | None = None
    relative: float | None = None        # uniform: nominal * U(1 - r, 1 + r)
    mean: float | None = None            # normal: default the nominal value
    std: float | None = None
    relative_std: float | None = None    # normal: nominal * N(1, r)
    minimum: float | None = None         # optional clip of the draw
    maximum: float | None = None

    def draw(self, rng: np.random.Generator, nominal: float) -> float:
        if self.kind == "uniform":
            if self.relative is not None:
                lo, hi = nominal * (1.0 - self.relative), nominal * (1.0 + self.relative)
                lo, hi = min(lo, hi), max(lo, hi)
            else:
                assert self.low is not None and self.high is not None  # _distribution checked: low and high
                lo, hi = self.low, self.high
            value = float(rng.uniform(lo, hi))
        else:
            if self.relative_std is not None:
                value = nominal * (1.0 + self.relative_std * float(rng.standard_normal()))
            else:
                mean = nominal if self.mean is None else self.mean
                assert self.std is not None  # _distribution checked: std or relative_std
                value = mean + self.std * float(rng.standard_normal())
        if self.minimum is not None:
            value = max(value, self.minimum)
        if self.maximum is not None:
            value = min(value, self.maximum)
        return value


def _distribution(source: str, key: str, parameter: str, entry: Any) -> Distribution:
    if not isinstance(entry, dict):
        raise ConfigError(f"{_where(source, key)}: must be a mapping like {{distribution: uniform, relative: 0.1}}")
    kind = entry.get("distribution")
    if kind not in DISTRIBUTIONS:
        raise ConfigError(f"{_where(source, key + '.distribution')}={kind!r}: allowed: {', '.join(DISTRIBUTIONS)}")
    allowed = {"uniform": ("distribution", "low", "high", "relative", "min", "max"),
               "normal": ("distribution", "mean", "std", "relative_std", "min", "max")}[kind]
    for k in entry:
        if k not in allowed:
            raise ConfigError(f"{_where(source, key)}: unknown key {k!r} for a {kind} distribution; "
                              f"allowed: {', '.join(allowed)}")
    values = {k: _number(source, f"{key}.{k}", v) for k, v in entry.items() if k != "distribution"}
    lo, hi = values.get("min"), values.get("max")
    if lo is not None and hi is not None and lo > hi:
        raise ConfigError(f"{_where(source, key + '.min')}={lo!r}: must be <= max={hi!r}")
    if kind == "uniform":
        if "relative" in values:
            if "low" in values or "high" in values:
                raise ConfigError(f"{_where(source, key)}: give either relative or low/high, not both")
            if not values["relative"] >= 0.0:
                raise ConfigError(f"{_where(source, key + '.relative')}={values['relative']!r}: must be >= 0")
            return Distribution(parameter, kind, relative=values["relative"], minimum=lo, maximum=hi)
        if "low" not in values or "high" not in values:
            raise ConfigError(f"{_where(source, key)}: a uniform distribution needs relative, or low and high")
        if values["low"] > values["high"]:
            raise ConfigError(f"{_where(source, key + '.low')}={values['low']!r}: must be <= high={values['high']!r}")
        return Distribution(parameter, kind, low=values["low"], high=values["high"], minimum=lo, maximum=hi)
    if "relative_std" in values:
        if "std" in values or "mean" in values:
            raise ConfigError(f"{_where(source, key)}: give either relative_std or mean/std, not both")
        if values["relative_std"] < 0.0:
            raise ConfigError(f"{_where(source, key + '.relative_std')}={values['relative_std']!r}: must be >= 0")
        return Distribution(parameter, kind, relative_std=values["relative_std"], minimum=lo, maximum=hi)
    if "std" not in values:
        raise ConfigError(f"{_where(source, key)}: a normal distribution needs std (absolute) or relative_std")
    if values["std"] < 0.0:
        raise ConfigError(f"{_where(source, key + '.std')}={values['std']!r}: must be >= 0")
    return Distribution(parameter, kind, mean=values.get("mean"), std=values["std"], minimum=lo, maximum=hi)


@dataclass(frozen=True)
class Criteria:
    """Pass/fail of a run; None = not checked."""

    converged_within_s: float | None = None
    max_error_after_convergence_m: float | None = None
    no_end_stop: bool = False
    max_abs_u_V: float | None = None

    def evaluate(self, row: Mapping[str, Any]) -> dict[str, bool]:
        """``pass_<criterion>`` flags and ``passed`` (all of them) for a result row."""
        flags: dict[str, bool] = {}
        if row.get("error"):
            flags = {f"pass_{k}": False for k in self.checked()}
            flags["passed"] = False
            return flags
        if self.converged_within_s is not None:
            t = row.get("convergence_after_activation_s")
            flags["pass_converged_within_s"] = t is not None and t <= self.converged_within_s
        if self.max_error_after_convergence_m is not None:
            v = row.get("max_abs_error_steady_m")
            flags["pass_max_error_after_convergence_m"] = v is not None and v <= self.max_error_after_convergence_m
        if self.no_end_stop:
            flags["pass_no_end_stop"] = row.get("end_stop_samples") == 0
        if self.max_abs_u_V is not None:
            v = row.get("max_abs_u_V")
            flags["pass_max_abs_u_V"] = v is not None and v <= self.max_abs_u_V
        flags["passed"] = all(flags.values())
        return flags

    def checked(self) -> list[str]:
        out = []
        if self.converged_within_s is not None:
            out.append("converged_within_s")
        if self.max_error_after_convergence_m is not None:
            out.append("max_error_after_convergence_m")
        if self.no_end_stop:
            out.append("no_end_stop")
        if self.max_abs_u_V is not None:
            out.append("max_abs_u_V")
        return out

    def describe(self) -> str:
        parts = []
        if self.converged_within_s is not None:
            parts.append(f"converged (|e| < tol) within {self.converged_within_s:g} s of activation")
        if self.max_error_after_convergence_m is not None:
            parts.append(f"sup|e| <= {self.max_error_after_convergence_m:g} m from "
                         + ("the convergence deadline on" if self.converged_within_s is not None
                            else "the metrics window start on"))
        if self.no_end_stop:
            parts.append("no end-stop contact")
        if self.max_abs_u_V is not None:
            parts.append(f"|u| <= {self.max_abs_u_V:g} V")
        return "; ".join(parts) or "none (every completed run passes)"


@dataclass(frozen=True)
class Run:
    """One closed-loop run of a campaign: a JSON-able configuration and where it came from."""

    config: dict[str, Any]
    grid_point: int
    mc_sample: int | None
    hash: str = ""

    def label(self) -> dict[str, Any]:
        return {"hash": self.hash, "grid_point": self.grid_point, "mc_sample": self.mc_sample}


@dataclass
class CampaignSpec:
    """A validated spec and its expansion into runs."""

    source: str
    name: str
    runs: list[Run]
    criteria: Criteria
    uncertain: list[str]                       # plant fields varied (grid or Monte Carlo)
    axes: list[str]                            # grid axes (law, scenario, tau_s, ...)
    report_worst: int = 10
    report_metric: str = DEFAULT_REPORT_METRIC
    raw: dict[str, Any] = field(default_factory=dict)

    def by_hash(self, prefix: str) -> Run:
        found = [r for r in self.runs if r.hash.startswith(prefix)]
        if not found:
            raise ConfigError(f"--only {prefix!r}: no run of {self.source} has that hash")
        if len({r.hash for r in found}) > 1:
            raise ConfigError(f"--only {prefix!r}: ambiguous, {len(found)} runs start with it; give more digits")
        return found[0]


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def run_hash(config: Mapping[str, Any], fingerprint: str) -> str:
    """sha256 of the run's configuration, the core's source fingerprint and RESULT_SCHEMA."""
    text = canonical_json({"config": config, "core": fingerprint, "schema": RESULT_SCHEMA})
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def build_settings(config: Mapping[str, Any], period: ControlPeriod | None = None) -> SimulationSettings:
    """The simulator settings of one run configuration (ConfigError if invalid). ``period``:
    the run's control period already checked (the spec's); None: checked from ``config["tau_s"]``
    (a configuration read back, e.g. in a worker)."""
    ref = config["reference"]
    if period is None:
        period = check_period(config["tau_s"], tau_name="tau_s")
    ctrl = ControllerSettings(law=config["law"], gains=dict(config["gains"]), period=period,
                              derivative_source=config["derivative_source"],
                              reference=Reference(ref["amplitude_m"], ref["frequency_rad_per_s"], ref["offset_m"]),
                              activation_delay_s=config["activation_delay_s"], u_max_V=config["u_max_V"])
    return SimulationSettings(controller=ctrl, plant=PlantParameters.from_mapping(config["plant"]),
                              duration_s=config["duration_s"], max_substep_s=config["max_substep_s"])


def load_spec(path: str | Path, fingerprint: str = "") -> CampaignSpec:
    """Read and validate a campaign spec; every run is built and checked before returning."""
    source = str(path)
    if not Path(path).is_file():
        raise ConfigError(f"campaign spec {source!r}: no such file")
    data = load_mapping(path)
    return parse_spec(data, source, fingerprint)


def parse_spec(data: Mapping[str, Any], source: str = "spec", fingerprint: str = "") -> CampaignSpec:
    from ..reproduction import load_law_gains, load_scenarios

    for key in data:
        if key not in TOP_KEYS:
            raise ConfigError(f"{source}: unknown key {key!r}; allowed keys: {', '.join(TOP_KEYS)}")
    if "laws" not in data:
        raise ConfigError(f"{source}: missing key 'laws' (a law name or a list of them: {', '.join(law_names())})")
    name = check_name(_where(source, "name"), str(data["name"]) if data.get("name") is not None
                      else Path(source).stem)   # it names out/campaign/<name>: one plain component
    laws = _as_list(data["laws"])
    if not laws:
        raise ConfigError(f"{source}: laws: give at least one law")
    for law in laws:
        if not isinstance(law, str) or law not in law_names():
            raise ConfigError(f"{source}: laws: unknown law {law!r}; allowed: {', '.join(law_names())}")
    if len(set(laws)) != len(laws):
        raise ConfigError(f"{source}: laws: a law is listed twice")

    scenarios = load_scenarios()
    scenario_ids = [str(s) for s in _as_list(data.get("scenario", 1))]
    for sid in scenario_ids:
        if sid not in scenarios:
            raise ConfigError(f"{source}: scenario={sid!r} unknown; allowed: {', '.join(sorted(scenarios))}")
    taus = []
    for tau in _as_list(data.get("tau_s", STUDY_SAMPLING_PERIOD_S)):
        taus.append(check_period(tau, tau_name=_where(source, "tau_s")))
    sources = _as_list(data.get("derivative_source", "ideal"))
    for s in sources:
        if s not in DERIVATIVE_SOURCES:
            raise ConfigError(f"{source}: derivative_source={s!r}: allowed: {', '.join(DERIVATIVE_SOURCES)}")
    duration = data.get("duration_s")
    if duration is not None:
        duration = _number(source, "duration_s", duration, positive=True)
    tolerance = _number(source, "tolerance_m", data.get("tolerance_m", 1e-4), positive=True)
    max_substep = _number(source, "max_substep_s", data.get("max_substep_s", 1e-5), positive=True)
    u_max = data.get("u_max_V")
    if u_max is not None:
        u_max = _number(source, "u_max_V", u_max, positive=True)
    plant_file = data.get("plant_file", "plant_table1.yaml")
    try:
        nominal = PlantParameters.from_yaml(plant_file)
    except ConfigError as exc:
        raise ConfigError(f"{source}: plant_file: {exc}") from None
    nominal_values = nominal.as_dict()
    p1, p2 = nominal.initial_pressures()
    nominal_values_filled = dict(nominal_values, P1_0_Pa=p1, P2_0_Pa=p2)

    # fixed gains per law
    gains_entry = data.get("gains") or {}
    if not isinstance(gains_entry, dict):
        raise ConfigError(f"{source}: gains: must be a mapping law -> {{gain: value}}")
    base_gains = load_law_gains(laws)
    for law, values in gains_entry.items():
        if law not in laws:
            raise ConfigError(f"{source}: gains.{law}: not one of this campaign's laws ({', '.join(laws)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: gains.{law}: must be a mapping of gain names to numbers")
        try:
            base_gains[law] = get_law(law).resolve({**base_gains[law], **values})
        except ConfigError as exc:
            raise ConfigError(f"{source}: gains.{law}: {exc}") from None

    # grid axes
    grid = data.get("grid") or {}
    if not isinstance(grid, dict):
        raise ConfigError(f"{source}: grid: must be a mapping of axis -> list of values")
    gain_axes: dict[str, list[tuple[str, list[float]]]] = {law: [] for law in laws}
    plant_axes: list[tuple[str, list[float]]] = []
    for key, values in grid.items():
        values = _as_list(values)
        if not values:
            raise ConfigError(f"{source}: grid.{key}: give at least one value")
        nums = [_number(source, f"grid.{key}", v) for v in values]
        if "." in str(key):
            law, gain = str(key).split(".", 1)
            if law not in laws:
                raise ConfigError(f"{source}: grid.{key}: law {law!r} is not one of this campaign's laws "
                                  f"({', '.join(laws)})")
            allowed = [p.name for p in get_law(law).parameters]
            if gain not in allowed:
                raise ConfigError(
                    f"{source}: grid.{key}: unknown gain {gain!r} of {law}; allowed: {', '.join(allowed)}")
            gain_axes[law].append((gain, nums))
        else:
            plant_axes.append((plant_field(source, f"grid.{key}", str(key)), nums))

    # Monte Carlo
    mc = data.get("monte_carlo")
    distributions: list[Distribution] = []
    samples = 0
    seed = data.get("seed")
    if mc is not None:
        if not isinstance(mc, dict):
            raise ConfigError(f"{source}: monte_carlo: must be a mapping with samples and parameters")
        for k in mc:
            if k not in ("samples", "parameters"):
                raise ConfigError(f"{source}: monte_carlo: unknown key {k!r}; allowed: samples, parameters")
        n_samples = mc.get("samples")
        if isinstance(n_samples, bool) or not isinstance(n_samples, int) or n_samples < 1:
            raise ConfigError(f"{source}: monte_carlo.samples={n_samples!r}: must be an integer >= 1")
        samples = n_samples
        params = mc.get("parameters")
        if not isinstance(params, dict) or not params:
            raise ConfigError(f"{source}: monte_carlo.parameters: give at least one uncertain plant parameter")
        for key, entry in params.items():
            fname = plant_field(source, f"monte_carlo.parameters.{key}", str(key))
            if fname in [d.parameter for d in distributions]:
                raise ConfigError(f"{source}: monte_carlo.parameters.{key}: {fname} given twice")
            if fname in [a for a, _ in plant_axes]:
                raise ConfigError(f"{source}: monte_carlo.parameters.{key}: {fname} is also a grid axis")
            distributions.append(_distribution(source, f"monte_carlo.parameters.{key}", fname, entry))
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{source}: seed={seed!r}: a Monte Carlo campaign needs an integer seed >= 0")
    elif seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ConfigError(f"{source}: seed={seed!r}: must be an integer >= 0")

    criteria_entry = data.get("criteria") or {}
    if not isinstance(criteria_entry, dict):
        raise ConfigError(f"{source}: criteria: must be a mapping; allowed keys: {', '.join(CRITERIA_KEYS)}")
    for k in criteria_entry:
        if k not in CRITERIA_KEYS:
            raise ConfigError(f"{source}: criteria: unknown key {k!r}; allowed keys: {', '.join(CRITERIA_KEYS)}")
    no_end = criteria_entry.get("no_end_stop", False)
    if not isinstance(no_end, bool):
        raise ConfigError(f"{source}: criteria.no_end_stop={no_end!r}: must be true or false")
    criteria = Criteria(
        converged_within_s=None if criteria_entry.get("converged_within_s") is None else
        _number(source, "criteria.converged_within_s", criteria_entry["converged_within_s"], minimum=0.0),
        max_error_after_convergence_m=None if criteria_entry.get("max_error_after_convergence_m") is None else
        _number(source, "criteria.max_error_after_convergence_m", criteria_entry["max_error_after_convergence_m"],
                positive=True),
        no_end_stop=no_end,
        max_abs_u_V=None if criteria_entry.get("max_abs_u_V") is None else
        _number(source, "criteria.max_abs_u_V", criteria_entry["max_abs_u_V"], positive=True))

    report = data.get("report") or {}
    if not isinstance(report, dict):
        raise ConfigError(f"{source}: report: must be a mapping; allowed keys: {', '.join(REPORT_KEYS)}")
    for k in report:
        if k not in REPORT_KEYS:
            raise ConfigError(f"{source}: report: unknown key {k!r}; allowed keys: {', '.join(REPORT_KEYS)}")
    worst = report.get("worst", 10)
    if isinstance(worst, bool) or not isinstance(worst, int) or worst < 0:
        raise ConfigError(f"{source}: report.worst={worst!r}: must be an integer >= 0")
    from .runner import METRIC_NAMES
    metric = report.get("metric", DEFAULT_REPORT_METRIC)
    if metric not in METRIC_NAMES:
        raise ConfigError(f"{source}: report.metric={metric!r}: allowed: {', '.join(METRIC_NAMES)}")

    # Monte Carlo draws (client side, by sample index)
    draws: list[dict[str, float]] = []
    for sample in range(samples):    # samples > 0: seed is an integer (checked above)
        rng = np.random.default_rng([int(seed or 0), sample])
        draws.append({d.parameter: d.draw(rng, nominal_values_filled[d.parameter]) for d in distributions})

    runs: list[Run] = []
    grid_point = 0
    plant_names = [a for a, _ in plant_axes]
    plant_values = list(itertools.product(*[v for _, v in plant_axes])) or [()]
    for law in laws:
        g_names = [g for g, _ in gain_axes[law]]
        g_values = list(itertools.product(*[v for _, v in gain_axes[law]])) or [()]
        for sid, tau, dsrc, gv, pv in itertools.product(scenario_ids, taus, sources, g_values, plant_values):
            scenario = scenarios[sid]
            try:
                dur = scenario.check_duration(scenario.duration_s if duration is None else duration)
            except ConfigError as exc:
                raise ConfigError(f"{source}: duration_s: {exc}") from None
            if tau.tau_s > dur:
                raise ConfigError(f"{source}: tau_s={tau.tau_s!r}: exceeds the duration {dur!r} s")
            try:
                gains = get_law(law).resolve({**base_gains[law], **dict(zip(g_names, gv))})
            except ConfigError as exc:
                raise ConfigError(f"{source}: grid: {exc}") from None
            plant_base = dict(nominal_values, **dict(zip(plant_names, pv)))
            for i, draw in (enumerate(draws) if draws else [(None, {})]):
                plant = dict(plant_base, **draw)
                if ("P1_0_Pa" in draw or "P2_0_Pa" in draw or "P1_0_Pa" in plant_names
                        or "P2_0_Pa" in plant_names):
                    for pn, pval in (("P1_0_Pa", p1), ("P2_0_Pa", p2)):
                        if plant[pn] is None:
                            plant[pn] = pval
                config = {
                    "law": law, "gains": gains, "scenario": sid, "tau_s": tau.tau_s, "derivative_source": dsrc,
                    "reference": {"amplitude_m": scenario.reference.amplitude_m,
                                  "frequency_rad_per_s": scenario.reference.frequency_rad_per_s,
                                  "offset_m": scenario.reference.offset_m},
                    "activation_delay_s": scenario.activation_delay_s, "duration_s": dur,
                    "window_start_s": scenario.metrics_window_start_s, "tolerance_m": tolerance,
                    "max_substep_s": max_substep, "u_max_V": u_max, "plant": plant,
                    "steady_state_from_s": (scenario.activation_delay_s + criteria.converged_within_s
                                            if criteria.converged_within_s is not None
                                            else scenario.metrics_window_start_s),
                }
                try:
                    build_settings(config, tau)
                except ConfigError as exc:
                    where = f"monte_carlo sample {i}" if i is not None else "grid"
                    raise ConfigError(f"{source}: {where} ({law}, scenario {sid}): {exc}; narrow the "
                                      "distribution or clip it with min/max") from None
                runs.append(Run(config=config, grid_point=grid_point, mc_sample=i,
                                hash=run_hash(config, fingerprint)))
            grid_point += 1
    axes = [a for a, v in (("law", laws), ("scenario", scenario_ids), ("tau_s", taus),
                           ("derivative_source", sources)) if len(v) > 1]
    axes += [f"{law}.{g}" for law in laws for g, _ in gain_axes[law]] + plant_names
    uncertain = plant_names + [d.parameter for d in distributions]
    return CampaignSpec(source=source, name=name, runs=runs, criteria=criteria, uncertain=uncertain, axes=axes,
                        report_worst=worst, report_metric=metric, raw=dict(data))
