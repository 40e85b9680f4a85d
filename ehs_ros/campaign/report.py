"""The campaign's HTML report: one self-contained file, figures embedded as PNG data URIs.

Sections: the campaign (spec, runs, criteria, git revision); the success rate per law (and
per criterion); the distributions of the metrics per law (empirical CDFs; a run that never
converged sits at the right edge, so its curve stays below 1); the sensitivity of each metric
to each uncertain plant parameter (Spearman rank correlation per law, undefined values ranked
worst); the worst cases by the report metric, each with the one command that re-runs it
alone: ``ehs-ros run ...`` (records a bag) when the run is expressible with its options, else
``ehs-ros campaign SPEC --only HASH`` (records a bag of every sample, readable by
``ehs-ros evaluate``, plus series.npz).
"""

from __future__ import annotations

import base64
import html
import io
import math
import textwrap
from pathlib import Path
from typing import Any
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from ..figures import law_style, readable_log_ticks  # noqa: E402
from ..study.report import Section, html_report, scroll_box  # noqa: E402
from .single import run_command  # noqa: E402
from .spec import CampaignSpec  # noqa: E402
from .study import success_rates  # noqa: E402

DISTRIBUTION_METRICS = (
    ("mean_abs_error_m", "mean |e| over the window [m]", True),
    ("max_abs_error_steady_m", "sup |e| after the convergence deadline [m]", True),
    ("convergence_after_activation_s", "convergence after activation [s]", False),
    ("u_total_variation_per_s", "total variation of u [V/s]", True),
    ("rms_e_ddot_after_convergence_m_per_s2", "RMS ë after convergence [m/s²]", True),
    ("max_abs_u_V", "max |u| [V]", False),
)
SENSITIVITY_METRICS = ("mean_abs_error_m", "max_abs_error_steady_m", "convergence_after_activation_s",
                       "u_total_variation_per_s", "end_stop_samples")


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _values(rows: Sequence[dict[str, Any]], key: str) -> np.ndarray:
    """Column as floats; None (undefined: never converged, failed) -> +inf (the worst)."""
    out = []
    for r in rows:
        v = r.get(key)
        out.append(math.inf if v is None or isinstance(v, bool) else float(v))
    return np.array(out, dtype=float)


def success_figure(spec: CampaignSpec, rows: Sequence[dict[str, Any]]) -> str:
    return _png(success_plot(spec, rows))


def success_plot(spec: CampaignSpec, rows: Sequence[dict[str, Any]]) -> Figure:
    """Bars of the success rate per law, overall and per criterion; the legend below the x label."""
    laws = list(dict.fromkeys(r["law"] for r in rows))
    rates = success_rates(rows)
    criteria = [f"pass_{c}" for c in spec.criteria.checked()]
    fig = Figure(figsize=(9, 1.2 + 0.6 * len(laws) * (1 + len(criteria) / 3)), layout="constrained")
    ax = fig.subplots()
    labels = ["passed (all)"] + [c[len("pass_"):] for c in criteria]
    keys = ["passed"] + criteria
    height = 0.8 / len(keys)
    for j, key in enumerate(keys):
        vals = [100.0 * sum(bool(r.get(key)) for r in rows if r["law"] == law) / max(1, rates[law][1])
                for law in laws]
        pos = np.arange(len(laws)) + j * height
        bars = ax.barh(pos, vals, height=height * 0.9, label=labels[j],
                       color=None if j else [law_style(law)[0] for law in laws], alpha=1.0 if j == 0 else 0.55)
        for b, v in zip(bars, vals):
            ax.text(min(v + 1, 92), b.get_y() + b.get_height() / 2, f"{v:.0f} %", va="center", fontsize=8)
    ax.set_yticks(np.arange(len(laws)) + 0.4 - height / 2, [f"{law} ({rates[law][1]} runs)" for law in laws])
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("runs passing [%]")
    ax.set_title("\n".join(textwrap.wrap("Success rate per law — " + spec.criteria.describe(), 110)), fontsize=9)
    if criteria:     # below the x label, in the layout (an axes legend out there would cover it)
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=3, fontsize=8)
    return fig


def distribution_figure(rows: Sequence[dict[str, Any]]) -> str:
    return _png(distribution_plot(rows))


#: Curves that coincide (the same empirical CDF, e.g. every law's max |u| at the valve limit)
#: are drawn side by side, this far apart [points] across the page, each law in its colour
#: and a line style of its own (one on top of another they looked like one law's curve).
COINCIDENT_OFFSET_PT = 3.5
COINCIDENT_STYLES = ("-", "--", ":", "-.")


def _unit(label: str) -> str:
    """'max |u| [V]' -> ' V' (the axis label's unit, with its space), '' without one."""
    head, sep, tail = label.rpartition("[")
    return f" {tail.rstrip(']')}" if sep and head and tail.endswith("]") else ""


