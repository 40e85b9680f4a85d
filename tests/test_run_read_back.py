"""ehs-ros run's read-back of a finished run (no DDS): the metrics it prints, and the note
when the plant's safety supervisor cut the run, in the words of ehs-ros compare and evaluate.

The levant sample bag (bags/samples) is a run the supervisor cut: Levant with the paper's
gains overshoots and the plant hit its soft stroke limit (valve neutral, disarmed) at
t = 1.896 s.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from ehs_ros.commands.run import _read_back
from ehs_ros.reproduction import load_scenarios, select_scenario
from ehs_ros.runs import read_run, safety_cut_note

SAMPLES = Path(__file__).resolve().parents[1] / "bags" / "samples"
pytestmark = pytest.mark.skipif(not SAMPLES.is_dir(), reason="bags/samples not generated (bags/make_samples.py)")


def _read_back_of(bag: Path, law: str, json_path: Path) -> int:
    args = argparse.Namespace(namespace=read_run(bag).namespace, tolerance=1e-4, law=law, mode="lockstep", rate=1000.0,
                              json=json_path)
    scenario = select_scenario("2", load_scenarios())
    return _read_back(args, scenario, bag, None, 1.0, False, False, None)


def test_run_says_the_safety_cut_beside_its_metrics(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = SAMPLES / "levant-s2"
    (cut,) = read_run(bag).valve_neutral_events()
    _read_back_of(bag, "levant", tmp_path / "m.json")
    out = capsys.readouterr().out
    metrics_at = out.index("recorded run (levant, scenario 2, lockstep):")
    note = ("note: CUT BY THE PLANT'S SAFETY SUPERVISOR: stroke_limit at t = 1.896 s: valve neutral, disarmed")
    assert note in out and out.index(note) > metrics_at
    assert f"note: {safety_cut_note([cut])}" in out
    assert "Its metrics include the time from t = 1.896 s on when the valve did not follow the law" in out
    data = json.loads((tmp_path / "m.json").read_text())
    assert [e["event"] for e in data["cut_by_safety_supervisor"]] == ["stroke_limit"]
    assert data["cut_by_safety_supervisor"][0]["t_s"] == pytest.approx(1.896)


def test_run_of_a_run_not_cut_has_no_note(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = SAMPLES / "optimal_reaching-s2"
    assert read_run(bag).valve_neutral_events() == []
    _read_back_of(bag, "optimal_reaching", tmp_path / "m.json")
    out = capsys.readouterr().out
    assert "recorded run (optimal_reaching, scenario 2, lockstep):" in out
    assert "safety supervisor" not in out.lower()
    assert json.loads((tmp_path / "m.json").read_text())["cut_by_safety_supervisor"] == []
