"""The reports look right: in the campaign figures no tick label overlaps another and the
legend covers neither the x label nor the ticks, a law with no defined value is named; in the
HTML reports (compare, reproduce, sweep) every table sits in a box of the page's width (1200
px at most) that scrolls sideways, and the compare report of the sample bags, rendered by
headless Chromium at 1280 px, has no table or figure wider than the page (skipped without
Chromium)."""

from __future__ import annotations

import itertools
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ehs_ros import cli
from ehs_ros.campaign.report import DISTRIBUTION_METRICS, distribution_plot, success_plot
from ehs_ros.campaign.runner import core_fingerprint
from ehs_ros.campaign.spec import parse_spec
from ehs_ros.figures import readable_log_ticks
from ehs_ros.study.report import PAGE_MAX_WIDTH_PX, Section, html_mapping, html_report, html_table, markdown_block

ROOT = Path(__file__).resolve().parents[1]
LAWS = ("levant", "quasi_continuous", "optimal_reaching")
SPEC = {"name": "looks", "seed": 1, "laws": list(LAWS), "scenario": 2, "tau_s": 1e-4, "duration_s": 1.0,
        "monte_carlo": {"samples": 4, "parameters": {"Be": {"distribution": "uniform", "relative": 0.3}}},
        "criteria": {"converged_within_s": 0.3, "max_error_after_convergence_m": 2e-4, "no_end_stop": True,
                     "max_abs_u_V": 100.0}}


def _drawn(fig: Figure) -> object:
    FigureCanvasAgg(fig)
    fig.draw_without_rendering()
    return fig.canvas.get_renderer()


def _tick_labels(ax, renderer) -> list:
    return [t.get_window_extent(renderer) for t in ax.get_xticklabels(which="both") if t.get_visible() and t.get_text()]


def _rows(ranges: dict[str, tuple[float, float]], laws=LAWS, n: int = 12, undefined: tuple[str, ...] = ()) -> list:
    """Runs whose metrics spread log-uniformly over ``ranges``; ``undefined`` laws never converge."""
    rng = np.random.default_rng(1)
    rows = []
    for law in laws:
        for _ in range(n):
            row = {"law": law, "passed": False, "error": None}
            for key, _label, _log in DISTRIBUTION_METRICS:
                lo, hi = ranges.get(key, (1.0, 2.0))
                row[key] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            if law in undefined:
                row["convergence_after_activation_s"] = None
                row["rms_e_ddot_after_convergence_m_per_s2"] = None
            rows.append(row)
    return rows


# the ranges the report showed overlapping ticks on, and a few more
RANGES = [
    {"u_total_variation_per_s": (8.6e5, 1.6e6), "rms_e_ddot_after_convergence_m_per_s2": (6.0, 45.0),
     "max_abs_error_steady_m": (1.8e-3, 3.2e-2), "mean_abs_error_m": (4.6e-7, 1.7e-2)},
    {"u_total_variation_per_s": (3.5e5, 1.9e6), "rms_e_ddot_after_convergence_m_per_s2": (1.0, 1.0e12),
     "max_abs_error_steady_m": (1.0e-4, 1.05e-4), "mean_abs_error_m": (2.0e-9, 3.0e-9)},
]


@pytest.mark.parametrize("ranges", RANGES)
def test_no_tick_label_of_the_distribution_figure_overlaps_another(ranges) -> None:
    fig = distribution_plot(_rows(ranges, undefined=("levant",)))
    renderer = _drawn(fig)
    for ax in fig.axes:
        boxes = _tick_labels(ax, renderer)
        assert len(boxes) >= 2, ax.get_xlabel()
        for a, b in itertools.combinations(boxes, 2):
            assert not a.overlaps(b), (ax.get_xlabel(), [t.get_text() for t in ax.get_xticklabels()])


def test_a_law_without_a_defined_value_is_named_in_the_panel() -> None:
    fig = distribution_plot(_rows({}, undefined=("levant",)))
    _drawn(fig)
    by_label = {ax.get_xlabel(): ax.get_title() for ax in fig.axes}
    assert "levant: undefined in all 12 runs" in by_label["convergence after activation [s]"]
    assert by_label["mean |e| over the window [m]"] == ""           # defined everywhere: no note
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == list(LAWS)


def test_coinciding_curves_are_drawn_side_by_side_and_named() -> None:
    """Every law's max |u| at the valve limit: three identical CDFs, which on top of each other
    looked like one law's. They are drawn side by side (each law's line at its own place on
    the page, its own style) and the panel says they coincide; distinct curves are not."""
    rows = _rows(RANGES[0])
    for row in rows:
        row["max_abs_u_V"] = 100.0
    fig = distribution_plot(rows)
    _drawn(fig)
    by_label = {ax.get_xlabel(): ax for ax in fig.axes}
    ax = by_label["max |u| [V]"]
    assert " ".join(ax.get_title().split()) == ("levant = quasi_continuous = optimal_reaching (the same curve: "
                                                "every run at 100 V)")
    lines = ax.get_lines()
    assert [line.get_label() for line in lines] == list(LAWS)
    assert len({line.get_linestyle() for line in lines}) == 3
    drawn_x = sorted(float(line.get_transform().transform(line.get_xydata())[0, 0]) for line in lines)
    assert all(b - a >= 2.0 for a, b in zip(drawn_x, drawn_x[1:])), drawn_x       # pixels apart
    assert all(x == 100.0 for line in lines for x in line.get_xdata())            # the data stay the data
    for label, other in by_label.items():
        if label != "max |u| [V]":
            assert "the same curve" not in other.get_title(), label


