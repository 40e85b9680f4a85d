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
        "launch_ros.ros_adapters": [],
    }
    modules = {}
    for module_name, classes in names.items():
        module = types.ModuleType(module_name)
        for name in classes:
            setattr(module, name, type(name, (_Recorded,), {}))
        modules[module_name] = module
    modules["launch.events"].matches_action = lambda action: ("matches", action)
    modules["launch.substitutions"].LaunchConfiguration = _LaunchConfiguration
    modules["launch_ros.ros_adapters"].get_ros_node = lambda context: context.ros_node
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
    drivers = [e.kwargs["function"] for e in entities if type(e).__name__ == "OpaqueFunction"]
    on_exit = {}
    for entity in entities:
        if type(entity).__name__ != "RegisterEventHandler":
            continue
        handler = entity.args[0]
        if type(handler).__name__ == "OnProcessExit":
            target = handler.kwargs["target_action"]
            name = next(n for n, node in nodes.items() if node is target)
            on_exit[name] = handler.kwargs["on_exit"]
    return {"module": module, "nodes": nodes, "on_exit": on_exit, "context": context, "drivers": drivers}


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


# ---------------------------------------------------------------- the start sequence
class _Future:
    def __init__(self) -> None:
        self.result_value: Any = None

    def done(self) -> bool:
        return self.result_value is not None

    def exception(self) -> Any:
        return None

    def result(self) -> Any:
        return self.result_value


class _Client:
    def __init__(self, name: str, calls: list) -> None:
        self.name, self.calls, self.ready = name, calls, False

    def service_is_ready(self) -> bool:
        return self.ready

    def call_async(self, request: Any) -> _Future:
        future = _Future()
        self.calls.append((self.name, request.transition.id, future))
        return future


class _RosNode:
    """launch's own ROS node: clients, one timer (ticked by hand), a logger."""

    def __init__(self) -> None:
        self.calls: list = []
        self.clients: dict[str, _Client] = {}
        self.timer: Any = None
        self.errors: list[str] = []

    def create_client(self, _type: Any, name: str) -> _Client:
        self.clients[name] = _Client(name, self.calls)
        return self.clients[name]

    def create_timer(self, _period: float, callback: Any) -> Any:
        self.timer = types.SimpleNamespace(callback=callback, cancelled=False)
        self.timer.cancel = lambda: setattr(self.timer, "cancelled", True)
        return self.timer

    def get_logger(self) -> Any:
        return types.SimpleNamespace(error=self.errors.append)

    def tick(self, times: int = 1) -> None:
        for _ in range(times):
            if not self.timer.cancelled:
                self.timer.callback()


def _driven(loop: dict[str, Any]) -> _RosNode:
    """Run the launch file's lifecycle driver on a stand-in of launch's ROS node."""
    ros = _RosNode()
    context = loop["context"]
    context.ros_node = ros
    context.events = []
    context.emit_event_sync = context.events.append
    context.asyncio_loop = types.SimpleNamespace(call_soon_threadsafe=lambda fn: fn())
    (driver,) = loop["drivers"]
    assert driver(context) is None
    return ros


def _answer(ros: _RosNode, success: bool = True) -> None:
    ros.calls[-1][2].result_value = types.SimpleNamespace(success=success)


def test_the_start_sequence_is_run_s_order_each_once_its_service_is_ready(loop) -> None:
    """configure the controller, then the plant, activate the controller, then the plant; each
    request once the one before was taken and the node's change_state service is ready (no
    thread waits for a service: launch_ros's ChangeState event did, and the end of a launch
    tore it down under it: "cannot use Destroyable because destruction was requested")."""
    from lifecycle_msgs.msg import Transition

    ros = _driven(loop)
    controller, plant = ros.clients["/controller/change_state"], ros.clients["/plant/change_state"]
    ros.tick(3)
    assert ros.calls == []                                   # no service yet: nothing requested
    plant.ready = True
    ros.tick()
    assert ros.calls == []                                   # the controller first
    controller.ready = True
    ros.tick(3)
    assert [(n, t) for n, t, _ in ros.calls] == [("/controller/change_state", Transition.TRANSITION_CONFIGURE)]
    for target, transition in [("/plant/change_state", Transition.TRANSITION_CONFIGURE),
                               ("/controller/change_state", Transition.TRANSITION_ACTIVATE),
                               ("/plant/change_state", Transition.TRANSITION_ACTIVATE)]:
        _answer(ros)
        ros.tick(2)
        assert (ros.calls[-1][0], ros.calls[-1][1]) == (target, transition)
    _answer(ros)
    ros.tick()
    assert len(ros.calls) == 4 and ros.timer.cancelled and ros.errors == []


def test_nothing_is_requested_once_a_node_has_exited(loop) -> None:
    ros = _driven(loop)
    assert _exit(loop, "recorder", returncode=2) == "stop plant"     # e.g. its bag directory exists
    ros.clients["/controller/change_state"].ready = True
    ros.tick()
    assert ros.calls == [] and ros.timer.cancelled


def test_a_pending_request_is_left_when_launch_shuts_down(loop) -> None:
    ros = _driven(loop)
    ros.clients["/controller/change_state"].ready = True
    ros.tick()
    loop["context"].is_shutdown = True                      # Ctrl-C: launch stops everything itself
    _answer(ros)
    ros.tick()
    assert len(ros.calls) == 1 and ros.timer.cancelled and loop["context"].events == []


def test_a_refused_transition_stops_the_plant_and_so_the_loop(loop) -> None:
    ros = _driven(loop)
    ros.clients["/controller/change_state"].ready = True
    ros.tick()
    _answer(ros, success=False)                              # e.g. a bad parameter: the node says why
    ros.tick(3)
    assert len(ros.calls) == 1 and ros.timer.cancelled
    assert ros.errors == ["controller: configure refused (its log says why); stopping the loop"]
    (event,) = loop["context"].events
    assert type(event).__name__ == "ShutdownProcess"
    assert event.kwargs["process_matcher"] == ("matches", loop["nodes"]["plant"])
    assert _exit(loop, "plant") == "stop controller"        # then the rest in order


def test_in_a_namespace_the_services_are_the_namespace_s(loop, monkeypatch: pytest.MonkeyPatch) -> None:
    loop["context"]["namespace"] = "/rig1"
    opaque = next(e for e in loop["module"].generate_launch_description().args[0]
                  if type(e).__name__ == "OpaqueFunction")
    entities = opaque.kwargs["function"](loop["context"])
    loop["drivers"] = [e.kwargs["function"] for e in entities if type(e).__name__ == "OpaqueFunction"]
    ros = _driven(loop)
    assert set(ros.clients) == {"/rig1/controller/change_state", "/rig1/plant/change_state"}
