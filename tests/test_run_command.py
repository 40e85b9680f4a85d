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
from ehs_ros.validation import check_period

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


def _run_command(tmp_path: Path, *args: str, out: str = "bag") -> list[str]:
    """ehs-ros run on a free domain it picks itself (lock + probe), unless args give one."""
    return [sys.executable, "-m", "ehs_ros.cli", "run", "--out", str(tmp_path / out), *args]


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
    assert run.complete is True, run.completeness
    assert "bag completeness: complete" in done.stdout
    assert [h["law"] for h in run.settings_history] == ["optimal_reaching"]

    # The recorded loop is the offline simulator's, sample for sample.
    scenario = load_scenarios()["2"]
    offline = simulate(SimulationSettings(
        ControllerSettings(law="optimal_reaching", period=check_period(1e-3), reference=scenario.reference,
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
    assert counted["/plant/joint_state"] == samples
    assert counted["/controller/valve_voltage"] == samples


def test_run_of_separate_processes_drives_the_managed_nodes_through_their_lifecycle(tmp_path: Path) -> None:
    """--no-composed: plant and controller start unconfigured, the run configures and activates
    them (controller first) and deactivates them at the end (plant first); the bag is complete
    and holds both nodes' /diagnostics reports."""
    done = subprocess.run(_run_command(tmp_path, "--duration", "1.0", "--no-composed", "--no-figure"),
                          env=_env(), capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "separate processes" in done.stdout
    run = read_run(tmp_path / "bag")
    assert run.complete is True, run.completeness
    assert run.message_counts["joint_state"] == 1001
    logs = tmp_path / "bag.logs"
    controller_log, plant_log = (logs / "controller.log").read_text(), (logs / "plant.log").read_text()
    for log in (controller_log, plant_log):
        assert "waiting for the lifecycle transitions" in log
    assert "configured: lockstep" in plant_log
    assert controller_log.index("active: answering samples") < controller_log.index("deactivated after")
    assert "lifecycle: " not in controller_log + plant_log        # no transition refused or failed
    from rosbags.rosbag2 import Reader

    with Reader(tmp_path / "bag") as reader:
        names = {c.topic: c.msgcount for c in reader.connections}
    assert names.get("/diagnostics", 0) >= 2, names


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
        while time.monotonic() < deadline + 120 and _bag_count(tmp_path / "bag", "/plant/joint_state") < 1000:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)                                        # let the loop run (it starts late under load)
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
        declared = {c.topic: c.msgcount for c in reader.connections if c.msgcount}
        counted: dict[str, int] = {}
        for connection, _t, _raw in reader.messages():
            counted[connection.topic] = counted.get(connection.topic, 0) + 1
    assert counted == declared
    assert counted.get("/plant/joint_state", 0) > 500           # a few seconds at 1 kHz
    assert "bag completeness:" in out


# ------------------------------------------------------------------ nothing lost, nothing silent (issue 6)

def _bag_count(bag_dir: Path, topic: str) -> int:
    from ehs_ros.bag import BagFormatError, read_metadata

    try:
        return next((t.message_count for t in read_metadata(bag_dir).topics_with_message_count
                     if t.topic_metadata.name == topic), 0)
    except BagFormatError:
        return 0


def _controller_published(bag_dir: Path, log: Path) -> int:
    """valve_voltage messages the controller published: from its final status in the bag, or
    (a controller without status) from its last log line, steps + repeated stamps."""
    import re

    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    final = None
    with Reader(bag_dir) as reader:
        connections = [c for c in reader.connections if c.topic == "/controller/status"]
        for connection, _t, raw in reader.messages(connections=connections) if connections else ():
            status = json.loads(ts.deserialize_cdr(raw, connection.msgtype).data)
            if status.get("final"):
                final = status
    if final is not None:
        published = final["published"]
        return int(published.get("/controller/valve_voltage", published.get("valve_voltage")))
    m = re.findall(r"stopping after (\d+) steps \((\d+) repeated stamps", log.read_text())
    assert m, log.read_text()
    return int(m[-1][0]) + int(m[-1][1])


def _valve_messages(bag_dir: Path) -> int:
    from rosbags.rosbag2 import Reader

    with Reader(bag_dir) as reader:
        connections = [c for c in reader.connections if c.topic == "/controller/valve_voltage"]
        return sum(1 for _ in reader.messages(connections=connections))


def test_ctrl_c_mid_lockstep_run_loses_nothing_the_controller_computed(tmp_path: Path) -> None:
    """A terminal's Ctrl-C reaches the whole foreground process group: played here by
    killpg on ehs-ros run's own group (the nodes run in groups of their own)."""
    proc = subprocess.Popen(_run_command(tmp_path, "--duration", "60", "--no-figure"), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and _bag_count(tmp_path / "bag", "/plant/joint_state") < 1500:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode in (130, 1), out + err
    bag = tmp_path / "bag"
    published = _controller_published(bag, tmp_path / "bag.logs" / "controller.log")
    assert published > 1000
    assert _valve_messages(bag) == published, out + err
    run = read_run(bag)
    assert run.message_counts["valve_voltage"] == published
    assert "bag completeness:" in out
    if run.completeness["status_sources"]:   # plant and controller report their counts:
        assert run.complete is True, run.completeness["problems"]   # every sample, every topic
        assert proc.returncode == 130
    else:                                    # without them an interrupted run's tail is unverified
        assert proc.returncode == 1


def test_timeout_stops_in_order_keeps_the_json_and_loses_nothing(tmp_path: Path) -> None:
    done = subprocess.run(_run_command(tmp_path, "--duration", "600", "--timeout", "12", "--no-figure",
                                       "--json", str(tmp_path / "m.json")),
                          env=_env(), capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "--timeout" in done.stderr and "Traceback" not in done.stderr
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert metrics["timed_out"] is True
    bag = tmp_path / "bag"
    published = _controller_published(bag, tmp_path / "bag.logs" / "controller.log")
    assert _valve_messages(bag) == published
    assert metrics["message_counts"]["valve_voltage"] == published


@pytest.mark.parametrize("value", ["-1", "nan", "0", "inf"])
def test_bad_timeout_is_refused_before_anything_starts(tmp_path: Path, value: str) -> None:
    done = subprocess.run(_run_command(tmp_path, f"--timeout={value}"), env=_env(), capture_output=True,
                          text=True, timeout=60, cwd=tmp_path)
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert "--timeout" in line and value in line.lower()
    assert not (tmp_path / "bag").exists() and not (tmp_path / "bag.logs").exists()


def _bad_outputs(tmp_path: Path) -> list[tuple[list[str], str]]:
    (tmp_path / "exists").mkdir()
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "json_dir").mkdir()
    return [
        (["--out", str(tmp_path / "exists")], "already exists"),
        (["--out", str(tmp_path / "a_file" / "bag")], "is not a directory"),
        (["--json", str(tmp_path / "json_dir")], "is a directory"),
        (["--json", str(tmp_path / "a_file" / "m.json")], "is not a directory"),
        (["--json", str(tmp_path / "bag" / "m.json")], "inside the bag directory"),
    ]


def test_bad_out_and_json_are_refused_before_anything_starts(tmp_path: Path) -> None:
    for args, reason in _bad_outputs(tmp_path):
        cmd = _run_command(tmp_path, "--duration", "1.0") + args   # a later --out wins
        done = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert done.returncode == 2, (args, done.stdout, done.stderr)
        (line,) = done.stderr.strip().splitlines()
        assert reason in line and "Traceback" not in done.stderr, (args, line)
        assert not (tmp_path / "bag").exists() and not (tmp_path / "bag.logs").exists(), args
        assert "ROS_DOMAIN_ID" not in done.stdout       # nothing started


def test_two_runs_racing_for_one_domain_one_is_refused(tmp_path: Path) -> None:
    from ehs_ros.commands.run import _take_domain

    for attempt in range(3):
        lock = _take_domain(None)            # a domain no other node uses right now
        domain = str(lock.domain)
        lock.release()
        outs = [f"bag{attempt}_{i}" for i in range(2)]
        procs = [subprocess.Popen(_run_command(tmp_path, "--duration", "1.0", "--no-figure", "--domain-id", domain,
                                               out=out),
                                  env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
                 for out in outs]
        results = [p.communicate(timeout=240) for p in procs]
        if any("already running" in err for _out, err in results):
            continue      # a node of another test run on this machine joined the domain: pick another
        break
    codes = sorted(p.returncode for p in procs)
    refused = [r for p, r in zip(procs, results) if p.returncode == 2]
    assert codes == [0, 2], [(p.returncode, r) for p, r in zip(procs, results)]
    assert "one loop per namespace per domain" in refused[0][1] and "taken by process" in refused[0][1]
    assert sum((tmp_path / out).exists() for out in outs) == 1


def test_the_domain_lock_is_exclusive_and_released() -> None:
    from ehs_ros.domain_lock import DomainLock

    domain = 100 + random_domain_id() * 1000      # an id no run uses: only the lock file matters
    first = DomainLock.acquire(domain)
    assert first is not None
    try:
        assert DomainLock.acquire(domain) is None
        assert DomainLock.holder(domain) == str(os.getpid())
    finally:
        first.release()
    again = DomainLock.acquire(domain)
    assert again is not None
    again.release()


def _plant_paces_on_the_recorder() -> bool:
    return "recorder_window" in (ROOT / "ehs_ros" / "nodes" / "plant.py").read_text()


@pytest.mark.skipif(not _plant_paces_on_the_recorder(),
                    reason="the plant has no recorder_window parameter (recorder pacing) yet")
def test_a_lockstep_run_under_cpu_load_records_every_sample(tmp_path: Path) -> None:
    """A busy process on every core for the whole run: the bag still holds every sample of
    every per-step topic (the plant paces on the recorder's watermark)."""
    duration = 5.0
    samples = int(round(duration / 1e-3)) + 1
    def normal_scheduling() -> None:      # a hog must load the CPU, never starve it (SCHED_FIFO)
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=normal_scheduling)
            for _ in range(os.cpu_count() or 2)]
    try:
        done = subprocess.run(_run_command(tmp_path, "--duration", str(duration), "--no-figure"), env=_env(),
                              capture_output=True, text=True, timeout=900, cwd=tmp_path)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    assert done.returncode == 0, done.stdout + done.stderr
    run = read_run(tmp_path / "bag")
    assert run.complete is True, run.completeness
    for name, entry in run.completeness["topics"].items():
        if "missing" in entry:                                   # the per-step topics
            assert entry["missing"] == 0 and entry["written"] == entry["published"] >= samples, (name, entry)
    assert np.unique(run.joint_state["stamp_s"]).size == samples
    assert np.unique(run.valve_voltage["stamp_s"]).size == samples
    assert np.unique(run.diagnostics["t_s"]).size == samples


def test_a_json_that_cannot_be_written_at_the_end_is_printed_instead(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                     capsys: pytest.CaptureFixture) -> None:
    import errno

    from ehs_ros.commands.run import _write_json

    def full(self: Path, *_a: object, **_k: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", full)
    assert _write_json(tmp_path / "m.json", {"mean_abs_error_m": 1.5e-10, "samples": 3}) == 1
    out, err = capsys.readouterr()
    assert json.loads(out) == {"mean_abs_error_m": 1.5e-10, "samples": 3}
    assert "No space left on device" in err and "--json" in err
    assert not (tmp_path / "m.json").exists()


def test_a_domain_with_nodes_of_a_loop_started_otherwise_is_refused(tmp_path: Path) -> None:
    from ehs_ros.commands.run import _take_domain
    from ehs_ros.nodes._harness import Listener

    lock = _take_domain(None)               # a free domain; released: the node below takes no lock
    lock.release()
    with Listener(domain_id=lock.domain, name="foreign_loop_node") as listener:  # a loop not started by ehs-ros run
        time.sleep(2.0)                     # up and announced, as a running loop would be
        # in the listener's namespace: refused (a loop in another namespace may share the domain)
        done = subprocess.run(_run_command(tmp_path, "--duration", "1.0", "--domain-id", str(listener.domain_id),
                                           "--namespace", f"/{listener.prefix}"),
                              env=_env(), capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2, done.stdout + done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "already running" in line and "foreign_loop_node" in line and "one loop per namespace per domain" in line
    assert not (tmp_path / "bag").exists()


def test_a_harness_listener_holds_its_domain_lock() -> None:
    from ehs_ros.domain_lock import DomainLock
    from ehs_ros.nodes._harness import Listener

    with Listener() as listener:
        assert DomainLock.acquire(listener.domain_id) is None     # no ehs-ros run can take it
    lock = DomainLock.acquire(listener.domain_id)
    assert lock is not None                                       # released at close
    lock.release()


def test_a_hand_started_controller_during_a_realtime_run_is_refused_named_and_the_run_says_so(tmp_path: Path) -> None:
    """Issue 18, case 2: `ehs-controller --ros-args -p mode:=realtime` started by hand on the
    run's domain (the default node name, so the same fully qualified name as the run's): its
    pairing is refused naming the paired controller, its publisher is named as a second one
    on the command topic (valve neutral, disarmed), the run exits 1 saying so, the bag is not
    called complete, and the run's settings stay the paired controller's (scenario 2's)."""
    from ehs_ros.commands.run import _take_domain

    lock = _take_domain(None)
    domain = str(lock.domain)
    lock.release()
    proc = subprocess.Popen(_run_command(tmp_path, "--duration", "10", "--mode", "realtime", "--scenario", "2",
                                         "--no-figure", "--domain-id", domain),
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    intruder = None
    try:
        deadline = time.monotonic() + 180
        while _bag_count(tmp_path / "bag", "/plant/joint_state") < 500:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        env = {**_env(), "ROS_DOMAIN_ID": domain}
        intruder = subprocess.Popen([sys.executable, "-m", "ehs_ros.nodes.controller", "--ros-args", "-p",
                                     "mode:=realtime"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True, cwd=tmp_path)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
        if intruder is not None:
            intruder.send_signal(signal.SIGINT)
            try:
                intruder_log = intruder.communicate(timeout=30)[0]
            except subprocess.TimeoutExpired:
                intruder.kill()
                intruder_log = intruder.communicate()[0]
    assert proc.returncode == 1, out + err
    assert "another node on this loop's topics (valve commands: /controller, /controller (paired)" in err, err
    assert "pairing refused by the plant: the plant is paired with /controller" in intruder_log, intruder_log
    run = read_run(tmp_path / "bag")
    assert run.complete is False, run.completeness
    (second, *_) = [e for e in run.safety_events if e["event"] == "second_publisher"]
    assert second["action"] == "valve neutral, disarmed" and "/controller (paired)" in second["value"], second
    assert "CUT BY THE PLANT'S SAFETY SUPERVISOR" in out
    # The hand-started controller published its settings (scenario 1's reference) on the same
    # topic: the run's are the paired controller's.
    from ehs_ros.study.scenarios import match_scenario

    matched = match_scenario(run.controller_settings.get("reference"), run.controller_settings.get(
        "activation_delay_s"), load_scenarios())
    assert matched is not None and matched.id == "2", run.controller_settings
    identities = {h.get("identity") for h in run.settings_history}
    assert len(identities) == 1, run.settings_history
