"""The paper's scenarios and published numbers, and the checks of the studies' options.

Units are SI throughout: seconds, metres, volts.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Iterable, Mapping, Sequence

from ..config import ConfigError, load_mapping
from ..control import Reference
from ..validation import ControlPeriod, check_number, check_period
from ..laws import get_law

PAPER_LAWS = ("levant", "quasi_continuous", "optimal_reaching")
DEFAULT_LAWS = PAPER_LAWS

_SCENARIO_KEYS = ("description", "amplitude_m", "frequency_rad_per_s", "offset_m",
                  "activation_delay_s", "duration_s", "metrics_window_start_s")
# paper_results.yaml names the same quantities differently per scenario.
_PAPER_MEAN_KEYS = ("mean_abs_error_m", "mean_abs_error_after_0p55s_m")
_PAPER_CONVERGENCE_KEYS = ("convergence_s", "converged_at_s")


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
        duration_s = check_number("duration", duration_s, minimum=0.0, min_open=True, unit="s")
        start = max(self.metrics_window_start_s, self.activation_delay_s)
        if duration_s <= start:
            raise ConfigError(
                f"duration={duration_s!r} s: scenario {self.id} averages over t >= {start:g} s, "
                f"so the duration must be > {start:g} s")
        return float(duration_s)


def _number(source: str, key: str, value: Any, minimum: float | None = 0.0, strict: bool = False) -> float:
    return check_number(f"{source}: {key}", value, minimum=minimum, min_open=strict)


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


def select_scenarios(choice: str, scenarios: Mapping[str, Scenario], *, allow_all: bool = True) -> list[Scenario]:
    """``choice`` is a scenario id or (``allow_all``) 'all'; an unknown one is refused with
    what is allowed (the known ids, and 'all' only where it is)."""
    choice = str(choice).strip()
    if choice == "all" and allow_all:
        return [scenarios[k] for k in sorted(scenarios)]
    if choice not in scenarios:
        allowed = ", ".join(sorted(scenarios)) + (", all" if allow_all else "")
        raise ConfigError(f"scenario {choice!r} unknown; allowed: {allowed}")
    return [scenarios[choice]]


def select_scenario(choice: str, scenarios: Mapping[str, Scenario], option: str = "--scenario") -> Scenario:
    """The one scenario ``choice`` names, for a command that runs one ('all' is refused)."""
    if str(choice).strip() == "all":
        raise ConfigError(f"{option}={str(choice).strip()!r}: this command runs one scenario; "
                          f"allowed: {', '.join(sorted(scenarios))}")
    return select_scenarios(choice, scenarios, allow_all=False)[0]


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


def parse_taus(text: str | Sequence[float], name: str = "--taus") -> list[ControlPeriod]:
    """Comma list of control periods [s], checked (each named ``name``), sorted ascending, at
    least two distinct values."""
    if isinstance(text, str):
        values = []
        for item in (s.strip() for s in text.split(",")):
            if not item:
                continue
            try:
                values.append(float(item))
            except ValueError:
                raise ConfigError(f"{name}: {item!r} is not a number of seconds") from None
    else:
        values = [float(v) for v in text]
    periods = {p.tau_s: p for p in (check_period(v, tau_name=name) for v in values)}
    taus = [periods[t] for t in sorted(periods)]
    if len(taus) < 2:
        raise ConfigError(f"taus={text!r}: need at least two distinct periods to fit a slope")
    return taus


def check_tolerance(tolerance_m: Any) -> float:
    return check_number("convergence tolerance", tolerance_m, minimum=0.0, min_open=True, unit="m")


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




def _close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * max(1.0, abs(a), abs(b))


def match_scenario(reference: Mapping[str, Any] | Reference | None, activation_delay_s: float | None,
                   scenarios: Mapping[str, Scenario]) -> Scenario | None:
    """The scenario whose reference y_d and activation delay are the given ones (a recorded
    run's settings), or None. ``reference``: a :class:`Reference` or its ``as_dict`` form."""
    if reference is None or activation_delay_s is None:
        return None
    try:
        if isinstance(reference, Reference):
            ref: tuple[float, ...] = (reference.amplitude_m, reference.frequency_rad_per_s, reference.offset_m)
        else:
            ref = tuple(float(reference[k]) for k in ("amplitude_m", "frequency_rad_per_s", "offset_m"))
        act = float(activation_delay_s)
    except (KeyError, TypeError, ValueError):
        return None
    for sid in sorted(scenarios):
        s = scenarios[sid]
        r = s.reference
        if all(_close(a, b) for a, b in zip(ref, (r.amplitude_m, r.frequency_rad_per_s, r.offset_m))) \
                and _close(act, s.activation_delay_s):
            return s
    return None
