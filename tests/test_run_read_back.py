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


MISSED = {"due": 5001, "taken": 4650, "missed": 351, "share": 351 / 5001, "longest_gap_s": 0.0123,
          "period_s": 0.001}


def _with_missed_ticks(monkeypatch: pytest.MonkeyPatch, record: dict | None) -> None:
    """The sample bag as if its completeness record carried the realtime plant's missed ticks."""
    import ehs_ros.runs as runs

    real = runs.read_run

    def read(*args, **kwargs):
        run = real(*args, **kwargs)
        run.completeness = {**(run.completeness or {}), "missed_ticks": record}
        return run

    monkeypatch.setattr(runs, "read_run", read)


def test_run_says_its_missed_ticks_in_one_loud_line_apart_from_the_cuts(tmp_path: Path, capsys, monkeypatch) -> None:
    _with_missed_ticks(monkeypatch, MISSED)
    _read_back_of(SAMPLES / "optimal_reaching-s2", "optimal_reaching", tmp_path / "m.json")
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if "MISSED TICKS" in line]
    assert len(lines) == 1, out
    assert "missed 351 of 5001 ticks at 1000 Hz (7.02 %), longest gap 12.3 ms" in lines[0]
    assert "not safety cuts" in lines[0] and "safety supervisor" not in out.lower()
    assert json.loads((tmp_path / "m.json").read_text())["missed_ticks"] == MISSED


def test_run_without_missed_ticks_says_nothing_of_them(tmp_path: Path, capsys, monkeypatch) -> None:
    _with_missed_ticks(monkeypatch, {**MISSED, "missed": 0, "taken": 5001, "share": 0.0})
    _read_back_of(SAMPLES / "optimal_reaching-s2", "optimal_reaching", tmp_path / "m.json")
    out = capsys.readouterr().out
    assert "missed ticks" not in out.lower() and "note:" not in out


def test_compare_and_evaluate_name_the_missed_ticks_beside_the_cut(tmp_path: Path, monkeypatch) -> None:
    from ehs_ros.study import comparison as cmp
    from ehs_ros.study.scenarios import load_paper_results, load_scenarios

    _with_missed_ticks(monkeypatch, MISSED)
    import ehs_ros.runs as runs

    series = [cmp.from_recorded(runs.read_run(SAMPLES / name), load_scenarios(), label=name)
              for name in ("levant-s2", "optimal_reaching-s2")]
    series[1].missed_ticks = None                      # the second run: none recorded
    comparison = cmp.compare(series, load_paper_results())
    text = cmp.print_summary(comparison)
    notes = [line for line in text.splitlines() if line.startswith("note: ")]
    assert any("levant-s2: CUT BY THE PLANT'S SAFETY SUPERVISOR" in n for n in notes)
    (missed,) = [n for n in notes if "MISSED TICKS" in n]
    assert missed.startswith("note: levant-s2: MISSED TICKS: the plant missed 351 of 5001")
    assert comparison.as_json()["runs"][0]["missed_ticks"] == MISSED


def test_a_realtime_run_quotes_the_machine_check_it_was_made_on(tmp_path: Path, capsys) -> None:
    """ehs-ros run --mode realtime makes the check first (args.machine_check): the summary
    quotes its floor, the JSON holds it; the plant gets it as one parameter string."""
    from ehs_ros.nodes._harness import format_parameter
    from ehs_ros.realtime_check import from_dict

    check = {"rate_hz": 1000.0, "duration_s": 2.0, "priority": 50, "fifo_granted": True, "fifo": "granted",
             "wakeup_request_granted": True, "wakeup_request": "held", "due": 2001, "taken": 2001, "missed": 0,
             "late": 2, "lateness_us": {"p50": 2.0, "p99": 13.0, "p99.9": 419.0, "max": 1017.8},
             "distribution": {"0-10 us": 1990}, "longest_gap_ms": 2.0,
             "machine": {"load_before": 0.3, "load_after": 0.3, "idle_pct": 80.0, "steal_pct": 0.1},
             "floor_us": 419.0, "max_rate_hz": 1193.3, "held": True, "notes": ["it's quoted"]}
    bag = SAMPLES / "optimal_reaching-s2"
    args = argparse.Namespace(namespace=read_run(bag).namespace, tolerance=1e-4, law="optimal_reaching",
                              mode="realtime", rate=1000.0, json=tmp_path / "m.json", machine_check=check)
    _read_back(args, select_scenario("2", load_scenarios()), bag, None, 1.0, False, False, None)
    out = capsys.readouterr().out
    assert f"  {from_dict(check).summary_line()}" in out.splitlines()
    assert "machine check (2 s bare loop at 1000 Hz, SCHED_FIFO 50): floor 419 us, holds about 1193 Hz" in out
    assert json.loads((tmp_path / "m.json").read_text())["machine_check"] == check
    import yaml
    text = json.dumps(check)
    assert yaml.safe_load(format_parameter(text)) == text      # -p machine_check:=<this> reads back as the string


def test_evaluate_says_the_recordings_missed_ticks_once(tmp_path: Path, capsys, monkeypatch) -> None:
    from ehs_ros import cli

    _with_missed_ticks(monkeypatch, MISSED)
    assert cli.main(["evaluate", str(SAMPLES / "optimal_reaching-s2"), "--law", "pid", "--open-loop-only",
                     "--no-figures", "--out", str(tmp_path / "ev")]) == 0
    out = capsys.readouterr().out
    assert out.count("MISSED TICKS") == 1 and "missed 351 of 5001 ticks" in out
    assert json.loads((tmp_path / "ev" / "evaluate.json").read_text())["missed_ticks"] == MISSED


def test_a_realtime_runs_stale_policy_and_its_bound_are_one_line() -> None:
    run = read_run(SAMPLES / "optimal_reaching-s2")
    assert run.stale_policy_line() is None                           # lockstep: no stale timeout
    run.plant_settings = {**run.plant_settings, "stale_timeout_s": 0.02,
                          "supervisor": {"valve_limit_V": 100.0, "stale_ramp_V_per_s": 5000.0}}
    assert run.stale_policy_line() == ("stale policy: hold the last command 0.02 s, then ramp to 0 V within 0.02 s "
                                       "(a dead controller: valve neutral within 0.04 s of its last command's sample)")