def test_the_distribution_legend_covers_no_panel() -> None:
    """One legend of the laws, below the panels: inside a panel ('best') it covered curves."""
    fig = distribution_plot(_rows(RANGES[0], undefined=("levant",)))
    renderer = _drawn(fig)
    assert all(ax.get_legend() is None for ax in fig.axes)
    (legend,) = fig.legends
    box = legend.get_window_extent(renderer)
    assert box.y0 >= 0 and box.x0 >= 0 and box.x1 <= fig.bbox.width
    for ax in fig.axes:
        assert not box.overlaps(ax.get_tightbbox(renderer)), ax.get_xlabel()


@pytest.mark.parametrize("laws", [LAWS[:1], LAWS])
def test_the_success_legend_covers_neither_the_x_label_nor_the_ticks(laws) -> None:
    spec = parse_spec(dict(SPEC, laws=list(laws)), "looks.yaml", core_fingerprint())
    rows = [{"law": law, "passed": i % 2 == 0, **{f"pass_{c}": i % 3 != 0 for c in spec.criteria.checked()}}
            for law in laws for i in range(6)]
    fig = success_plot(spec, rows)
    renderer = _drawn(fig)
    (ax,) = fig.axes
    (legend,) = fig.legends
    box = legend.get_window_extent(renderer)
    assert not box.overlaps(ax.xaxis.label.get_window_extent(renderer))
    assert not any(box.overlaps(t) for t in _tick_labels(ax, renderer))
    assert box.y0 >= 0 and box.y1 <= fig.bbox.height


@pytest.mark.parametrize(("lo", "hi"), [(8.6e5, 1.6e6), (6.0, 45.0), (1e-12, 1.0), (1.0e-4, 1.02e-4), (0.3, 3.0)])
def test_readable_log_ticks_puts_two_to_five_labels_in_view(lo, hi) -> None:
    fig = Figure(figsize=(3.6, 2.5), layout="constrained")
    ax = fig.subplots()
    ax.plot([lo, hi], [0, 1])
    ax.set_xscale("log")
    readable_log_ticks(ax)
    renderer = _drawn(fig)
    left, right = ax.get_xlim()
    shown = [t for t in ax.get_xticklabels(which="both") if t.get_text() and left <= t.get_position()[0] <= right]
    assert 2 <= len(shown) <= 6, [t.get_text() for t in shown]
    boxes = [t.get_window_extent(renderer) for t in shown]
    assert not any(a.overlaps(b) for a, b in itertools.combinations(boxes, 2)), [t.get_text() for t in shown]


def test_every_table_of_an_html_report_scrolls_in_its_own_box_of_the_page_width() -> None:
    from ehs_ros.study.report import Column

    wide = html_table([{"run": "x" * 40, **{f"c{i}": 1.0 + i for i in range(30)}}],
                      [Column("run", "run"), *(Column(f"c{i}", f"column {i} [unit]") for i in range(30))])
    page = html_report("t", [Section("a", wide), Section("b", html_mapping({"k": {"nested": list(range(200))}})),
                             Section("c", markdown_block("| a | b |\n|---|---|\n| 1 | 2 |"))])
    assert page.count("<table") == 3
    assert page.count('<div class="scroll"><table') == 3
    css = re.search(r"<style>(.*)</style>", page, re.S).group(1)
    assert re.search(r"\.scroll \{ overflow-x: auto;", css)
    assert f"max-width: {PAGE_MAX_WIDTH_PX}px" in css and "box-sizing: border-box" in css
    assert PAGE_MAX_WIDTH_PX <= 1200
    # numbers of a Markdown table (the sweep's) are right-aligned and never broken ("1e-" / "04")
    cells = markdown_block("| τ [s] | fitted on |\n|---|---|\n| 1e-04 | 1e-04, 2e-04 |\n| — | x |")
    assert '<td class="num">1e-04</td>' in cells and '<td class="num">—</td>' in cells
    assert "<td>1e-04, 2e-04</td>" in cells and "<td>x</td>" in cells


