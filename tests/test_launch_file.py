"""launch/ehs_loop.launch.py without launch: its stop order, on stand-ins of the launch API.

launch and launch_ros are apt/colcon-only (not on PyPI), so the launch file is loaded here with
recording stand-ins of the few names it imports; each action records its arguments, and the
OnProcessExit handlers are called as launch would call them when a process exits. (Checked by
hand against the real launch/launch_ros jazzy: the same handlers stop the controller, then the
recorder, after the plant, and leave a Ctrl-C shutdown to launch.)
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / "launch" / "ehs_loop.launch.py"


class _Recorded:
    """A launch action, event or handler: keeps its arguments."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.kwargs = kwargs


class _LaunchConfiguration(_Recorded):
    def perform(self, context: dict[str, str]) -> str:
        return context[self.args[0]]


class _Context(dict):
    is_shutdown = False


def _fake_modules() -> dict[str, types.ModuleType]:
    names = {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument", "EmitEvent", "OpaqueFunction", "RegisterEventHandler", "Shutdown"],
        "launch.event_handlers": ["OnProcessExit"],
        "launch.events": [],
        "launch.events.process": ["ShutdownProcess"],
        "launch.substitutions": [],
        "launch_ros": [],
        "launch_ros.actions": ["LifecycleNode", "Node"],
        "launch_ros.event_handlers": ["OnStateTransition"],
        "launch_ros.events": [],
        "launch_ros.events.lifecycle": ["ChangeState"],
    }
    modules = {}
    for module_name, classes in names.items():
        module = types.ModuleType(module_name)
        for name in classes:
            setattr(module, name, type(name, (_Recorded,), {}))
        modules[module_name] = module
    modules["launch.events"].matches_action = lambda action: ("matches", action)
    modules["launch.substitutions"].LaunchConfiguration = _LaunchConfiguration
    return modules


@pytest.fixture
def loop(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> dict[str, Any]:
    """The launch file's entities for a default launch: the three nodes and the exit handlers."""
    for name, module in _fake_modules().items():
        monkeypatch.setitem(sys.modules, name, module)
    monkeypatch.setenv("AMENT_PREFIX_PATH", sys.prefix)
    spec = importlib.util.spec_from_file_location("ehs_loop_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    opaque = next(e for e in description.args[0] if type(e).__name__ == "OpaqueFunction")
    context = _Context(law="optimal_reaching", params_file="", namespace="/", mode="lockstep",
                       use_sim_time="false", duration_s="2.0")
    entities = opaque.kwargs["function"](context)
    nodes = {e.kwargs["name"]: e for e in entities if type(e).__name__ in ("Node", "LifecycleNode")}
    on_exit = {}
    for entity in entities:
        if type(entity).__name__ != "RegisterEventHandler":
            continue
        handler = entity.args[0]
        if type(handler).__name__ == "OnProcessExit":
            target = handler.kwargs["target_action"]
            name = next(n for n, node in nodes.items() if node is target)
            on_exit[name] = handler.kwargs["on_exit"]
    return {"module": module, "nodes": nodes, "on_exit": on_exit, "context": context}


def _exit(loop: dict[str, Any], name: str, returncode: int = 0) -> str | None:
    """What launch does when ``name`` exits (with ``returncode``): 'stop <node>', 'shutdown' or None."""
    actions = loop["on_exit"][name](types.SimpleNamespace(returncode=returncode), loop["context"])
    if not actions:
        return None
    (action,) = actions
    if type(action).__name__ == "Shutdown":
        return "shutdown"
    assert type(action).__name__ == "EmitEvent"
    event = action.kwargs["event"]
    assert type(event).__name__ == "ShutdownProcess"
    _, target = event.kwargs["process_matcher"]
    return "stop " + next(n for n, node in loop["nodes"].items() if node is target)


def test_when_the_plant_exits_the_controller_then_the_recorder_are_stopped_one_after_the_other(loop) -> None:
    assert set(loop["on_exit"]) == {"plant", "controller", "recorder"}
    assert _exit(loop, "plant") == "stop controller"          # the plant is done: valve neutral, final status
    assert _exit(loop, "controller") == "stop recorder"       # only once the controller has exited
    assert _exit(loop, "recorder") == "shutdown"              # the bag is closed: the launch ends


def test_a_node_that_exits_first_is_skipped_and_the_loop_runs_on_without_the_plant_exiting(loop) -> None:
    assert _exit(loop, "controller") is None                  # a controller gone cleanly: the plant decides
    assert _exit(loop, "plant") == "stop recorder"            # (a lockstep plant gives up, exit 1)
    assert _exit(loop, "recorder") == "shutdown"


@pytest.mark.parametrize("failed", ["recorder", "controller"])
def test_a_node_that_fails_while_the_plant_runs_stops_the_plant_then_the_rest(loop, failed) -> None:
    """E.g. a recorder refusing its bag directory at start (exit 2): the plant, waiting for its
    subscribers, would wait forever and the launch never end; it is stopped (valve neutral),
    then the node still running."""
    assert _exit(loop, failed, returncode=2) == "stop plant"
    other = "controller" if failed == "recorder" else "recorder"
    assert _exit(loop, "plant", returncode=130) == f"stop {other}"
    assert _exit(loop, other) == "shutdown"


def test_a_failure_during_a_shutdown_of_launch_adds_nothing(loop) -> None:
    loop["context"].is_shutdown = True
    assert _exit(loop, "recorder", returncode=1) is None


def test_during_a_shutdown_of_launch_itself_the_handlers_add_nothing(loop) -> None:
    """Ctrl-C: launch gives every process SIGINT itself; a second Shutdown from a handler made
    jazzy's launch fail ("Cannot shutdown a ROS adapter that is not running", exit code 1)."""
    loop["context"].is_shutdown = True
    assert [_exit(loop, name) for name in ("recorder", "plant", "controller")] == [None, None, None]


def test_the_recorder_is_given_time_to_drain_before_sigterm(loop) -> None:
    recorder = loop["nodes"]["recorder"]
    assert float(recorder.kwargs["sigterm_timeout"]) > 5.0    # the recorder's drain_timeout_s default
    assert "sigterm_timeout" not in loop["nodes"]["plant"].kwargs


def test_next_to_stop(loop) -> None:
    next_to_stop = loop["module"].next_to_stop
    assert next_to_stop(set()) is None and next_to_stop({"recorder", "controller"}) is None
    assert next_to_stop({"plant"}) == "controller"
    assert next_to_stop({"plant", "controller"}) == "recorder"
    assert next_to_stop({"plant", "recorder"}) == "controller"
    assert next_to_stop({"plant", "controller", "recorder"}) == ""
