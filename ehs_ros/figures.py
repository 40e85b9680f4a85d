"""Figures of the reproduction (like the seed paper's Figs 4-11) and of the sampling sweep.

PNG files through matplotlib's Agg renderer (``matplotlib.figure.Figure``, no pyplot state,
no display needed). Colours follow the paper: Levant red, quasi-continuous purple,
optimal reaching blue; the PID baseline grey.

Chattering signals are drawn as min/max envelopes per bucket of samples
(:class:`~ehs_ros.study.traces.Envelope`), so a band shows the chattering amplitude that a
plain decimation would alias away; log panels show max |x| per bucket.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from .study.running import LawRun, solver_label  # noqa: E402
from .study.scenarios import PaperNumbers, Scenario  # noqa: E402
from .study.sweep import LawSweep  # noqa: E402
from .study.traces import TRANSIENT_WINDOW_S, Envelope  # noqa: E402

LAW_STYLE: dict[str, tuple[str, str]] = {
    "levant": ("tab:red", "Levant 3-SMC"),
    "quasi_continuous": ("tab:purple", "quasi-continuous 3-SMC"),
    "optimal_reaching": ("tab:blue", "optimal-reaching 3-SMC"),
    "pid": ("tab:gray", "PID baseline"),
}
DPI = 120


def law_style(law: str) -> tuple[str, str]:
    return LAW_STYLE.get(law, ("tab:green", law))


#: Mantissas of the labelled ticks of a log axis, densest first (readable_log_ticks).
LOG_TICK_MANTISSAS = ((1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0), (1.0, 2.0, 3.0, 5.0), (1.0, 2.0, 5.0),
                      (1.0, 3.0), (1.0,))


def _log_ticks_in(lo: float, hi: float, mantissas: Sequence[float]) -> list[float]:
    first, last = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    return [m * 10.0 ** k for k in range(first, last + 1) for m in mantissas if lo <= m * 10.0 ** k <= hi]


def readable_log_ticks(ax: Any, axis: str = "x", max_labels: int = 5, min_gap: float = 0.18) -> None:
    """Labels on a log axis that never overlap: major ticks at the densest of
    LOG_TICK_MANTISSAS x 10^k that puts 2..``max_labels`` in view, no two closer than
    ``min_gap`` of the view (2 and 3 x 10^k are too close over a decade; a label such as
    ``2x10^-3`` takes ~15 % of a panel a third of a page wide), labelled so; every few
    decades when even the decades are too many; plain evenly spaced values (``1.2``,
    ``1.4`` x 10^6) when the view is too narrow for two of them. The minor ticks are
    unlabelled. Call it once the data (and the limits) are set."""
    from matplotlib import ticker

    target = ax.xaxis if axis == "x" else ax.yaxis
    ax.autoscale_view()          # the limits of the log scale (matplotlib updates them lazily)
    lo, hi = sorted(ax.get_xlim() if axis == "x" else ax.get_ylim())
    if not (lo > 0.0 and math.isfinite(hi) and hi > lo):
        return
    span = math.log10(hi / lo)

    def readable(ticks: list[float]) -> bool:
        gaps = np.diff(np.log10(ticks))
        return 2 <= len(ticks) <= max_labels and bool(np.all(gaps >= min_gap * span))

    chosen = next((t for t in (_log_ticks_in(lo, hi, m) for m in LOG_TICK_MANTISSAS) if readable(t)), None)
    if chosen is not None:
        target.set_major_locator(ticker.FixedLocator(chosen))
        target.set_major_formatter(ticker.LogFormatterSciNotation(labelOnlyBase=False,
                                                                  minor_thresholds=(math.inf, math.inf)))
    elif span >= 1.0:                                          # many decades: every one or few
        target.set_major_locator(ticker.LogLocator(base=10.0, numticks=max_labels))
        target.set_major_formatter(ticker.LogFormatterSciNotation())
    else:                                                      # narrow: evenly spaced values
        target.set_major_locator(ticker.MaxNLocator(nbins=max_labels - 1, steps=[1, 2, 2.5, 5, 10]))
        formatter = ticker.ScalarFormatter(useMathText=True)
        formatter.set_powerlimits((-2, 3))
        target.set_major_formatter(formatter)
    target.set_minor_locator(ticker.LogLocator(base=10.0, subs="auto", numticks=100))
    target.set_minor_formatter(ticker.NullFormatter())


def _band(ax, env: Envelope, name: str, color: str, scale: float = 1.0, t_offset: float = 0.0) -> None:
    t = env.t - t_offset
    lo, hi = env.low[name] * scale, env.high[name] * scale
    ax.fill_between(t, lo, hi, color=color, alpha=0.6, linewidth=0.8, edgecolor=color)


def _abs_log(ax, env: Envelope, name: str, color: str) -> None:
    y = env.abs_max(name)
    y = np.where(y > 0.0, y, np.nan)
    ax.semilogy(env.t, y, color=color, linewidth=0.8)


#: draws one signal of an envelope on an axes in a colour: _band, _band_scaled(k) or _abs_log
Draw = Callable[[Any, Envelope, str, str], None]


def _band_scaled(scale: float) -> Draw:
    """:func:`_band` with the signal multiplied by ``scale`` (a unit change: 1e3 for mm)."""
    return lambda ax, env, name, color: _band(ax, env, name, color, scale)


def _handles(runs: Sequence[LawRun]) -> list[Line2D]:
    return [Line2D([], [], color=law_style(r.law)[0], linewidth=2.5, label=law_style(r.law)[1]) for r in runs]


def _title(scenario: Scenario, runs: Sequence[LawRun], what: str) -> str:
    r = scenario.reference
    offset = f" + {r.offset_m * 1e3:g} mm" if r.offset_m else ""
    act = f", controller on at {scenario.activation_delay_s:g} s" if scenario.activation_delay_s else ""
    solver = solver_label(runs[0].settings) if runs else ""
    tau = runs[0].tau_s if runs else math.nan
    return (f"Scenario {scenario.id}: {what}\n"
            f"y_d = {r.amplitude_m * 1e3:g} mm·sin({r.frequency_rad_per_s:.4g} t){offset}{act}; "
            f"τ = {tau:g} s, {solver}")


def _save(fig: Figure, path: Path, dpi: int = DPI, fast: bool = False) -> Path:
    """PNG at ``dpi``, drawn once: the pixels of ``fig.savefig(path, dpi=dpi)`` (tested), without
    its second pass over every artist (savefig draws once with rendering off so that the layout
    engine can place the axes, then again; Agg's canvas draw runs the layout and renders in one
    pass). ``fast``: light zlib compression."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image, PngImagePlugin

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
    options: dict[str, Any] = {"compress_level": 1} if fast else {}
    Image.fromarray(np.asarray(canvas.buffer_rgba())).save(path, format="png", pnginfo=info,
                                                            dpi=(dpi, dpi), **options)
    return path


