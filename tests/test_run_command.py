"""ehs-ros run end to end: three node processes over DDS, the bag, the metrics, Ctrl-C.

The recorded run must be the offline simulation (lockstep runs the same code), every sample
must be in the bag, and the bag must open with a third-party reader (rosbags) whose counts
match metadata.yaml.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ehs_ros.control import ControllerSettings
from ehs_ros.nodes._harness import random_domain_id
from ehs_ros.reproduction import load_scenarios
from ehs_ros.runs import read_run
from ehs_ros.simulator import SimulationSettings, simulate

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


def _run_command(tmp_path: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "ehs_ros.cli", "run", "--domain-id", str(random_domain_id()),
            "--out", str(tmp_path / "bag"), *args]


def _children_of(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def test_run_records_the_offline_loop(tmp_path: Path) -> None:
    duration = 1.2
    done = subprocess.run(_run_command(tmp_path, "--duration", str(duration), "--json", str(tmp_path / "m.json")),
                          env=_env(), capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "mean |e|" in done.stdout
    assert (tmp_path / "bag.png").stat().st_size > 10_000

    samples = int(round(duration / 1e-3)) + 1                   # k = 0 .. N
    run = read_run(tmp_path / "bag")
    assert run.message_counts["joint_state"] == samples
    assert run.message_counts["valve_voltage"] == samples
    assert run.message_counts["diagnostics"] == samples
    assert run.controller_settings["law"] == "optimal_reaching"

    # The recorded loop is the offline simulator's, sample for sample.
    scenario = load_scenarios()["2"]
    offline = simulate(SimulationSettings(
        ControllerSettings(law="optimal_reaching", tau_s=1e-3, reference=scenario.reference,
                           activation_delay_s=scenario.activation_delay_s),
        duration_s=duration + 1e-3))
    e_bag = run.diagnostics["e_m"]
    np.testing.assert_allclose(e_bag, offline.e[:samples], rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(run.diagnostics["u_V"], offline.u[:samples], rtol=1e-12, atol=0.0)

    metrics = json.loads((tmp_path / "m.json").read_text())
    assert metrics["samples"] == samples
    assert metrics["mean_abs_error_m"] == pytest.approx(
        float(np.mean(np.abs(offline.e[:samples][offline.t[:samples] >= 0.55]))), rel=1e-9)

    # A third-party reader agrees with metadata.yaml.
    from rosbags.rosbag2 import Reader

    with Reader(tmp_path / "bag") as reader:
        counted: dict[str, int] = {}
        for connection, _t, _raw in reader.messages():
            counted[connection.topic] = counted.get(connection.topic, 0) + 1
        declared = {c.topic: c.msgcount for c in reader.connections}
    assert counted == declared
    assert counted["/ehs/plant/joint_state"] == samples
    assert counted["/ehs/controller/valve_voltage"] == samples


def test_run_refuses_an_unknown_law(tmp_path: Path) -> None:
    done = subprocess.run(_run_command(tmp_path, "--law", "bang_bang"), env=_env(), capture_output=True,
                          text=True, timeout=60, cwd=tmp_path)
    assert done.returncode == 2
    assert "bang_bang" in done.stderr and "optimal_reaching" in done.stderr
    assert not (tmp_path / "bag").exists()


def test_ctrl_c_leaves_no_orphan_and_a_valid_bag(tmp_path: Path) -> None:
    proc = subprocess.Popen(_run_command(tmp_path, "--duration", "20", "--mode", "realtime"), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        children: list[int] = []
        while time.monotonic() < deadline and len(children) < 3:
            children = _children_of(proc.pid)
            time.sleep(0.1)
        assert len(children) == 3, "plant, controller and recorder should be running"
        time.sleep(4.0)                                            # let the loop run
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out + err
    for pid in children:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower(), \
            f"node process {pid} outlived ehs-ros run"
    from rosbags.rosbag2 import Reader

    with Reader(tmp_path / "bag") as reader:
        declared = {c.topic: c.msgcount for c in reader.connections}
        counted: dict[str, int] = {}
        for connection, _t, _raw in reader.messages():
            counted[connection.topic] = counted.get(connection.topic, 0) + 1
    assert counted == declared
    assert counted.get("/ehs/plant/joint_state", 0) > 500           # a few seconds at 1 kHz