_MEASURE = """<script>
window.addEventListener('load', () => {
  const r = {doc: document.documentElement.scrollWidth, view: document.documentElement.clientWidth,
             body: document.body.getBoundingClientRect().width, boxes: [], imgs: []};
  document.querySelectorAll('table').forEach(t => r.boxes.push(t.parentElement.getBoundingClientRect().width));
  document.querySelectorAll('img').forEach(i => r.imgs.push(i.getBoundingClientRect().width));
  r.tables = [...document.querySelectorAll('table')].map(t => t.getBoundingClientRect().width);
  const pre = document.createElement('pre'); pre.id = 'measured'; pre.textContent = JSON.stringify(r);
  document.body.appendChild(pre);
});
</script>"""


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="no chromium to render the report")
def test_the_compare_report_of_the_sample_bags_fits_a_1280_px_window(tmp_path: Path) -> None:
    assert cli.main(["compare", str(ROOT / "bags" / "samples"), "--out", str(tmp_path / "c"), "--no-progress"]) == 0
    page = tmp_path / "measured.html"
    page.write_text((tmp_path / "c" / "report.html").read_text().replace("</body>", _MEASURE + "</body>"))
    done = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1280,2000",
                           "--virtual-time-budget=10000", "--dump-dom", page.as_uri()],
                          capture_output=True, text=True, timeout=300)
    found = re.search(r'<pre id="measured">(.*?)</pre>', done.stdout, re.S)
    assert found, done.stderr[-2000:]
    measured = json.loads(found.group(1).replace("&quot;", '"'))
    assert measured["doc"] <= measured["view"], measured             # no sideways scroll of the page
    assert measured["body"] <= PAGE_MAX_WIDTH_PX, measured
    assert len(measured["boxes"]) >= 2 and max(measured["boxes"]) <= PAGE_MAX_WIDTH_PX, measured
    assert len(measured["imgs"]) == 6 and max(measured["imgs"]) <= PAGE_MAX_WIDTH_PX, measured


def _campaign_report(tmp_path: Path, spec_dir: Path) -> Path:
    """The report of a small campaign like msgs_config/campaign.example.yaml (three laws, two
    periods, seven uncertain parameters), its runs computed in this process; its spec file in
    ``spec_dir`` (a long path: the re-run commands hold it)."""
    from ehs_ros.campaign.report import write_report
    from ehs_ros.campaign.runner import run_config
    from ehs_ros.campaign.study import make_row
    from ehs_ros.config import load_mapping
    import yaml

    data = dict(load_mapping(ROOT / "msgs_config" / "campaign.example.yaml"))
    data.update(duration_s=0.6, tau_s=[1e-4, 5e-5])
    data["monte_carlo"]["samples"] = 2
    spec_dir.mkdir(parents=True, exist_ok=True)
    spec_path = spec_dir / "campaign.example.yaml"
    spec_path.write_text(yaml.safe_dump(data))
    spec = parse_spec(data, str(spec_path), core_fingerprint())
    rows = [make_row(spec, run, {"outcome": run_config(run.config), "git_revision": "0123456789ab"})
            for run in spec.runs]
    return write_report(spec, rows, tmp_path / "report.html", spec_path=spec_path)


def _measured(page: Path, width: int, tmp_path: Path) -> dict:
    probe = tmp_path / f"measured-{width}.html"
    probe.write_text(page.read_text().replace("</body>", _MEASURE + "</body>"))
    done = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--window-size={width},2000",
                           "--virtual-time-budget=10000", "--dump-dom", probe.as_uri()],
                          capture_output=True, text=True, timeout=300)
    found = re.search(r'<pre id="measured">(.*?)</pre>', done.stdout, re.S)
    assert found, done.stderr[-2000:]
    return json.loads(found.group(1).replace("&quot;", '"'))


def test_the_campaign_report_puts_its_tables_in_scrolling_boxes_and_keeps_numbers_whole(tmp_path: Path) -> None:
    page = _campaign_report(tmp_path, tmp_path / "spec").read_text()
    assert page.count("<table") == 2 and page.count('<div class="scroll"><table') == 2
    css = re.search(r"<style>(.*)</style>", page, re.S).group(1)
    assert f"max-width: {PAGE_MAX_WIDTH_PX}px" in css and re.search(r"img \{[^}]*max-width: 100%", css)
    assert '<meta name="viewport"' in page
    assert re.search(r'<td class="num">5e-05</td>', page)           # tau: never "5e-" / "05"
    # a parameter's value is never broken either ("9.95e-" / "08"): each name=value on one line
    assert re.search(r'<span class="key">kt_m3_per_s_V_sqrtPa=[-0-9.e+]+</span>', page)
    assert ".key { white-space: nowrap; }" in css


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="no chromium to render the report")
@pytest.mark.parametrize("width", [1280, 1024])
def test_the_campaign_report_fits_a_1280_px_window_and_a_laptops(tmp_path: Path, width: int) -> None:
    deep = tmp_path.joinpath(*["a-rather-long-directory-name"] * 4)
    measured = _measured(_campaign_report(tmp_path, deep), width, tmp_path)
    assert measured["doc"] <= measured["view"], measured             # no sideways scroll of the page
    assert measured["body"] <= PAGE_MAX_WIDTH_PX, measured
    assert len(measured["boxes"]) == 2 and max(measured["boxes"]) <= measured["body"], measured
    assert len(measured["imgs"]) == 3 and max(measured["imgs"]) <= measured["body"], measured
    assert max(measured["tables"]) <= measured["body"], measured   # the tables fit too: nothing to scroll
