"""The one report layer of the studies: table columns, tables (terminal, Markdown, CSV), JSON and
the self-contained HTML report.

``reproduce``, ``sweep``, ``compare`` and ``evaluate`` all format their numbers here. A table
is a list of row dicts and a sequence of :class:`Column`; :data:`METRIC_COLUMNS` is the part
every command's table shares (ours beside the paper's), so a new metric column is one entry
there. Cells: floats with 3 significant digits, None/inf/NaN as "—".
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from .scenarios import PaperNumbers

if TYPE_CHECKING:  # pragma: no cover
    from .running import LawRun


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


def _fmt(value: Any, spec: str = ".3g") -> str:
    if value is None:
        return "—"
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return "—"
        return format(float(value), spec)
    return str(value)


fmt = _fmt


def format_tau(tau_s: float | None) -> str:
    """A period in the tables' style: 1e-05, 5.3e-06 (no trailing zeros)."""
    if tau_s is None:
        return "—"
    mantissa, exponent = f"{tau_s:.3e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{exponent}"


# ============================================================================ columns
@dataclass(frozen=True)
class Column:
    """One table column: the row key, its header and how a value is written."""

    key: str
    header: str
    format: Callable[[Any], str] = _fmt

    def cell(self, row: Mapping[str, Any]) -> str:
        value = row.get(self.key)
        return value if isinstance(value, str) else self.format(value)


# Ours beside the paper's: keys of the metric dict (ehs_ros.study.scoring.series_metrics);
# a "paper_<key>" column takes the paper's number for that key (see paper_value).
METRIC_COLUMNS: tuple[Column, ...] = (
    Column("mean_abs_error_m", "mean|e| [m]"), Column("paper_mean_abs_error_m", "paper mean|e| [m]"),
    Column("convergence_time_s", "t_conv [s]"), Column("paper_convergence_time_s", "paper t_conv [s]"),
    Column("rms_error_m", "RMS e [m]"), Column("var_u", "var(u) [V²]"),
    Column("u_total_variation_per_s", "TV(u) [V/s]"),
    Column("rms_e_ddot_after_convergence_m_per_s2", "RMS ë after conv [m/s²]"),
)
# The reproduction's rows: (scenario, law, tau, solver) then the metrics.
REPRODUCE_COLUMNS: tuple[Column, ...] = (
    Column("scenario", "scen."), Column("law", "law"), Column("tau_s", "τ [s]", format_tau),
    Column("solver", "solver"), *METRIC_COLUMNS)
TABLE_COLUMNS = tuple((c.key, c.header) for c in REPRODUCE_COLUMNS)


def paper_value(numbers: PaperNumbers | None, key: str, law: str) -> float | None:
    """The paper's number for metric ``key`` (e.g. "mean_abs_error_m") and ``law``, or None."""
    if numbers is None:
        return None
    table = getattr(numbers, key, None)
    return table.get(law) if isinstance(table, Mapping) else None


def metric_cells(metrics: Mapping[str, Any], law: str, paper: PaperNumbers | None,
                 columns: Sequence[Column] = METRIC_COLUMNS) -> dict[str, Any]:
    """Row values of the metric columns: ours from ``metrics``, "paper_*" from the paper."""
    row: dict[str, Any] = {}
    for c in columns:
        if c.key.startswith("paper_"):
            row[c.key] = paper_value(paper, c.key[len("paper_"):], law)
        else:
            row[c.key] = metrics.get(c.key)
    row["window_start_s"] = metrics.get("window_start_s")
    row["tolerance_m"] = metrics.get("convergence_tolerance_m")
    return row


# ============================================================================ tables
def _md(text: str) -> str:
    """A Markdown table cell: a literal '|' (as in mean|e|) must be escaped."""
    return text.replace("|", "\\|")


