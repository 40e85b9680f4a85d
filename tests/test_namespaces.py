"""Namespaced loops (issue 9, item 1): relative topic names, one loop per namespace per domain,
readers that pick a loop out of a bag, and two loops side by side on one ROS domain.

The ROS test at the end runs two ``ehs-ros run --namespace`` on one ``--domain-id`` at once:
both finish, both bags are complete and hold only their own rig's topics, and neither plant
refused a command (no cross-talk).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehs_ros import topics
from ehs_ros.domain_lock import DomainLock
from ehs_ros.nodes._harness import isolation_args, random_domain_id
from ehs_ros.runs import RunReadError, read_run
from ehs_ros.study.synthetic import write_series_bag

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "bags" / "samples"


# ------------------------------------------------------------------ names
def test_topic_names_are_relative_except_the_clock() -> None:
    config = topics.load_config()
    absolute = sorted(spec.key for spec in config.topics.values() if spec.name.startswith("/"))
    assert set(absolute) <= {"clock", "diagnostics_aggregate", "ros_diagnostics"} and "clock" in absolute
    assert topics.topic_name("joint_state") == "/plant/joint_state"
    assert topics.topic_name("joint_state", "/rig1") == "/rig1/plant/joint_state"
    assert topics.topic_name("joint_state", "rig1/a") == "/rig1/a/plant/joint_state"
    assert topics.topic_name("clock", "/rig1") == "/clock"
    assert config.by_resolved_name("/rig2/controller/valve_voltage", "/rig2").key == "valve_voltage"
    assert config.by_resolved_name("/rig2/controller/valve_voltage", "/rig1") is None


@pytest.mark.parametrize("value, expected", [("/", "/"), ("", "/"), ("rig1", "/rig1"), ("/rig1", "/rig1"),
                                             ("/a/b_2", "/a/b_2"), ("/_x", "/_x")])
def test_legal_namespaces(value: str, expected: str) -> None:
    assert topics.check_namespace(value) == expected


@pytest.mark.parametrize("value", ["/rig1/", "//rig1", "/rig 1", "/1rig", "/rig-1", "~rig", "/rig.1",
                                   "/a//b", "/" + "x" * 300, "/{node}"])
def test_illegal_namespaces_are_refused_naming_the_value(value: str) -> None:
    with pytest.raises(topics.NamespaceError, match="is invalid; allowed: a ROS namespace"):
        topics.check_namespace(value, "--namespace")


def test_namespace_of_and_loop_namespaces() -> None:
    assert topics.namespace_of("/rig1/plant/joint_state", "plant/joint_state") == "/rig1"
    assert topics.namespace_of("/plant/joint_state", "plant/joint_state") == "/"
    assert topics.namespace_of("/xplant/joint_state", "plant/joint_state") is None
    assert topics.namespace_of("/clock", "/clock") == "/"
    names = ["/rig1/plant/joint_state", "/rig2/controller/diagnostics", "/ehs/controller/valve_voltage",
             "/clock", "/rosout", "/other/plant/status"]
    assert topics.loop_namespaces(names) == ["/ehs", "/rig1", "/rig2"]
    with pytest.raises(topics.NamespaceError, match=r"several namespaces \(/ehs, /rig1, /rig2\)"):
        topics.select_namespace(names, None, "bag")
    assert topics.select_namespace(names, "rig2", "bag") == "/rig2"
    with pytest.raises(topics.NamespaceError, match="no loop in namespace '/rig3'; loops found in: /ehs, /rig1"):
        topics.select_namespace(names, "/rig3", "bag")
    assert topics.select_namespace(["/rosout"], None, "bag") == "/"


def test_the_harness_isolates_a_node_by_its_namespace_alone() -> None:
    own = ["-r", "/clock:=clock", "-r", "/diagnostics:=diagnostics"]      # each loop its clock, its diagnostics
    assert isolation_args("ehs_1") == ["-r", "__ns:=/ehs_1", *own]
    assert topics.loop_ros_arguments("/rig1") == ["-r", "__ns:=/rig1", *own]
    with pytest.raises(topics.NamespaceError):
        topics.loop_ros_arguments("/rig 1")


def test_topics_yaml_refuses_an_illegal_topic_name(tmp_path: Path) -> None:
    text = (ROOT / "msgs_config" / "topics.yaml").read_text().replace("name: plant/joint_state",
                                                                      "name: plant//joint_state")
    with pytest.raises(topics.TopicsConfigError, match="name='plant//joint_state' is invalid"):
        topics.parse_config(text, tmp_path / "topics.yaml")


# ------------------------------------------------------------------ the domain lock
def test_loops_in_different_namespaces_share_a_domain_one_per_namespace() -> None:
    domain = 200 + random_domain_id() * 1000      # an id no run uses: only the lock files matter
    rig1 = DomainLock.acquire(domain, "/rig1")
    assert rig1 is not None
    try:
        rig2 = DomainLock.acquire(domain, "/rig2")
        assert rig2 is not None                               # another namespace: allowed
        assert DomainLock.acquire(domain, "/rig1") is None    # the same namespace: refused
        assert DomainLock.holder(domain, "/rig1") == str(os.getpid())
        assert DomainLock.acquire(domain) is None             # the whole domain: refused while loops run
        rig2.release()
    finally:
        rig1.release()
    whole = DomainLock.acquire(domain)
    assert whole is not None
    try:
        assert DomainLock.acquire(domain, "/rig1") is None    # a Listener's domain: no loop joins it
    finally:
        whole.release()
    again = DomainLock.acquire(domain, "/rig1")
    assert again is not None
    again.release()


# ------------------------------------------------------------------ the CLI
@pytest.mark.parametrize("value", ["rig 1", "/rig1/", "/1rig", "//"])
def test_run_refuses_an_illegal_namespace_in_one_line(tmp_path: Path, value: str) -> None:
    done = subprocess.run([sys.executable, "-m", "ehs_ros.cli", "run", "--namespace", value, "--out",
                           str(tmp_path / "bag")], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 2, done.stdout + done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert f"--namespace={value!r} is invalid" in line and "Traceback" not in done.stderr
    assert not (tmp_path / "bag").exists()


# ------------------------------------------------------------------ readers
def _series(n: int = 200) -> dict[str, np.ndarray]:
    t = np.arange(n) * 1e-3
    return {"t": t, "e": 1e-3 * np.exp(-t), "u": np.sin(t), "y": 0.01 * t}


def _two_loop_bag(tmp_path: Path) -> Path:
    """One bag (a directory of storage files) holding the loops of /rig1 and /rig2."""
    bag = tmp_path / "two"
    bag.mkdir()
    for ns, law in (("/rig1", "levant"), ("/rig2", "pid")):
        part = write_series_bag(tmp_path / ns.strip("/"), _series(), {"law": law, "tau_s": 1e-3},
                                namespace=ns)
        (mcap,) = part.glob("*.mcap")
        shutil.move(str(mcap), bag / f"{ns.strip('/')}.mcap")
    return bag


def test_readers_pick_a_loop_out_of_a_bag_of_two(tmp_path: Path) -> None:
    from ehs_ros.bag.reader import open_bag

    bag = _two_loop_bag(tmp_path)
    with pytest.raises(RunReadError, match=r"several namespaces \(/rig1, /rig2\)"):
        read_run(bag)
    assert read_run(bag, namespace="/rig1").controller_settings["law"] == "levant"
    run2 = read_run(bag, namespace="rig2")
    assert run2.controller_settings["law"] == "pid" and run2.namespace == "/rig2"
    assert run2.message_counts["joint_state"] == 200
    with pytest.raises(RunReadError, match="no loop in namespace '/rig3'"):
        read_run(bag, namespace="/rig3")
    with open_bag(bag) as reader:
        assert reader.loop_namespaces() == ["/rig1", "/rig2"]
        got = {m.topic for m in reader.messages(topics=["plant/joint_state"], namespace="/rig2")}
        assert got == {"/rig2/plant/joint_state"}
        with pytest.raises(topics.NamespaceError, match="several namespaces"):
            list(reader.messages(topics=["plant/joint_state"]))


def test_compare_and_evaluate_take_a_namespace(tmp_path: Path) -> None:
    from ehs_ros import cli

    bag = _two_loop_bag(tmp_path)
    assert cli.main(["compare", str(bag), "--out", str(tmp_path / "cmp"), "--namespace", "/rig1",
                     "--no-progress"]) == 0
    assert cli.main(["compare", str(bag), "--out", str(tmp_path / "cmp2"), "--no-progress"]) != 0


@pytest.mark.skipif(not SAMPLES.is_dir(), reason="bags/samples not generated (bags/make_samples.py)")
def test_bags_of_the_former_absolute_names_still_read() -> None:
    bag = sorted(SAMPLES.iterdir())[0]
    run = read_run(bag)
    assert run.namespace == "/ehs"                         # /ehs/plant/joint_state: the loop of /ehs
    assert "/ehs/plant/joint_state" in run.topics and run.message_counts["joint_state"] > 1000
    assert read_run(bag, namespace="/ehs").message_counts == run.message_counts


# ------------------------------------------------------------------ two loops on one domain
def _plant_status(bag: Path, namespace: str) -> dict:
    from ehs_ros.bag.reader import open_bag

    with open_bag(bag) as reader:
        messages = list(reader.messages(topics=["plant/status"], namespace=namespace))
        assert messages, f"{bag}: no plant status"
        return json.loads(reader.deserialize(messages[-1]).data)


@pytest.mark.ros
@pytest.mark.slow
def test_two_namespaced_loops_share_a_domain_without_cross_talk(tmp_path: Path) -> None:
    from ehs_ros.commands.run import _take_domain

    lock = _take_domain(None)             # a domain no other node uses right now; the runs share it
    lock.release()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    runs = {}
    for ns in ("/rig1", "/rig2"):
        runs[ns] = subprocess.Popen(
            [sys.executable, "-m", "ehs_ros.cli", "run", "--namespace", ns, "--domain-id", str(lock.domain),
             "--duration", "1.0", "--no-figure", "--law", "levant" if ns == "/rig1" else "optimal_reaching",
             "--out", str(tmp_path / ns.strip("/"))],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    outputs = {ns: p.communicate(timeout=600)[0] for ns, p in runs.items()}
    for ns, process in runs.items():
        assert process.returncode == 0, f"{ns}:\n{outputs[ns]}"
        assert f"namespace {ns}" in outputs[ns]
    samples = 1001
    for ns, law in (("/rig1", "levant"), ("/rig2", "optimal_reaching")):
        bag = tmp_path / ns.strip("/")
        run = read_run(bag)                                # the bag holds one loop: found by itself
        assert run.namespace == ns
        assert all(name.startswith(ns + "/") for name in run.topics), sorted(run.topics)
        assert f"{ns}/clock" in run.topics                  # its own sim time, not the other rig's
        assert run.complete is True, run.completeness
        assert run.controller_settings["law"] == law
        assert run.message_counts["joint_state"] == run.message_counts["valve_voltage"] == samples
        assert np.unique(run.joint_state["stamp_ns"]).size == samples
        status = _plant_status(bag, ns)
        assert status["final"] and status["state"] == "done"
        counters = status["supervisor"]["counters"]
        refused = {k: v for k, v in counters.items() if k.startswith("refused") and v}
        assert refused == {} and status["supervisor"]["refused_commands"] == {}, status["supervisor"]
        assert status["ignored_commands"] == 0
        assert status["supervisor"]["paired_controller"].startswith(f"{ns}/controller")
