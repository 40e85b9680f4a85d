"""The two default periods of the project, each under one name in one home
(ehs_ros.validation): the ROS loop's control period (1 ms) and the offline studies' sampling
period (the paper's 1e-5 s); every default that is one of them reads it from there."""

from __future__ import annotations

import re
from pathlib import Path

from ehs_ros import validation
from ehs_ros.cli import build_parser
from ehs_ros.control import ControllerSettings
from ehs_ros.nodes.parameters import period_specs
from ehs_ros.study import running

ROOT = Path(__file__).resolve().parents[1]


def test_each_default_period_has_one_name_and_one_home() -> None:
    assert validation.NODE_CONTROL_PERIOD_S == 1e-3
    assert validation.STUDY_SAMPLING_PERIOD_S == 1e-5
    defined: dict[str, list[str]] = {}
    for path in sorted((ROOT / "ehs_ros").rglob("*.py")):
        for name, value in re.findall(r"^([A-Z][A-Z0-9_]*(?:TAU|PERIOD)[A-Z0-9_]*_S)\s*=\s*([0-9.e+-]+)\s*$",
                                      path.read_text(), re.M):
            if "TAU" in name or float(value) in (1e-3, 1e-5):
                defined.setdefault(name, []).append(path.relative_to(ROOT).as_posix())
    # the control/sampling periods as bare numbers: in validation.py only (the others derive from them)
    assert defined == {"NODE_CONTROL_PERIOD_S": ["ehs_ros/validation.py"],
                       "STUDY_SAMPLING_PERIOD_S": ["ehs_ros/validation.py"]}, defined


def test_the_defaults_read_the_canonical_periods() -> None:
    node = {spec.name: spec.default for spec in period_specs("controller")}
    assert node["tau_s"] == validation.NODE_CONTROL_PERIOD_S
    assert node["rate_hz"] == 1.0 / validation.NODE_CONTROL_PERIOD_S
    assert ControllerSettings().tau_s == validation.NODE_CONTROL_PERIOD_S
    assert running.STUDY_PERIOD.tau_s == validation.STUDY_SAMPLING_PERIOD_S
    parser = build_parser()
    assert parser.parse_args(["run"]).rate == 1.0 / validation.NODE_CONTROL_PERIOD_S
    assert parser.parse_args(["reproduce"]).tau == validation.STUDY_SAMPLING_PERIOD_S
    assert parser.parse_args(["tune", "levant"]).tau == validation.STUDY_SAMPLING_PERIOD_S
