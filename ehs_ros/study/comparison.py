"""Runs side by side: recorded bags (and simulated runs) on a common time axis, their metrics
beside the paper's, the run-to-run difference, the table/JSON/HTML of ``ehs-ros compare``.

A :class:`RunSeries` is one run as full-rate series on its own time axis (seconds from the
first sample): y, y_d, e, ė, ë, u and, when recorded, P1 and P2, with the settings that made it
and its metrics (:func:`~.scoring.series_metrics`, as ``reproduce``). Runs of different rates
or lengths are compared on the overlap of their time spans, sampled at the coarsest run's
period (linear interpolation of the finer runs).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from ..errors import ConfigError
from ..metrics import DEFAULT_CONVERGENCE_TOLERANCE_M
from .report import (METRIC_COLUMNS, Column, Section, _fmt, csv_table, finite_or_none, format_tau,
                     html_figure, html_mapping, html_table, markdown_table, metric_cells, paragraph,
                     text_table, write_html, write_json)
from .scenarios import PaperNumbers, Scenario, match_scenario
from .scoring import not_comparable_with_paper, series_metrics, why_no_value

SIGNALS = ("y", "y_d", "e", "e_dot", "e_ddot", "u", "P1", "P2")

COMPARE_COLUMNS: tuple[Column, ...] = (
    Column("run", "run"), Column("law", "law"), Column("mode", "mode"), Column("scenario", "scen."),
    Column("tau_s", "τ [s]", format_tau), Column("samples", "samples"), *METRIC_COLUMNS,
    Column("latency_p99_s", "latency p99 [s]"),
)
DIFFERENCE_COLUMNS: tuple[Column, ...] = (
    Column("run", "run"), Column("reference", "minus run"), Column("points", "common points"),
    Column("period_s", "grid period [s]"), Column("max_abs_e_diff_m", "max|Δe| [m]"),
    Column("rms_e_diff_m", "RMS Δe [m]"), Column("max_abs_u_diff_V", "max|Δu| [V]"),
    Column("rms_u_diff_V", "RMS Δu [V]"),
)


class NotComparable(ConfigError):
    """A run that cannot enter the comparison (the bag given is no usable run: a usage error,
    exit 2); the message says why."""


@dataclass
class RunSeries:
    """One run as full-rate series (SI units) on its own time axis ``t`` [s from its first sample]."""

    label: str
    source: str                              # bag path or "simulation: ..."
    t: np.ndarray
    signals: dict[str, np.ndarray]           # SIGNALS present, each on t
    settings: dict[str, Any]                 # the summary shown per run (law, gains, tau, ...)
    law: str | None = None
    tau_s: float | None = None
    mode: str | None = None
    activation_s: float = 0.0
    scenario: Scenario | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    loop_metrics: dict[str, Any] = field(default_factory=dict)   # recorded: latency, period, wall time
    details: dict[str, Any] = field(default_factory=dict)   # full settings (JSON), for the report
    #: A recorded run's safety events in which the plant's supervisor put the valve neutral
    #: (:meth:`ehs_ros.runs.RecordedRun.valve_neutral_events`): the run was cut there.
    safety_events: list[dict[str, Any]] = field(default_factory=list)
    #: A recorded realtime run's missed ticks (:attr:`ehs_ros.runs.RecordedRun.missed_ticks`):
    #: samples the plant never took; None when the bag does not say.
    missed_ticks: dict[str, Any] | None = None

    @property
    def sample_period_s(self) -> float:
        if self.tau_s:
            return float(self.tau_s)
        return float(np.median(np.diff(self.t))) if self.t.size > 1 else math.nan

    def compute_metrics(self, tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M,
                        extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        window = self.scenario.metrics_window_start_s if self.scenario else self.activation_s
        self.metrics = series_metrics(self.t, self.signals["e"], self.signals["u"], self.signals.get("e_ddot"),
                                      window_start_s=window, activation_s=self.activation_s,
                                      tolerance_m=tolerance_m, tau_s=self.tau_s)
        self.metrics["samples"] = int(self.t.size)
        self.metrics.update(self.loop_metrics)
        self.metrics.update(extra or {})
        return self.metrics


def _loads(value: Any) -> Any:
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


def settings_summary(controller: Mapping[str, Any], plant: Mapping[str, Any],
                     custom: Mapping[str, str] | None = None) -> dict[str, Any]:
    """What a reader of the report needs of a run's settings: law, gains, τ, plant file,
    derivative source, mode, reference, activation (from the settings topics, else custom_data)."""
    custom = custom or {}

    def pick(key: str, source: Mapping[str, Any], prefix: str) -> Any:
        if key in source:
            return source[key]
        return _loads(custom.get(f"{prefix}.{key}"))

    out = {
        "law": pick("law", controller, "controller"),
        "gains": pick("gains", controller, "controller"),
        "tau_s": pick("tau_s", controller, "controller"),
        "rate_hz": pick("rate_hz", controller, "controller"),
        "derivative_source": pick("derivative_source", controller, "controller"),
        "mode": pick("mode", controller, "controller") or pick("mode", plant, "plant"),
        "reference": pick("reference", controller, "controller"),
        "activation_delay_s": pick("activation_delay_s", controller, "controller"),
        "output_limit_V": pick("output_limit_V", controller, "controller"),
        "plant_file": pick("parameters_file", plant, "plant") or pick("parameters_file", controller, "controller"),
        "plant_backend": pick("backend", plant, "plant"),
        "plant_max_substep_s": pick("max_substep_s", plant, "plant"),
        "initial_state": pick("initial_state", plant, "plant"),
    }
    check = pick("machine_check", plant, "plant")
    if isinstance(check, Mapping):                  # the floor of the machine a realtime run was made on
        from ..realtime_check import from_dict

        try:
            out["machine_check"] = from_dict(dict(check)).summary_line()
        except TypeError:
            out["machine_check"] = check
    if custom.get("ehs_ros.version"):
        out["ehs_ros_version"] = custom["ehs_ros.version"]
    return {k: v for k, v in out.items() if v is not None}


def from_recorded(run: Any, scenarios: Mapping[str, Scenario], label: str | None = None) -> RunSeries:
    """A :class:`~ehs_ros.runs.RecordedRun` as a RunSeries (NotComparable without diagnostics)."""
    d = run.diagnostics
    needed = ("t_s", "e_m", "u_V")
    if d.get("t_s") is None or d["t_s"].size == 0:
        from .. import topics
        anchor = topics.topic("diagnostics").name
        present = getattr(run, "topics", {}) or {}
        if not any(topics.namespace_of(name, anchor) is not None for name in present):
            raise NotComparable(f"not an ehs_ros run: no controller diagnostics topic {anchor!r} "
                                f"(the bag's topics: {', '.join(sorted(present)) or 'none'})")
        raise NotComparable("no controller diagnostics recorded")
    missing = [k for k in needed if k not in d]
    if missing:
        raise NotComparable(f"diagnostics lack the field(s) {', '.join(missing)}")
    t = np.asarray(d["t_s"], dtype=float)
    signals: dict[str, np.ndarray] = {"e": d["e_m"], "u": d["u_V"]}
    for name, key in (("e_dot", "e_dot_m_per_s"), ("e_ddot", "e_ddot_m_per_s2"), ("y_d", "y_d_m")):
        if key in d:
            signals[name] = d[key]
    js = run.joint_state
    if js.get("stamp_s") is not None and js["stamp_s"].size > 1:
        t_js = js["stamp_s"] - js["stamp_s"][0]        # the diagnostics' t counts from the first sample too
        signals["y"] = np.interp(t, t_js, js["y_m"])
    elif "y_d" in signals:
        signals["y"] = signals["e"] + signals["y_d"]
    p = run.chamber_pressure
    if p.get("stamp_s") is not None and p["stamp_s"].size > 1:
        t_p = p["stamp_s"] - p["stamp_s"][0]
        signals["P1"] = np.interp(t, t_p, p["P1_Pa"])
        signals["P2"] = np.interp(t, t_p, p["P2_Pa"])
    summary = settings_summary(run.controller_settings, run.plant_settings, run.custom_data)
    act = float(summary.get("activation_delay_s") or 0.0)
    scenario = match_scenario(summary.get("reference"), summary.get("activation_delay_s"), scenarios)
    summary["scenario"] = scenario.id if scenario else None
    if run.namespace not in ("", "/"):
        summary["namespace"] = run.namespace
    summary["message_counts"] = dict(run.message_counts)
    if hasattr(run, "completeness_summary"):
        summary["completeness"] = run.completeness_summary()
    if getattr(run, "bag_warnings", None):
        summary["bag_warnings"] = list(run.bag_warnings)
    history = getattr(run, "settings_history", None) or []
    if len(history) > 1:
        summary["settings_revisions"] = len(history)     # the law or gains changed during the run
    tau = summary.get("tau_s")
    series = RunSeries(label=label or Path(run.bag_dir).name, source=str(run.bag_dir), t=t, signals=signals,
                       settings=summary, law=summary.get("law"), tau_s=None if tau is None else float(tau),
                       mode=summary.get("mode"), activation_s=act, scenario=scenario,
                       loop_metrics=run.loop_statistics(), details={"controller_settings": run.controller_settings,
                                "plant_settings": run.plant_settings, "custom_data": run.custom_data},
                       safety_events=list(run.valve_neutral_events()) if hasattr(run, "valve_neutral_events") else [],
                       missed_ticks=getattr(run, "missed_ticks", None))
    return series


def from_simulation(result: Any, label: str, scenario: Scenario | None = None,
                    settings: Mapping[str, Any] | None = None) -> RunSeries:
    """A :class:`~ehs_ros.simulator.SimulationResult` as a RunSeries."""
    c = result.settings.controller
    data = result.as_dict()
    signals = {k: data[k] for k in SIGNALS if k in data}
    summary = {"law": c.law, "gains": dict(c.gains), "tau_s": c.tau_s, "derivative_source": c.derivative_source,
               "mode": "simulation", "reference": {"amplitude_m": c.reference.amplitude_m,
                                                   "frequency_rad_per_s": c.reference.frequency_rad_per_s,
                                                   "offset_m": c.reference.offset_m},
               "activation_delay_s": c.activation_delay_s, "plant_max_substep_s": result.settings.max_substep_s,
               "scenario": scenario.id if scenario else None, **(settings or {})}
    return RunSeries(label=label, source=f"simulation ({label})", t=data["t"], signals=signals, settings=summary,
                     law=c.law, tau_s=c.tau_s, mode="simulation", activation_s=c.activation_delay_s,
                     scenario=scenario, details={"controller_settings": c.as_dict()})


# ============================================================================ the common time axis
@dataclass
class Difference:
    """run − reference on the common grid (overlap of both time spans, coarser period)."""

    run: str
    reference: str
    t: np.ndarray
    e_diff: np.ndarray
    u_diff: np.ndarray

    def row(self) -> dict[str, Any]:
        def stat(x: np.ndarray, f: Callable[[np.ndarray], float]) -> float | None:
            return float(f(x)) if x.size else None
        period = float(np.median(np.diff(self.t))) if self.t.size > 1 else None
        return {"run": self.run, "reference": self.reference, "points": int(self.t.size), "period_s": period,
                "max_abs_e_diff_m": stat(self.e_diff, lambda x: np.max(np.abs(x))),
                "rms_e_diff_m": stat(self.e_diff, lambda x: np.sqrt(np.mean(x * x))),
                "max_abs_u_diff_V": stat(self.u_diff, lambda x: np.max(np.abs(x))),
                "rms_u_diff_V": stat(self.u_diff, lambda x: np.sqrt(np.mean(x * x)))}


def common_grid(runs: Sequence[RunSeries]) -> np.ndarray:
    """Sample times shared by all runs: their overlap, at the coarsest run's period (the
    coarsest run's own samples, so that no run is resampled finer than it was recorded)."""
    start = max(float(r.t[0]) for r in runs)
    end = min(float(r.t[-1]) for r in runs)
    coarse = max(runs, key=lambda r: r.sample_period_s)
    t = coarse.t
    tol = 1e-9 * max(1.0, abs(end))
    return t[(t >= start - tol) & (t <= end + tol)]