def output_figure(scenario: Scenario, runs: Sequence[LawRun], path: Path) -> Path:
    """Fig 4 / 8: output y against the reference, with a zoom on the transient."""
    fig = Figure(figsize=(12, 5.5), layout="constrained")
    ax, inset = fig.subplots(1, 2, gridspec_kw={"width_ratios": (2.2, 1.0)})
    env0 = runs[0].traces.overview
    ax.plot(env0.t, env0.high["y_d"] * 1e3, "k--", linewidth=1.2, label="reference y_d")
    for run in runs:
        _band(ax, run.traces.overview, "y", law_style(run.law)[0], 1e3)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("piston position y [mm]")
    ax.set_title(_title(scenario, runs, "output y and reference y_d"), fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(handles=[Line2D([], [], color="k", linestyle="--", label="reference y_d")] + _handles(runs),
              loc="best", fontsize=9)
    tr0 = runs[0].traces.transient
    inset.plot(tr0.t, tr0.high["y_d"] * 1e3, "k--", linewidth=1.0)
    for run in runs:
        _band(inset, run.traces.transient, "y", law_style(run.law)[0], 1e3)
    inset.set_title(f"zoom: {TRANSIENT_WINDOW_S:g} s after activation", fontsize=9)
    inset.set_xlabel("time t [s]")
    inset.set_ylabel("piston position y [mm]")
    inset.grid(True, alpha=0.3)
    return _save(fig, path)


_SIGNALS = {
    "e": ("tracking error e = y − y_d", "e [mm]", 1e3, "max |e| per bucket [m]", "e"),
    "e_dot": ("first derivative ė", "ė [mm/s]", 1e3, "max |ė| per bucket [m/s]", "e_dot"),
    "e_ddot": ("second derivative ë", "ë [m/s²]", 1.0, "max |ë| per bucket [m/s²]", "e_ddot"),
}


def signal_figure(scenario: Scenario, runs: Sequence[LawRun], name: str, path: Path,
                  paper: PaperNumbers | None = None) -> Path:
    """Figs 5-7 / 9-11: e, ė or ë: the transient (linear, min/max band) and the whole run
    (log of max |x| per bucket). For e, the paper's mean |e| is drawn dotted per law."""
    what, ylabel, scale, loglabel, key = _SIGNALS[name]
    fig = Figure(figsize=(10, 7.5), layout="constrained")
    ax1 = fig.add_subplot(2, 1, 1)
    ax2 = fig.add_subplot(2, 1, 2)
    for run in runs:
        color = law_style(run.law)[0]
        _band(ax1, run.traces.transient, key, color, scale)
        _abs_log(ax2, run.traces.overview, key, color)
    ax1.set_title(_title(scenario, runs, what), fontsize=10)
    ax1.set_xlabel("time t [s]")
    ax1.set_ylabel(ylabel)
    ax1.grid(True, alpha=0.3)
    ax1.legend(handles=_handles(runs), fontsize=9, loc="best")
    handles = _handles(runs)
    if name == "e" and paper is not None:
        for run in runs:
            value = paper.mean_abs_error_m.get(run.law)
            if value:
                ax2.axhline(value, color=law_style(run.law)[0], linestyle=":", linewidth=1.5)
        handles.append(Line2D([], [], color="k", linestyle=":", label="paper's mean |e| (same colour)"))
        for run in runs:
            value = run.metrics.get("mean_abs_error_m")
            if value:
                ax2.axhline(value, color=law_style(run.law)[0], linestyle="--", linewidth=1.0, alpha=0.8)
        handles.append(Line2D([], [], color="k", linestyle="--", label="our mean |e| (same colour)"))
    if scenario.activation_delay_s:
        ax2.axvline(scenario.activation_delay_s, color="k", linewidth=0.6, alpha=0.5)
    spp = runs[0].traces.overview.samples_per_point
    ax2.set_title(f"whole run, log scale: max |{'e' if name == 'e' else ('ė' if name == 'e_dot' else 'ë')}| "
                  f"over buckets of {spp} samples ({spp * runs[0].tau_s:.3g} s)", fontsize=9)
    ax2.set_xlabel("time t [s]")
    ax2.set_ylabel(loglabel)
    ax2.grid(True, which="both", alpha=0.25)
    ax2.legend(handles=handles, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3)
    return _save(fig, path)


def chattering_figure(scenario: Scenario, runs: Sequence[LawRun], path: Path) -> Path:
    """Every sample of u and ë over a short steady-state window, one row per law."""
    fig = Figure(figsize=(10, 1.9 * len(runs) + 1.2), layout="constrained")
    axes = fig.subplots(len(runs), 2, squeeze=False, sharex=True)
    for i, run in enumerate(runs):
        d = run.traces.detail
        color, label = law_style(run.law)
        t0 = d["t"][0] if len(d["t"]) else 0.0
        tm = (d["t"] - t0) * 1e3
        axes[i, 0].step(tm, d["u"], where="post", color=color, linewidth=0.8)
        axes[i, 0].set_ylabel("u [V]")
        axes[i, 0].ticklabel_format(axis="y", useOffset=False)
        axes[i, 0].set_title(f"{label}: valve voltage u (held over each τ)", fontsize=9)
        axes[i, 1].plot(tm, d["e_ddot"], color=color, linewidth=0.8)
        axes[i, 1].set_ylabel("ë [m/s²]")
        axes[i, 1].set_title(f"{label}: ë", fontsize=9)
        for ax in axes[i]:
            ax.grid(True, alpha=0.3)
    start = runs[0].traces.detail["t"][0] if len(runs[0].traces.detail["t"]) else 0.0
    for ax in axes[-1]:
        ax.set_xlabel(f"time since t = {start:.4g} s [ms]")
    fig.suptitle(_title(scenario, runs, "chattering in steady state, every sample"), fontsize=10)
    return _save(fig, path)


def scenario_figures(scenario: Scenario, runs: Sequence[LawRun], out_dir: Path,
                     paper: PaperNumbers | None = None) -> list[Path]:
    """All figures of one scenario into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    prefix = out_dir / f"scenario{scenario.id}"
    paths = [output_figure(scenario, runs, Path(f"{prefix}_output.png"))]
    for name in ("e", "e_dot", "e_ddot"):
        paths.append(signal_figure(scenario, runs, name, Path(f"{prefix}_{name}.png"), paper))
    paths.append(chattering_figure(scenario, runs, Path(f"{prefix}_chattering.png")))
    return paths


def sweep_figure(sweeps: Sequence[LawSweep], path: Path, chain: LawSweep | None = None,
                 paper_mean_m: Mapping[str, float] | None = None, a0_over_alpha_r: float = 50.0) -> Path:
    """Log-log accuracy against the control period: steady-state sup|e| with the fitted
    lines (slope in the legend) and mean|e|; the OR law on its nominal chain and the
    a0*tau^3 bound beside them; the paper's mean |e| dotted; 1 kHz marked. Each panel's
    legend sits below it, outside the axes: inside, wherever it went, it hid data points (a
    Levant point, the PID baseline) or the 1 kHz mark for some set of laws."""
    fig = Figure(figsize=(12, 6.4), layout="constrained")
    panels: Any = fig.subfigures(1, 2)            # an array of the two SubFigures
    left, right = panels
    ax1 = left.add_subplot()
    ax2 = right.add_subplot()
    all_taus = sorted({t for s in sweeps for t in s.taus_s} | (set(chain.taus_s) if chain else set()))
    for s in sweeps:
        color, label = law_style(s.law)
        taus = np.array(s.taus_s)
        sup = np.array([np.nan if v is None else v for v in s.sup_abs_error_m], dtype=float)
        mean = np.array([np.nan if v is None else v for v in s.mean_abs_error_m], dtype=float)
        fit_label = "" if s.fit is None else f": slope {s.fit.slope:.2f}"
        ax1.loglog(taus, sup, "o", color=color, label=f"{label}{fit_label}")
        if s.fit is not None:
            ft = np.array(s.fit.taus_s)
            ax1.loglog(ft, s.fit.predict(ft), "-", color=color, linewidth=1.2)
        ax2.loglog(taus, mean, "o-", color=color, label=label, linewidth=1.0)
    if chain is not None:
        taus = np.array(chain.taus_s)
        sup = np.array([np.nan if v is None else v for v in chain.sup_abs_error_m], dtype=float)
        slope = "" if chain.fit is None else f": slope {chain.fit.slope:.2f}"
        ax1.loglog(taus, sup, "s", color="tab:cyan", markerfacecolor="none",
                   label=f"OR on nominal chain e‴ = α_r·U/α{slope}")
        if chain.fit is not None:
            ax1.loglog(taus, chain.fit.predict(taus), "--", color="tab:cyan", linewidth=1.0)
        alpha_r = chain.extra.get("alpha_r_m_per_s3")
        if alpha_r:
            tt = np.array([all_taus[0], all_taus[-1]])
            ax1.loglog(tt, a0_over_alpha_r * alpha_r * tt ** 3, "k:", linewidth=1.0,
                       label=f"{a0_over_alpha_r:g}·α_r·τ³ (laws.md bound)")
    if paper_mean_m:
        for law, value in paper_mean_m.items():
            if any(s.law == law for s in sweeps):
                ax2.axhline(value, color=law_style(law)[0], linestyle=":", linewidth=1.5)
        ax2.plot([], [], "k:", label="paper's mean |e| (same colour; whole 20 s run)")
    for ax in (ax1, ax2):
        ax.axvline(1e-3, color="k", linewidth=0.6, alpha=0.5)
        ax.text(1e-3, 0.02, " 1 kHz", transform=ax.get_xaxis_transform(), fontsize=8, ha="right")
        ax.set_xlabel("control period τ [s]")
        ax.grid(True, which="both", alpha=0.25)
    s0 = sweeps[0] if sweeps else None
    window = f"t ≥ {s0.extra.get('window_start_s'):g} s of {s0.extra.get('duration_s'):g} s" if s0 else ""
    fit_note = (f"lines: least squares on points with sup|e| ≤ {s0.extra.get('fit_max_error_m'):g} m"
                if s0 and s0.extra.get("fit_max_error_m") else "lines: least squares on all points")
    ax1.set_ylabel("steady-state sup |e| [m]")
    ax1.set_title(f"sup |e| over {window} (scenario {s0.extra.get('scenario') if s0 else '?'})\n{fit_note}",
                  fontsize=9)
    ax2.set_ylabel("steady-state mean |e| [m]")
    ax2.set_title(f"mean |e| over {window}", fontsize=9)
    for panel, ax in ((left, ax1), (right, ax2)):
        panel.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=8)
    return _save(fig, path)


# ============================================================================ compare: runs overlaid
COMPARE_POINTS = 2000
COMPARE_DPI = 100
_CYCLE = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive",
          "tab:cyan", "tab:gray")


def run_colors(runs: Sequence) -> list[str]:
    """The paper's law colours when each run has its own law, else a colour cycle."""
    laws = [r.law for r in runs]
    if len(set(laws)) == len(laws) and all(law in LAW_STYLE for law in laws):
        return [LAW_STYLE[law][0] for law in laws]
    return [_CYCLE[i % len(_CYCLE)] for i in range(len(runs))]


def _run_label(run) -> str:
    return f"{run.label} ({run.law})" if run.law and run.law not in run.label else run.label


def compare_figures(runs: Sequence, diffs: Sequence, out_dir: Path) -> list[tuple[Path, str]]:
    """The runs of a comparison overlaid on their time axes (seconds from the first sample):
    y with y_d, e (linear and log |e|), ė and ë, u, P1 and P2, and each run minus the first on
    the common grid. Min/max bands per bucket of samples (chattering stays visible)."""
    out_dir = Path(out_dir)
    colors = run_colors(runs)
    envs = [Envelope.of(r.t, r.signals, n_points=COMPARE_POINTS) for r in runs]
    handles = [Line2D([], [], color=c, linewidth=2.5, label=_run_label(r)) for r, c in zip(runs, colors)]
    made: list[tuple[Path, str]] = []

    def finish(fig: Figure, axes, name: str, caption: str, legend_extra: Sequence[Line2D] = (),
               shown: Sequence[Line2D] | None = None) -> None:
        for ax in np.ravel(axes):
            ax.grid(True, which="both", alpha=0.25)
        np.ravel(axes)[-1].set_xlabel("time since the first sample t [s]")
        np.ravel(axes)[0].legend(handles=[*(handles if shown is None else shown), *legend_extra], fontsize=8,
                                 loc="best")
        made.append((_save(fig, out_dir / name, COMPARE_DPI, fast=True), caption))

    # y with y_d
    fig = Figure(figsize=(11, 4.6), layout="constrained")
    ax = fig.subplots()
    drawn_refs: list[np.ndarray] = []
    for env, c in zip(envs, colors):
        if "y" in env.low:
            _band(ax, env, "y", c, 1e3)
        if "y_d" in env.high:
            ref = env.high["y_d"]
            if not any(d.shape == ref.shape and np.allclose(d, ref, rtol=0, atol=1e-9) for d in drawn_refs):
                ax.plot(env.t, ref * 1e3, "--", color="k" if not drawn_refs else c, linewidth=1.0)
                drawn_refs.append(ref)
    ax.set_ylabel("piston position y [mm]")
    ax.set_title("output y (bands: min/max per bucket) and reference y_d (dashed)", fontsize=10)
    finish(fig, ax, "compare_output.png", "Output y and reference y_d",
           [Line2D([], [], color="k", linestyle="--", label="reference y_d")])

    def stacked(name: str, caption: str, panels: Sequence[tuple[str, str, str, Draw]],
                layers: Sequence[tuple[Envelope, str]] | None = None, shown: Sequence[Line2D] | None = None) -> None:
        """Two panels on one time axis. ``panels``: (signal, y label, title, draw) each, with
        ``draw(ax, envelope, signal, colour)``; every layer (envelope, colour; default: the runs)
        is drawn in each panel whose signal it holds; ``shown``: the legend's runs (default all)."""
        fig = Figure(figsize=(11, 7), layout="constrained")
        axes = fig.subplots(2, 1, sharex=True)
        for ax, (signal, ylabel, title, draw) in zip(axes, panels):
            for env, color in layers if layers is not None else list(zip(envs, colors)):
                if signal in env.low:
                    draw(ax, env, signal, color)
            ax.set_ylabel(ylabel)
            ax.set_title(title, fontsize=10)
        finish(fig, axes, name, caption, shown=shown)

    stacked("compare_e.png", "Tracking error e (linear) and |e| (log scale)",
            [("e", "tracking error e [mm]", "tracking error e = y − y_d", _band_scaled(1e3)),
             ("e", "max |e| per bucket [m]", "|e| on a log scale", _abs_log)])
    stacked("compare_derivatives.png", "Derivatives of the error: ė and ë",
            [("e_dot", "ė [mm/s]", "first derivative ė", _band_scaled(1e3)),
             ("e_ddot", "ë [m/s²]", "second derivative ë", _band)])

    # u
    fig = Figure(figsize=(11, 4.6), layout="constrained")
    ax = fig.subplots()
    for env, c in zip(envs, colors):
        _band(ax, env, "u", c)
    ax.set_ylabel("valve voltage u [V]")
    ax.set_title("control u (min/max band per bucket)", fontsize=10)
    finish(fig, ax, "compare_u.png", "Valve voltage u")

    any_p = any("P1" in env.low or "P2" in env.low for env in envs)
    stacked("compare_pressures.png", "Chamber pressures P1 and P2",
            [("P1", "P1 [MPa]", "chamber pressure P1 (cap side)" + ("" if any_p else ": not recorded"),
              _band_scaled(1e-6)),
             ("P2", "P2 [MPa]", "chamber pressure P2 (rod side)", _band_scaled(1e-6))])

    # run-to-run difference
    if diffs:
        ref = diffs[0].reference
        labels = [r.label for r in runs]
        stacked("compare_difference.png", f"Run-to-run difference (each run minus {ref})",
                [("de", "Δe [m]", f"run − {ref}: tracking error, on the common time axis", _band),
                 ("du", "Δu [V]", f"run − {ref}: valve voltage", _band)],
                [(Envelope.of(d.t, {"de": d.e_diff, "du": d.u_diff}, n_points=COMPARE_POINTS),
                  colors[labels.index(d.run)]) for d in diffs],
                shown=[handles[labels.index(d.run)] for d in diffs])   # the reference has no curve here
    return made


def open_loop_figure(t: np.ndarray, u_recorded: np.ndarray, u_new: np.ndarray, path: Path,
                     recorded_label: str, new_label: str) -> Path:
    """A law run on recorded measurements: its command beside the recorded one, and the difference."""
    fig = Figure(figsize=(11, 7), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    env = Envelope.of(t, {"rec": u_recorded, "new": u_new, "diff": u_new - u_recorded}, n_points=COMPARE_POINTS)
    _band(ax1, env, "rec", "tab:gray")
    _band(ax1, env, "new", "tab:blue")
    ax1.legend(handles=[Line2D([], [], color="tab:gray", linewidth=2.5, label=f"recorded: {recorded_label}"),
                        Line2D([], [], color="tab:blue", linewidth=2.5, label=f"open loop: {new_label}")],
               fontsize=8, loc="best")
    ax1.set_ylabel("valve voltage u [V]")
    ax1.set_title("open loop: the law on the recorded measurements, sample by sample", fontsize=10)
    _band(ax2, env, "diff", "tab:red")
    ax2.set_ylabel("u_new − u_recorded [V]")
    ax2.set_xlabel("time since the first sample t [s]")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.25)
    return _save(fig, path, COMPARE_DPI, fast=True)
