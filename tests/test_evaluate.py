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