def _on(run: RunSeries, grid: np.ndarray, name: str) -> np.ndarray:
    x = run.signals[name]
    if run.t.size == grid.size and np.array_equal(run.t, grid):
        return x
    return np.interp(grid, run.t, x)


def differences(runs: Sequence[RunSeries]) -> list[Difference]:
    """Each run after the first minus the first, on their common grid."""
    if len(runs) < 2:
        return []
    ref = runs[0]
    out = []
    for run in runs[1:]:
        grid = common_grid([ref, run])
        out.append(Difference(run=run.label, reference=ref.label, t=grid,
                              e_diff=_on(run, grid, "e") - _on(ref, grid, "e"),
                              u_diff=_on(run, grid, "u") - _on(ref, grid, "u")))
    return out


# ============================================================================ the comparison
@dataclass
class Skipped:
    source: str
    reason: str


@dataclass
class Comparison:
    runs: list[RunSeries]
    skipped: list[Skipped]
    paper: Mapping[str, PaperNumbers]
    differences: list[Difference] = field(default_factory=list)

    def rows(self) -> list[dict[str, Any]]:
        rows = []
        for r in self.runs:
            numbers = self.paper.get(r.scenario.id) if r.scenario else None
            rows.append({"run": r.label, "law": r.law or "?", "mode": r.mode or "?",
                         "scenario": r.scenario.id if r.scenario else "—", "tau_s": r.tau_s,
                         "samples": r.metrics.get("samples"), "latency_p99_s": r.metrics.get("latency_p99_s"),
                         **metric_cells(r.metrics, r.law or "", numbers)})
        return rows

    def difference_rows(self) -> list[dict[str, Any]]:
        return [d.row() for d in self.differences]

    def as_json(self) -> dict[str, Any]:
        runs = []
        for r in self.runs:
            numbers = self.paper.get(r.scenario.id) if r.scenario else None
            paper = None
            if numbers is not None and r.law is not None and r.law in numbers.mean_abs_error_m:
                paper = {"mean_abs_error_m": numbers.mean_abs_error_m.get(r.law),
                         "convergence_time_s": numbers.convergence_time_s.get(r.law)}
            runs.append({"run": r.label, "source": r.source, "settings": r.settings, "metrics": r.metrics,
                         "paper": paper, "safety_events": r.safety_events, "missed_ticks": r.missed_ticks})
        return finite_or_none({"runs": runs, "skipped": [{"source": s.source, "reason": s.reason}
                                                         for s in self.skipped],
                               "differences": self.difference_rows()})


