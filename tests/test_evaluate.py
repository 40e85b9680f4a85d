"""`ehs-ros evaluate` on the committed sample bags (recorded by `ehs-ros run`, lockstep, 1 kHz,
scenario 2, 3 s): the recorded law on the recorded measurements gives the recorded commands bit
for bit; the closed loop with the recorded law gives the recorded run; another law differs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ehs_ros import cli
from ehs_ros.runs import read_run
from ehs_ros.study import evaluation as ev

SAMPLES = Path(__file__).resolve().parents[1] / "bags" / "samples"
LAWS = ("levant", "quasi_continuous", "optimal_reaching")
pytestmark = pytest.mark.skipif(not SAMPLES.is_dir(), reason="bags/samples not generated (bags/make_samples.py)")


def _bag(law: str) -> Path:
    return SAMPLES / f"{law}-s2"


@pytest.mark.parametrize("law", LAWS)
def test_open_loop_with_the_recorded_law_reproduces_the_commands_bit_for_bit(law):
    run = read_run(_bag(law))
    settings = ev.recorded_controller_settings(run)
    assert settings.law == law
    plant, _ = ev.recorded_controller_plant(run)
    ol = ev.open_loop(run, settings, plant)
    assert ol.t.size == run.message_counts["valve_voltage"] == 3001
    assert ol.gaps == 0
    np.testing.assert_array_equal(ol.u_new, ol.u_recorded)           # bit for bit, every sample
    np.testing.assert_array_equal(ol.u_recorded, run.diagnostics["u_V"])
    np.testing.assert_array_equal(ol.e, run.diagnostics["e_m"])
    assert np.count_nonzero(ol.u_recorded) > 1000                     # the law acted (not all zeros)


def test_open_loop_is_sensitive_to_the_gains():
    run = read_run(_bag("levant"))
    settings = ev.recorded_controller_settings(run)
    plant, _ = ev.recorded_controller_plant(run)
    changed = settings.with_changes(gains={**settings.gains, "alpha": 90.0})
    ol = ev.open_loop(run, changed, plant)
    assert not np.array_equal(ol.u_new, ol.u_recorded)
    assert np.max(np.abs(ol.u_new)) == pytest.approx(90.0)            # bang-bang at the new alpha
    assert ol.summary()["bit_identical"] is False


def test_evaluate_cli_recorded_law_closed_loop_is_the_recording(tmp_path):
    out = tmp_path / "ev"
    code = cli.main(["evaluate", str(_bag("optimal_reaching")), "--law", "optimal_reaching", "--out", str(out)])
    assert code == 0
    data = json.loads((out / "evaluate.json").read_text())
    ol = data["open_loop"]
    assert ol["bit_identical"] is True and ol["identical_commands"] == ol["samples"] == 3001
    assert ol["same_law_and_gains_as_recorded"] is True
    (diff,) = data["closed_loop"]["differences"]
    # lockstep runs the offline simulator's code: the simulated run is the recorded one
    assert diff["points"] == 3001 and diff["max_abs_e_diff_m"] == 0.0 and diff["max_abs_u_diff_V"] == 0.0
    html = (out / "report.html").read_text()
    assert "Open loop on the recorded measurements" in html and html.count("data:image/png;base64,") == 7


def test_evaluate_another_law_with_gains(tmp_path):
    out = tmp_path / "ev"
    code = cli.main(["evaluate", str(_bag("levant")), "--law", "optimal_reaching", "--gains", "Km=1200",
                     "--out", str(out), "--no-figures"])
    assert code == 0
    data = json.loads((out / "evaluate.json").read_text())
    assert data["gains"]["Km"] == 1200.0 and data["gains"]["alpha"] == 100.0
    assert data["open_loop"]["bit_identical"] is False
    recorded, simulated = data["closed_loop"]["runs"]
    assert recorded["settings"]["law"] == "levant" and simulated["settings"]["law"] == "optimal_reaching"
    assert simulated["settings"]["gains"]["Km"] == 1200.0
    # at 1 kHz OR tracks to ~0.2 mm after 0.55 s; Levant with the paper's gains does not
    assert simulated["metrics"]["mean_abs_error_m"] < 1e-3 < recorded["metrics"]["mean_abs_error_m"]


@pytest.mark.parametrize("argv, message", [
    (["--law", "bang_bang"], "unknown law 'bang_bang'"),
    (["--law", "levant", "--gains", "alpha"], "must be name=value"),
    (["--law", "levant", "--gains", "alpha=x"], "not a number"),
    (["--law", "levant", "--gains", "Km=1"], "unknown parameter 'Km'"),
])
def test_bad_options_exit_2(argv, message, tmp_path, capsys):
    code = cli.main(["evaluate", str(_bag("levant")), *argv, "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("ehs-ros evaluate: error: ") and message in err


def test_a_bag_that_is_not_a_run_is_refused_naming_it(tmp_path, capsys):
    code = cli.main(["evaluate", str(tmp_path / "missing"), "--law", "levant", "--out", str(tmp_path / "o")])
    assert code == 2                                   # the bag given cannot serve: a usage error
    assert "missing" in capsys.readouterr().err


def _with_estop(src: Path, dst: Path, stamp_ns: int) -> Path:
    """A copy of the recorded bag ``src`` (the project's bag writer, every message and the
    custom data) with the plant supervisor's e-stop event, as the plant node publishes it on
    safety_events, recorded when the sample stamped ``stamp_ns`` was."""
    from ehs_ros.bag import BagWriter, TopicMetadata
    from ehs_ros.bag.reader import open_bag
    from ehs_ros.loop.supervisor import Supervisor, config_for_plant
    from ehs_ros.model import PlantParameters
    from _bags import string_cdr

    supervisor = Supervisor(config_for_plant(PlantParameters()))
    supervisor.estop(123_456_789, "estop service")
    (event,) = supervisor.drain_events()
    record = {**event.as_dict(), "node": "plant", "stamp_ns": stamp_ns}      # ehs_ros/nodes/plant.py
    with open_bag(src) as bag, BagWriter(dst) as out:
        handles = {name: out.add_topic(TopicMetadata(name, info.type)) for name, info in bag.topics.items()}
        written = False
        for message in bag.messages():
            out.write(handles[message.topic], message.data, message.log_time_ns)
            if not written and message.topic == "/plant/joint_state":
                stamp = bag.typestore.deserialize_cdr(message.data, bag.topics[message.topic].type).header.stamp
                if stamp.sec * 10**9 + stamp.nanosec == stamp_ns:
                    out.write(handles["/plant/safety_events"], string_cdr(json.dumps(record, sort_keys=True)),
                              message.log_time_ns)
                    written = True
        out.set_custom_data(dict(bag.custom_data))
    assert written, f"no sample stamped {stamp_ns} ns in {src}"
    return dst


def test_evaluate_says_the_safety_events_that_cut_the_recording(tmp_path, capsys):
    """A recording the supervisor cut (an e-stop at t = 1.5 s) is not compared as if it were a
    complete run: the text, report.html, table.md and evaluate.json say the event and its time."""
    bag = _with_estop(_bag("optimal_reaching"), tmp_path / "estopped", 1_500_000_000)
    run = read_run(bag)
    assert [e["event"] for e in run.safety_events] == ["armed", "paired", "estop"]
    (cut,) = run.valve_neutral_events()
    assert cut["t_s"] == 1.5 and cut["action"] == "valve neutral, latched until reset"
    out = tmp_path / "ev"
    assert cli.main(["evaluate", str(bag), "--law", "levant", "--out", str(out), "--no-figures"]) == 0
    text = capsys.readouterr().out
    said = "estop at t = 1.5 s: valve neutral, latched until reset (estop service)"
    assert f"the recording was cut by the plant's safety supervisor: {said}" in text
    assert "compare only before t = 1.5 s" in text
    assert f"note: optimal_reaching (recorded): CUT BY THE PLANT'S SAFETY SUPERVISOR: {said}" in text
    for name in ("report.html", "table.md"):
        page = (out / name).read_text()
        assert "CUT BY THE PLANT&#x27;S SAFETY SUPERVISOR" in page or "CUT BY THE PLANT'S SAFETY SUPERVISOR" in page
        assert said in page, name
    data = json.loads((out / "evaluate.json").read_text())
    assert [e["event"] for e in data["cut_by_safety_supervisor"]] == ["estop"]
    assert data["cut_by_safety_supervisor"][0]["t_s"] == 1.5
    assert [e["event"] for e in data["recorded_safety_events"]] == ["armed", "paired", "estop"]
    recorded, simulated = data["closed_loop"]["runs"]
    assert [e["event"] for e in recorded["safety_events"]] == ["estop"] and simulated["safety_events"] == []


def test_evaluate_of_a_complete_recording_mentions_no_cut(tmp_path, capsys):
    """The optimal-reaching sample's events (armed, paired) did not cut it: no note."""
    out = tmp_path / "ev"
    assert cli.main(["evaluate", str(_bag("optimal_reaching")), "--law", "levant", "--out", str(out),
                     "--no-figures", "--open-loop-only"]) == 0
    assert "safety supervisor" not in capsys.readouterr().out.lower()
    data = json.loads((out / "evaluate.json").read_text())
    assert data["cut_by_safety_supervisor"] == [] and len(data["recorded_safety_events"]) == 2


def test_the_levant_sample_recorded_a_soft_stroke_limit_and_evaluate_says_so(tmp_path, capsys):
    """Levant with the paper's gains at 1 kHz overshoots: the recorded run's plant hit its soft
    stroke limit (valve neutral, disarmed) at t = 1.896 s, a cut evaluate reports."""
    (cut,) = read_run(_bag("levant")).valve_neutral_events()
    assert cut["event"] == "stroke_limit" and cut["t_s"] == pytest.approx(1.896)
    out = tmp_path / "ev"
    assert cli.main(["evaluate", str(_bag("levant")), "--law", "levant", "--out", str(out), "--no-figures",
                     "--open-loop-only"]) == 0
    assert "cut by the plant's safety supervisor: stroke_limit at t = 1.896 s: valve neutral, disarmed" \
        in capsys.readouterr().out
