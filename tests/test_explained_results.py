"""A result explains itself: a metric without a value says why, and a run set beside the
paper's numbers that is not comparable with them is flagged (study.scoring, reproduce)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ehs_ros.commands import reproduce
from ehs_ros.study.scoring import not_comparable_with_paper, why_no_value


def test_a_run_that_never_converges_says_why_its_convergence_time_is_missing():
    metrics = {"convergence_time_s": None, "convergence_tolerance_m": 1e-4, "tau_s": 1e-3}
    (line,) = why_no_value(metrics, "optimal_reaching")
    assert line.startswith("optimal_reaching never stays within 0.0001 m at 1 kHz")
    assert "--tolerance" in line
    assert why_no_value({**metrics, "convergence_time_s": 0.5}, "optimal_reaching") == []


def test_another_duration_or_period_is_not_comparable_with_the_paper():
    same = {"duration_s": 20.0, "tau_s": 1e-5}
    assert not_comparable_with_paper(same, 20.0, 1e-5) is None
    assert "ran 5 s" in not_comparable_with_paper({**same, "duration_s": 5.0}, 20.0, 1e-5)
    assert "τ = 0.001 s" in not_comparable_with_paper({**same, "tau_s": 1e-3}, 20.0, 1e-5)


def test_reproduce_prints_the_notes_under_its_table(tmp_path: Path, capsys):
    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    args = parser.parse_args(["--scenario", "1", "--laws", "optimal_reaching,pid", "--tau", "1e-3",
                              "--duration", "2", "--out", str(tmp_path), "--no-figures", "--no-progress"])
    assert reproduce.run(args) == 0
    out = capsys.readouterr().out
    assert "scenario 1 optimal_reaching: not comparable with the paper's numbers: it ran 2 s" in out
    assert "scenario 1 pid: — : pid never stays within 0.0001 m at 1 kHz" in out
    assert "scenario 1 pid: — : the paper reports no pid run" in out
    table = (tmp_path / "table.md").read_text(encoding="utf-8")
    assert "not comparable with the paper's numbers" in table
    assert "not comparable with the paper&#x27;s numbers" in (tmp_path / "report.html").read_text(encoding="utf-8")


def test_compare_flags_the_sample_bags_beside_the_paper_and_says_why_t_conv_is_missing(tmp_path: Path, capsys):
    from ehs_ros import cli

    root = Path(__file__).resolve().parents[1]
    assert cli.main(["compare", str(root / "bags" / "samples"), "--out", str(tmp_path), "--no-figures",
                     "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert ("note: optimal_reaching-s2: not comparable with the paper's numbers: it ran 3 s, "
            "the paper's scenario 20 s") in out
    assert "note: optimal_reaching-s2: — : optimal_reaching never stays within 0.0001 m at 1 kHz" in out
    assert "note: levant-s2: CUT BY THE PLANT'S SAFETY SUPERVISOR: stroke_limit at t = 1.896 s" in out
    assert "not comparable with the paper's numbers" in (tmp_path / "table.md").read_text(encoding="utf-8")


def test_a_figure_drawn_once_has_the_pixels_of_savefig(tmp_path: Path, monkeypatch):
    """figures._save draws each figure once (Agg canvas) instead of savefig's two passes: the
    PNGs of a scenario's figures are pixel for pixel those of ``fig.savefig``."""
    import numpy as np
    from PIL import Image

    from ehs_ros import figures as figs
    from ehs_ros import reproduction as rp
    from ehs_ros.validation import check_period

    scenario = rp.select_scenarios("2", rp.load_scenarios())[0]
    run = rp.run_law(scenario, "optimal_reaching", check_period(tau_s=1e-4), duration_s=1.0)
    paper = rp.load_paper_results().get("2")
    paths = figs.scenario_figures(scenario, [run], tmp_path / "once", paper)

    def with_savefig(fig, path, dpi=figs.DPI, fast=False):  # type: ignore[no-untyped-def]
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
        return path

    monkeypatch.setattr(figs, "_save", with_savefig)
    references = figs.scenario_figures(scenario, [run], tmp_path / "savefig", paper)
    assert len(paths) == len(references) == 5
    for path, ref in zip(paths, references):
        once = np.asarray(Image.open(path).convert("RGBA"))
        reference = np.asarray(Image.open(ref).convert("RGBA"))
        assert once.shape == reference.shape and np.array_equal(once, reference), path.name