def compare(runs: Sequence[RunSeries], paper: Mapping[str, PaperNumbers], skipped: Sequence[Skipped] = (),
            tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M) -> Comparison:
    """Metrics of each run (unless already computed) and the run-to-run differences."""
    for r in runs:
        if not r.metrics:
            r.compute_metrics(tolerance_m)
    return Comparison(runs=list(runs), skipped=list(skipped), paper=paper, differences=differences(runs))


# ============================================================================ outputs
def safety_notes(comparison: Comparison) -> list[str]:
    """One line per recorded run that the plant's supervisor cut (valve neutral): its events
    with their times, so that it is not read as a complete run of its law."""
    from ..runs import safety_cut_note

    return [f"{r.label}: {safety_cut_note(r.safety_events, 'metrics and differences')}"
            for r in comparison.runs if r.safety_events]


def missed_ticks_notes(comparison: Comparison) -> list[str]:
    """One line per recorded realtime run whose plant missed ticks (loud above 0.1 %), told
    apart from the safety cuts: those samples were never taken."""
    from ..loop.missed_ticks import missed_ticks_line

    lines = ((r.label, missed_ticks_line(r.missed_ticks)) for r in comparison.runs)
    return [f"{label}: {line}" for label, line in lines if line is not None]


def incomplete_notes(comparison: Comparison) -> list[str]:
    """One line per recorded run whose bag is not complete (its completeness record: samples
    lost in the recording, or a repair that lost messages), with the counts."""
    return [f"{r.label}: bag {r.settings['completeness']}" for r in comparison.runs
            if str(r.settings.get("completeness", "")).startswith("INCOMPLETE")]