def _metric_notes(rows: Sequence[Mapping[str, Any]], label_key: str, label: str) -> list[str]:
    notes = sorted({(str(r.get(label_key)), r.get("window_start_s"), r.get("tolerance_m")) for r in rows
                    if r.get("window_start_s") is not None and r.get("tolerance_m") is not None})
    return [f"{label} {sid}: mean|e|, RMS e, var(u) and TV(u) over t >= {window:g} s; t_conv = first "
            f"time after activation from which |e| < {tol:g} m to the end (absolute time); RMS ë over "
            f"t >= t_conv." for sid, window, tol in notes]


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column] = REPRODUCE_COLUMNS,
                   notes: Sequence[str] | None = None) -> str:
    """A Markdown table; ``notes`` (default: the reproduction's window/tolerance notes) below it."""
    head = "| " + " | ".join(_md(c.header) for c in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    lines = [head, sep] + ["| " + " | ".join(_md(c.cell(r)) for c in columns) + " |" for r in rows]
    if notes is None:
        notes = [n + " Solver 'RK4 n x h': n fixed RK4 substeps of h seconds per control period."
                 for n in _metric_notes(rows, "scenario", "Scenario")]
    for note in notes:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def text_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column] = REPRODUCE_COLUMNS) -> str:
    """Fixed-width text for the terminal."""
    header = [c.header for c in columns]
    body = [[c.cell(r) for c in columns] for r in rows]
    widths = [max(len(header[i]), *(len(b[i]) for b in body)) for i in range(len(header))]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [line.format(*header), line.format(*("-" * w for w in widths))] + [line.format(*b) for b in body]
    return "\n".join(lines) + "\n"


def csv_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column] = REPRODUCE_COLUMNS) -> str:
    """CSV with the column keys as header and full-precision numbers (empty = none)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([c.key for c in columns])
    for r in rows:
        cells = []
        for c in columns:
            v = finite_or_none(r.get(c.key))
            cells.append("" if v is None else (repr(v) if isinstance(v, float) else str(v)))
        writer.writerow(cells)
    return out.getvalue()


def write_json(path: Path, payload: Any) -> Path:
    """JSON (inf/NaN as null, never NaN tokens), parents created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as stream:
        json.dump(finite_or_none(payload), stream, indent=2, allow_nan=False)
        stream.write("\n")
    return path


def comparison_rows(runs: Mapping[str, Sequence[LawRun]],
                    paper: Mapping[str, PaperNumbers] | None = None) -> list[dict[str, Any]]:
    """The reproduction's rows, one per (scenario, law): ours beside the paper's."""
    rows = []
    for sid, law_runs in runs.items():
        numbers = (paper or {}).get(sid)
        for run in law_runs:
            rows.append({"scenario": sid, "law": run.law, "tau_s": run.tau_s, "solver": run.solver,
                         **metric_cells(run.metrics, run.law, numbers)})
    return rows


# ============================================================================ JSON of the reproduction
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




# ============================================================================ HTML
#: The page's width: the body (padding included) is at most this wide, a table wider than it
#: scrolls inside its own box (.scroll), a figure shrinks to it.
PAGE_MAX_WIDTH_PX = 1200
#: The style of every HTML report (sweep, compare, reproduce, campaign). .key: an identifier
#: (or name=value) kept on one line; tr.command: a table row holding a command
#: under its run's row (a long path in it wraps rather than widen the table).
PAGE_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: PAGE_MAX_WIDTHpx; padding: 0 1em;
       box-sizing: border-box; color: #222; }
