"""`ehs-ros sweep` and its library part: the log-log slope fit, the optimal-reaching law on
its nominal triple integrator (theory |e| <= a0*tau^3: slope 3), a short sweep on the plant,
and option validation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ehs_ros import cli
from ehs_ros import reproduction as rp
from ehs_ros.config import ConfigError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ALPHA_R = 70000.0          # alpha*Km - C with the paper's gains [m/s^3]


def test_slope_fit_is_exact_on_a_power_law_and_filters_large_errors():
    taus = [1e-6, 1e-5, 1e-4, 1e-3]
    errors = [50.0 * ALPHA_R * t ** 3 for t in taus]
    errors[-1] = 0.2                                  # saturated point (end stops)
    fit = rp.fit_loglog_slope(taus, errors, max_error_m=1e-4)
    assert fit.taus_s == (1e-6, 1e-5, 1e-4)
    assert fit.slope == pytest.approx(3.0, abs=1e-12)
    assert fit.predict(1e-5) == pytest.approx(50.0 * ALPHA_R * 1e-15, rel=1e-12)
    assert abs(rp.fit_loglog_slope(taus, errors).slope - 3.0) > 0.3  # unfiltered: bent by the outlier
    assert rp.fit_loglog_slope([1e-5, 1e-4], [None, 1.0]) is None    # one usable point: no fit
    assert rp.fit_loglog_slope([1e-5, 1e-4], [0.0, math.inf]) is None


def test_or_on_the_nominal_chain_has_slope_three():
    """laws.md: steady-state |e| <= a0*tau^3 with a0 ~ 50*alpha_r for OR on e''' = alpha_r*U/alpha.
    The sampled limit cycle varies with tau, so a0 varies (we see ~4..170 alpha_r), but the
    fitted exponent over three decades is 3."""
    taus = [1e-6, 1e-5, 1e-4, 1e-3]
    chain = rp.sweep_chain([rp.check_period(t) for t in taus])
    assert 2.5 <= chain.fit.slope <= 3.5
    assert chain.fit.slope == pytest.approx(3.0, abs=0.15)
    a0 = np.array(chain.extra["a0_over_alpha_r"])
    assert np.all((a0 > 1.0) & (a0 < 200.0)), a0
    assert chain.extra["alpha_r_m_per_s3"] == ALPHA_R


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    code = cli.main(["sweep", "--taus", "2e-5,5e-5,1e-4", "--duration", "0.6", "--window-start", "0.3",
                     "--laws", "quasi_continuous,optimal_reaching", "--out", str(out), "--no-progress"])
    assert code == 0
    return out, json.loads((out / "sweep.json").read_text())


def test_sweep_on_the_plant_fits_slope_three_and_orders_the_laws(small_sweep):
    """On the plant, both 3-SMC laws keep the tau^3 scaling of a homogeneous 3-sliding mode
    in this range, and OR is more accurate than QC at every tau (a swapped law would fail)."""
    _, data = small_sweep
    assert data["taus_s"] == [2e-5, 5e-5, 1e-4]
    laws = data["laws"]
    for law in ("quasi_continuous", "optimal_reaching"):
        assert 2.5 <= laws[law]["slope"] <= 3.5, (law, laws[law]["slope"])
        assert laws[law]["tau_s"] == [2e-5, 5e-5, 1e-4]
    for qc, orr in zip(laws["quasi_continuous"]["sup_abs_error_m"], laws["optimal_reaching"]["sup_abs_error_m"]):
        assert orr < qc / 5.0
    # OR at tau = 1e-4 s: micrometres (laws.md: about 3.5 um from the nominal-chain bound)
    assert 1e-7 < laws["optimal_reaching"]["sup_abs_error_m"][-1] < 2e-5
    assert data["nominal_chain"]["tau_s"] == [2e-5, 5e-5, 1e-4]     # (its slope: the test above)


def test_sweep_writes_a_png_and_a_table(small_sweep):
    import matplotlib.image as mpimg
    out, data = small_sweep
    blob = (out / "sweep.png").read_bytes()
    assert blob[:8] == PNG_MAGIC and len(blob) > 20_000
    image = mpimg.imread(out / "sweep.png")
    assert image.shape[1] > 1000 and float(np.std(image[..., :3])) > 0.01
    table = (out / "table.md").read_text()
    assert f"{data['laws']['optimal_reaching']['slope']:.2f}" in table
    assert "| 1e-04 |" in table


@pytest.mark.parametrize("argv, message", [
    (["--taus", "1e-5"], "at least two distinct periods"),
    (["--taus", "1e-5,abc"], "'abc' is not a number of seconds"),
    (["--taus", "0,1e-5"], "--taus=0.0: must be > 0 [s]"),
    (["--window-start", "5"], "window start=5.0: must be in [0 s (activation), 4 s (duration))"),
    (["--scenario", "all"], "this command runs one scenario"),
    (["--scenario", "7"], "scenario '7' unknown"),
    (["--laws", "nested"], "unknown law 'nested'"),
    (["--fit-max-error=-1"], "--fit-max-error=-1.0 m"),
])
def test_bad_sweep_options_exit_2(argv, message, capsys, tmp_path):
    code = cli.main(["sweep", *argv, "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("ehs-ros sweep: error: ") and message in err
    assert not any(tmp_path.iterdir())


def test_parse_taus_sorts_and_deduplicates():
    assert [p.tau_s for p in rp.parse_taus("1e-4, 1e-6,1e-5,1e-4")] == [1e-6, 1e-5, 1e-4]
    with pytest.raises(ConfigError, match="whole number of nanoseconds"):
        rp.parse_taus("1e-5,1.5e-10")


# The numbers of `ehs-ros sweep --laws levant,quasi_continuous,optimal_reaching,pid` (README),
# rounded: the layout the legends must keep clear of.
_TAUS = [1e-06, 2e-06, 5e-06, 1e-05, 2e-05, 5e-05, 1e-04, 2e-04, 5e-04, 1e-03]
_SWEPT = {
    "levant": ([1.35e-08, 8.7e-08, 1.46e-06, 1.35e-05, 1.13e-04, 2.12e-03, 0.017, 0.132, 0.2, 0.221],
               [5.91e-09, 4.71e-08, 7.26e-07, 5.91e-06, 5e-05, 9.5e-04, 8.14e-03, 0.0985, 0.18, 0.205], 4),
    "quasi_continuous": ([9.97e-11, 7.97e-10, 1.25e-08, 9.96e-08, 7.97e-07, 1.24e-05, 9.94e-05, 7.94e-04, 0.0123,
                          0.0884],
                         [9e-11, 7.2e-10, 1.13e-08, 9e-08, 7.2e-07, 1.12e-05, 8.96e-05, 7.14e-04, 0.0109, 0.0713], 7),
    "optimal_reaching": ([3.05e-12, 2.46e-11, 3.76e-10, 2.99e-09, 2.37e-08, 3.55e-07, 2.74e-06, 1.99e-05, 2.26e-04,
                          3.73e-04],
                         [5.78e-13, 4.65e-12, 7.19e-11, 5.74e-10, 4.53e-09, 6.95e-08, 5.32e-07, 3.99e-06, 4.41e-05,
                          1.25e-04], 8),
    "pid": ([3.19e-03] * 8 + [3.2e-03, 3.17e-03], [1.25e-03] * 10, 0),
}
_CHAIN = [3.46e-12, 9.26e-11, 9.75e-10, 3.56e-09, 6.24e-08, 3.83e-08, 3.56e-06, 9.26e-05, 1.26e-03, 7.8e-03]


def _readme_sweep(laws):
    from ehs_ros.study.sweep import LawSweep, fit_loglog_slope
    from ehs_ros.figures import law_style
    extra = {"scenario": "1", "duration_s": 4.0, "window_start_s": 2.0, "fit_max_error_m": 1e-4}
    sweeps = []
    for law in laws:
        sup, mean, n_fit = _SWEPT[law]
        fit = fit_loglog_slope(_TAUS[:n_fit], sup[:n_fit]) if n_fit else None
        sweeps.append(LawSweep(law, law_style(law)[1], list(_TAUS), list(sup), list(mean), [0.0] * 10, fit=fit,
                               extra=dict(extra)))
    chain = LawSweep("optimal_reaching", "nominal chain", list(_TAUS), list(_CHAIN), [None] * 10, [0.0] * 10,
                     fit=fit_loglog_slope(_TAUS, _CHAIN), extra={"alpha_r_m_per_s3": 70000.0})
    return sweeps, chain


@pytest.mark.parametrize("laws", [("levant", "quasi_continuous", "optimal_reaching"),
                                  ("levant", "quasi_continuous", "optimal_reaching", "pid")])
def test_the_sweep_figures_legends_cover_no_data_point_and_no_label(laws, tmp_path):
    """Each panel's legend covers none of the panel's markers or line vertices, nor its
    x label, ticks or the 1 kHz mark, and lies inside the figure (a legend once hid a Levant point)."""
    from matplotlib.figure import Figure

    from ehs_ros import figures as figs
    made: list[Figure] = []
    real_save = figs._save
    figs_save = lambda fig, path: (made.append(fig), real_save(fig, path))[1]  # noqa: E731
    sweeps, chain = _readme_sweep(laws)
    paper = {"levant": 3.3e-5, "quasi_continuous": 1.4e-3, "optimal_reaching": 8.5e-11}
    import unittest.mock
    with unittest.mock.patch.object(figs, "_save", figs_save):
        figs.sweep_figure(sweeps, tmp_path / "sweep.png", chain=chain, paper_mean_m=paper)
    (fig,) = made
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    FigureCanvasAgg(fig)
    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()
    legends = ([ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)
               + [legend for sub in fig.subfigs for legend in sub.legends])
    assert len(legends) >= 2
    page = fig.bbox
    for legend in legends:
        box = legend.get_window_extent(renderer)
        assert page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0 and box.y1 <= page.y1
        for ax in fig.axes:
            for line in ax.get_lines():
                xy = line.get_xydata()
                xy = xy[np.all(np.isfinite(xy), axis=1)]
                if not len(xy) or line.get_linestyle() in ("None", "") and line.get_marker() in ("None", "", None):
                    continue
                if len(xy) == 2 and (xy[0, 0] == xy[1, 0] or xy[0, 1] == xy[1, 1]) and line.get_marker() == "None":
                    continue          # an axhline / axvline across the panel: drawn under everything
                points = ax.transData.transform(xy)
                inside = [(float(x), float(y)) for (x, y), (px, py) in zip(xy, points)
                          if box.x0 <= px <= box.x1 and box.y0 <= py <= box.y1]
                assert not inside, (line.get_label(), inside)
            for label in [ax.xaxis.label, *ax.get_xticklabels(), *ax.texts]:
                if label.get_visible() and label.get_text():
                    assert not box.overlaps(label.get_window_extent(renderer)), label.get_text()