def compare_notes(comparison: Comparison) -> list[str]:
    notes = incomplete_notes(comparison) + safety_notes(comparison) + missed_ticks_notes(comparison)
    for r in comparison.runs:
        m = r.metrics
        where = f"scenario {r.scenario.id}'s window" if r.scenario else "activation"
        notes.append(f"{r.label}: mean|e|, RMS e, var(u), TV(u) over t >= {_fmt(m.get('window_start_s'), 'g')} s "
                     f"({where}); t_conv: |e| < {_fmt(m.get('convergence_tolerance_m'), 'g')} m from then on.")
    notes += paper_notes(comparison)
    notes.append("paper columns: the seed paper's numbers for the run's law when its reference and activation "
                 "match a paper scenario (the paper's step is unstated; see docs/results.md).")
    return notes


def paper_notes(comparison: Comparison) -> list[str]:
    """A line per run set beside the paper's numbers that is not comparable with them (another
    duration, or a τ other than the reproduction's), and why each of its metrics printed "—" has
    no value."""
    from ..validation import STUDY_SAMPLING_PERIOD_S

    notes = []
    for r in comparison.runs:
        numbers = comparison.paper.get(r.scenario.id) if r.scenario else None
        if r.scenario is not None and numbers is not None and r.law in numbers.mean_abs_error_m and len(r.t) > 1:
            span = float(r.t[-1] - r.t[0])
            duration = round(span / r.tau_s) * r.tau_s if r.tau_s else span
            reason = not_comparable_with_paper({"duration_s": duration, "tau_s": r.tau_s},
                                               r.scenario.duration_s, STUDY_SAMPLING_PERIOD_S)
            if reason:
                notes.append(f"{r.label}: not comparable with the paper's numbers: {reason}")
        notes += [f"{r.label}: — : {why}" for why in why_no_value({**r.metrics, "tau_s": r.tau_s}, r.law or "?")]
    return notes