.scroll { overflow-x: auto; max-width: 100%; }
table.settings td { overflow-wrap: anywhere; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #bbb; padding: 3px 7px; text-align: left; vertical-align: top; }
table.metrics { font-size: 0.8em; } table.metrics th, table.metrics td { padding: 2px 5px; }
th { background: #eef; } td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
img { max-width: 100%; height: auto; } .key { white-space: nowrap; }
tr.command td { border-top: none; padding-bottom: 6px; color: #444; } tr.command code { overflow-wrap: anywhere; }
figcaption { font-size: 0.85em; color: #555; } .note { font-size: 0.85em; color: #444; }
.skipped { color: #a00; } pre { background: #f6f6f6; padding: 0.5em; overflow-x: auto; font-size: 0.8em; }
""".replace("PAGE_MAX_WIDTH", str(PAGE_MAX_WIDTH_PX))


def scroll_box(table: str) -> str:
    """``table`` (HTML) in a box of the page's width that scrolls sideways if the table is wider."""
    return f'<div class="scroll">{table}</div>'


def html_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column]) -> str:
    """An HTML table of ``rows`` (cells as in the text tables)."""
    head = "".join(f"<th>{html.escape(c.header)}</th>" for c in columns)
    body = []
    for r in rows:
        cells = []
        for c in columns:
            text = c.cell(r)
            cls = "" if isinstance(r.get(c.key), str) else ' class="num"'
            cells.append(f"<td{cls}>{html.escape(text)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return scroll_box(f'<table class="metrics"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>')


def html_mapping(mapping: Mapping[str, Any]) -> str:
    """A two-column key/value table (nested values as compact JSON)."""
    rows = []
    for k, v in mapping.items():
        text = v if isinstance(v, str) else json.dumps(finite_or_none(v), sort_keys=True)
        rows.append(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(text)}</td></tr>")
    return scroll_box(f'<table class="settings">{"".join(rows)}</table>')


def html_figure(path: Path, caption: str = "") -> str:
    """A figure embedded as base64 (PNG or SVG): the HTML needs no other file."""
    path = Path(path)
    mime = "image/svg+xml" if path.suffix.lower() == ".svg" else "image/png"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    cap = f"<figcaption>{html.escape(caption or path.name)}</figcaption>"
    return f'<figure><img alt="{html.escape(path.name)}" src="data:{mime};base64,{data}">{cap}</figure>'


@dataclass
class Section:
    """A part of the HTML report: a heading and its (already escaped) HTML body."""

    heading: str
    body: str


def html_report(title: str, sections: Sequence[Section], subtitle: str = "", intro_html: str = "") -> str:
    """A single self-contained HTML page (inline CSS, embedded figures, no scripts);
    ``intro_html``: markup (already escaped) between the subtitle and the first section."""
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{html.escape(title)}</title><style>{PAGE_CSS}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    if subtitle:
        parts.append(f'<p class="note">{html.escape(subtitle)}</p>')
    if intro_html:
        parts.append(intro_html)
    for s in sections:
        parts.append(f"<h2>{html.escape(s.heading)}</h2>\n{s.body}")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_html(path: Path, title: str, sections: Sequence[Section], subtitle: str = "") -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(html_report(title, sections, subtitle), encoding="utf-8")
    return path


def _num_class(cell: str) -> str:
    """' class="num"' for a cell of a Markdown table that is a number (or the dash of none):
    right-aligned and never broken ("1e-04" split over two lines in the sweep's table)."""
    try:
        float(cell)
    except ValueError:
        return ' class="num"' if cell in ("—", "-") else ""
    return ' class="num"'


def markdown_block(text: str) -> str:
    """Markdown tables (and plain paragraphs) of the text outputs as HTML, for the reports that
    build their tables as Markdown (the sweep)."""
    out: list[str] = []
    rows: list[list[str]] = []

    def flush() -> None:
        if rows:
            head, body = rows[0], [r for r in rows[1:] if not all(set(c) <= set("-: ") for c in r)]
            out.append(scroll_box('<table class="metrics"><thead><tr>'
                                  + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                                  + "</tr></thead><tbody>" + "".join(
                                      "<tr>" + "".join(f"<td{_num_class(c)}>{html.escape(c)}</td>" for c in r)
                                      + "</tr>"
                                      for r in body)
                                  + "</tbody></table>"))
            rows.clear()

    for line in text.splitlines():
        if line.startswith("|"):
            inner = line.strip()[1:-1] if line.strip().endswith("|") else line.strip()[1:]
            cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", inner)]
            rows.append(cells)
            continue
        flush()
        if line.strip():
            out.append(paragraph(line.strip()))
    flush()
    return "\n".join(out)


def paragraph(text: str, cls: str = "note") -> str:
    return f'<p class="{cls}">{html.escape(text)}</p>'