def distribution_plot(rows: Sequence[dict[str, Any]]) -> Figure:
    """Empirical CDFs of DISTRIBUTION_METRICS per law (log axes with readable ticks). The laws'
    legend is one, below the panels (inside a panel it covered curves); a law with undefined
    values in a panel (never converged, failed) is named in that panel's title, and so are laws
    whose curves coincide (drawn side by side, COINCIDENT_OFFSET_PT apart, in COINCIDENT_STYLES:
    every law's max |u| at the valve limit looked like one law's curve)."""
    from matplotlib.lines import Line2D
    from matplotlib.transforms import offset_copy

    laws = list(dict.fromkeys(r["law"] for r in rows))
    fig = Figure(figsize=(12, 8.0), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    for ax, (key, label, log) in zip(axes, DISTRIBUTION_METRICS):
        notes = []            # laws with undefined values here (or, on a log axis, not positive)
        curves: list[tuple[list[str], np.ndarray, np.ndarray]] = []      # laws sharing one curve, x, y
        for law in laws:
            v = _values([r for r in rows if r["law"] == law], key)
            n = v.size
            fin = np.sort(v[np.isfinite(v)])
            if log:
                fin = fin[fin > 0]
            if fin.size:
                y = np.arange(1, fin.size + 1) / n
                same = next((c for c in curves if np.array_equal(c[1], fin) and np.array_equal(c[2], y)), None)
                if same is None:
                    curves.append(([law], fin, y))
                else:
                    same[0].append(law)
            if fin.size == 0:
                notes.append(f"{law}: undefined in {'all ' * (n > 1)}{n} run{'s' * (n > 1)}")
            elif fin.size < n:
                notes.append(f"{law}: {n - fin.size} of {n} undefined")
        for group, fin, y in curves:
            for k, law in enumerate(group):
                shift = (k - (len(group) - 1) / 2) * COINCIDENT_OFFSET_PT
                beside: dict[str, Any] = {"linewidth": 2.0} if len(group) > 1 else {}
                if shift:
                    beside["transform"] = offset_copy(ax.transData, fig=fig, x=shift, units="points")
                ax.step(np.concatenate([fin, fin[-1:]]), np.concatenate([y, y[-1:]]), where="post",
                        color=law_style(law)[0], label=law, linestyle=COINCIDENT_STYLES[k % len(COINCIDENT_STYLES)],
                        **beside)
            if len(group) > 1:
                where = f": every run at {fin[0]:.4g}{_unit(label)}" if fin[0] == fin[-1] and y[-1] == 1.0 else ""
                notes.append(f"{' = '.join(group)} (the same curve{where})")
        if log and curves:
            ax.set_xscale("log")
            readable_log_ticks(ax, "x", max_labels=5)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of runs ≤ x")
        ax.grid(alpha=0.3)
        if notes:
            ax.set_title("\n".join(textwrap.wrap("; ".join(notes), 60)), fontsize=8)
    handles = [Line2D([], [], color=law_style(law)[0], label=law) for law in laws]
    fig.legend(handles=handles, loc="outside lower center", ncol=max(1, len(laws)), fontsize=9)
    fig.suptitle("Metric distributions per law, all its grid points pooled (empirical CDF; "
                 "undefined = never converged or failed: the curve stays below 1)", fontsize=10)
    return fig


def _ranks(x: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata
    return rankdata(x)


def sensitivity(rows: Sequence[dict[str, Any]], params: Sequence[str]) -> dict[str, np.ndarray]:
    """law -> Spearman rho matrix (len(SENSITIVITY_METRICS) x len(params)); NaN when undefined."""
    out = {}
    for law in dict.fromkeys(r["law"] for r in rows):
        sub = [r for r in rows if r["law"] == law and not r.get("error")]
        mat = np.full((len(SENSITIVITY_METRICS), len(params)), np.nan)
        if len(sub) >= 3:
            for j, p in enumerate(params):
                x = _values(sub, f"plant.{p}")
                if np.ptp(x[np.isfinite(x)]) == 0 if np.isfinite(x).any() else True:
                    continue
                rx = _ranks(x)
                for i, m in enumerate(SENSITIVITY_METRICS):
                    y = _values(sub, m)
                    if np.all(y == y[0]):
                        continue
                    ry = _ranks(y)
                    mat[i, j] = float(np.corrcoef(rx, ry)[0, 1])
        out[law] = mat
    return out


def sensitivity_figure(rows: Sequence[dict[str, Any]], params: Sequence[str]) -> str:
    return _png(sensitivity_plot(rows, params))


def sensitivity_plot(rows: Sequence[dict[str, Any]], params: Sequence[str]) -> Figure:
    """The Spearman heat maps, one per law; the title wrapped to the figure's width (one parameter: 3.2 in)."""
    sens = sensitivity(rows, params)
    laws = list(sens)
    width_in = 2.2 + 1.0 * len(params)
    fig = Figure(figsize=(width_in, 1.0 + 2.3 * len(laws)), layout="constrained")
    axes = np.atleast_1d(fig.subplots(len(laws), 1))
    for ax, law in zip(axes, laws):
        mat = sens[law]
        im = ax.imshow(mat, vmin=-1, vmax=1, cmap="RdBu_r", aspect="auto")
        ax.set_xticks(range(len(params)), params, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(SENSITIVITY_METRICS)), SENSITIVITY_METRICS, fontsize=8)
        for i in range(mat.shape[0]):
            for j in range(mat.shape[1]):
                ax.text(j, i, "—" if math.isnan(mat[i, j]) else f"{mat[i, j]:+.2f}", ha="center", va="center",
                        fontsize=8)
        ax.set_title(law, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8, label="Spearman ρ")
    title = "Sensitivity: rank correlation of each metric with each uncertain parameter (— = constant or too few runs)"
    fig.suptitle(textwrap.fill(title, width=max(20, int(width_in * 12))), fontsize=9)   # ~12 chars/in at 9 pt
    return fig


def worst_cases(spec: CampaignSpec, rows: Sequence[dict[str, Any]], n: int, metric: str) -> list[dict[str, Any]]:
    """The n runs worst by ``metric`` (failed / undefined first), failing runs before passing ones."""
    def key(r: dict[str, Any]) -> tuple:
        v = r.get(metric)
        return (bool(r.get("passed")), 0 if r.get("error") else 1, -(math.inf if v is None else float(v)))
    return sorted(rows, key=key)[:n]


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return html.escape(str(v))


def write_report(spec: CampaignSpec, rows: Sequence[dict[str, Any]], path: Path, *, spec_path: str | Path,
                 out_dir: Path | None = None) -> Path:
    """The report as one self-contained HTML page in the style of every report of the project
    (ehs_ros.study.report: the page at most PAGE_MAX_WIDTH_PX wide, each table in a box that
    scrolls sideways if it must, figures shrunk to the page, numbers never broken).
    ``out_dir``: the campaign's --out when one was given (the re-run commands name it)."""
    by_hash = {r.hash: r for r in spec.runs}
    rates = success_rates(rows)
    revisions = sorted({str(r.get("git_revision")) for r in rows if r.get("git_revision")})
    intro = (f"<p>Spec <code>{html.escape(str(spec_path))}</code>: {len(rows)} runs, "
             f"{len({r['grid_point'] for r in rows})} grid points"
             + (f" × {1 + max(r['mc_sample'] for r in rows if r['mc_sample'] is not None)} Monte Carlo samples"
                if any(r["mc_sample"] is not None for r in rows) else "")
             + f". Pass criteria: {html.escape(spec.criteria.describe())}. Computed by git revision(s) "
             f"{html.escape(', '.join(revisions) or 'unknown')}.</p>")
    success = ["<table><tr><th>law</th><th>passed</th><th>runs</th><th>rate</th></tr>"]
    for law, (p, n) in rates.items():
        success.append(f'<tr><td>{html.escape(law)}</td><td class="num">{p}</td><td class="num">{n}</td>'
                       f'<td class="num">{100.0 * p / n:.1f} %</td></tr>')
    success.append("</table>")
    sections = [
        Section("Success rate per law", scroll_box("".join(success))
                + f'<img alt="success rate per law" src="{success_figure(spec, rows)}">'),
        Section("Metric distributions", f'<img alt="metric distributions" src="{distribution_figure(rows)}">'),
        Section("Sensitivity to the uncertain parameters",
                f'<img alt="sensitivity" src="{sensitivity_figure(rows, spec.uncertain)}">' if spec.uncertain
                else "<p>No plant parameter varies in this campaign: no sensitivity to show.</p>"),
    ]
    worst = worst_cases(spec, rows, spec.report_worst, spec.report_metric)
    # Each worst case is two rows: its values, then the command that re-runs it on a line of
    # its own, the table's full width (a column of commands made the table too wide for a laptop).
    table = ["<table><tr><th>hash</th><th>law</th><th>scenario</th><th>τ [s]</th><th>source</th>"
             f"<th>{html.escape(spec.report_metric)}</th><th>passed</th><th>uncertain parameters</th></tr>"]
    for r in worst:
        params = ", ".join(f'<span class="key">{html.escape(p)}={_fmt(r.get("plant." + p))}</span>'
                           for p in spec.uncertain) or "nominal"
        cmd = run_command(spec_path, by_hash[r["hash"]], out_dir=out_dir)
        table.append(f'<tr><td class="key"><code>{r["hash"]}</code></td><td>{html.escape(str(r["law"]))}</td>'
                     f'<td class="num">{html.escape(str(r["scenario"]))}</td><td class="num">{_fmt(r["tau_s"])}</td>'
                     f'<td>{html.escape(str(r["derivative_source"]))}</td>'
                     f'<td class="num">{_fmt(r.get(spec.report_metric))}</td><td>{_fmt(r.get("passed"))}'
                     f"{' (' + html.escape(str(r['error'])) + ')' if r.get('error') else ''}</td>"
                     f"<td>{params}</td></tr>"
                     f'<tr class="command"><td colspan="8">re-run alone (records a bag of every sample): '
                     f"<code>{html.escape(cmd)}</code></td></tr>")
    table.append("</table>")
    sections.append(Section(f"Worst cases by {spec.report_metric}", scroll_box("".join(table))))
    path.write_text(html_report(f"Campaign {spec.name}", sections, intro_html=intro), encoding="utf-8")
    return path