#: The files write_outputs writes into its directory (besides the figures), checked before the work.
OUTPUT_FILES = ("table.md", "table.csv", "compare.json", "report.html")


def write_outputs(comparison: Comparison, out_dir: Path, title: str, *, figures: bool = True,
                  command: str = "", extra_sections: Sequence[Section] = ()) -> dict[str, Path]:
    """table.md, table.csv, compare.json, the figures and report.html into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = comparison.rows()
    diff_rows = comparison.difference_rows()
    md = [f"# {title}\n", f"Command: `{command}`\n" if command else "",
          "## Runs\n", markdown_table(rows, COMPARE_COLUMNS, compare_notes(comparison))]
    if diff_rows:
        md += ["\n## Run-to-run difference\n", markdown_table(diff_rows, DIFFERENCE_COLUMNS, [])]
    if comparison.skipped:
        md += ["\n## Left out\n"] + [f"- {s.source}: {s.reason}\n" for s in comparison.skipped]
    paths = {"markdown": out_dir / "table.md", "csv": out_dir / "table.csv", "json": out_dir / "compare.json"}
    paths["markdown"].write_text("".join(md), encoding="utf-8")
    paths["csv"].write_text(csv_table(rows, COMPARE_COLUMNS), encoding="utf-8")
    write_json(paths["json"], comparison.as_json())
    figure_paths: list[tuple[Path, str]] = []
    if figures and comparison.runs:
        from .. import figures as figs
        figure_paths = figs.compare_figures(comparison.runs, comparison.differences, out_dir)
    sections = [Section("Metrics", html_table(rows, COMPARE_COLUMNS)
                        + "".join(paragraph(n) for n in compare_notes(comparison)))]
    if diff_rows:
        sections.append(Section(f"Run-to-run difference (each run minus {comparison.runs[0].label}, "
                                "on the common time axis)", html_table(diff_rows, DIFFERENCE_COLUMNS)))
    if comparison.skipped:
        sections.append(Section("Left out", "<ul>" + "".join(
            f'<li class="skipped">{_esc(s.source)}: {_esc(s.reason)}</li>' for s in comparison.skipped) + "</ul>"))
    sections.extend(extra_sections)
    if figure_paths:
        sections.append(Section("Figures", "".join(html_figure(p, cap) for p, cap in figure_paths)))
    settings_html = []
    for r in comparison.runs:
        details = json.dumps(finite_or_none(r.details), indent=1, sort_keys=True, default=str)
        settings_html.append(f"<h3>{_esc(r.label)}</h3>{paragraph(r.source)}{html_mapping(r.settings)}"
                             f"<details><summary>all recorded settings</summary><pre>{_esc(details)}</pre></details>")
    sections.append(Section("Settings of each run", "".join(settings_html)))
    paths["html"] = write_html(out_dir / "report.html", title, sections, subtitle=command)
    for i, (p, _) in enumerate(figure_paths):
        paths[f"figure{i}"] = p
    return paths


def _esc(text: str) -> str:
    import html
    return html.escape(str(text))


def print_summary(comparison: Comparison) -> str:
    out = [text_table(comparison.rows(), COMPARE_COLUMNS)]
    if comparison.differences:
        out += ["", text_table(comparison.difference_rows(), DIFFERENCE_COLUMNS)]
    for s in comparison.skipped:
        out.append(f"left out: {s.source}: {s.reason}")
    out += [f"note: {n}" for n in incomplete_notes(comparison) + safety_notes(comparison)
            + missed_ticks_notes(comparison) + paper_notes(comparison)]
    return "\n".join(out)
