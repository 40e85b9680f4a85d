"""The ehs_ros loop on an apt/colcon ROS 2 install: plant, controller and recorder.

    ros2 launch ehs_ros ehs_loop.launch.py law:=optimal_reaching
    ros2 launch ehs_ros ehs_loop.launch.py namespace:=/rig1 mode:=realtime duration_s:=20
    ros2 launch ehs_ros ehs_loop.launch.py params_file:=/path/to/params.yaml

Arguments:

- ``law``: the controller's ``law`` parameter.
- ``namespace`` (default ``/``): the namespace of all three nodes, so of the whole loop (its
  topics are relative); ``/clock`` is remapped into it (``clock``), so two lockstep loops on one
  domain keep their own simulated time. Launch one loop per namespace to run rigs side by side.
- ``mode`` (``lockstep`` or ``realtime``): the plant's and the controller's ``mode``.
- ``use_sim_time`` (default false): the ``use_sim_time`` parameter of all three nodes.
- ``duration_s`` (default 0 = forever): the plant's run length; a finite run ends the launch
  when the plant exits (the controller, then the recorder are stopped: "Stop order" below).
  The launch also ends whenever the plant exits (e.g. a fault), and when the recorder or the
  controller fails (exits with an error) while the plant runs: the plant is stopped first.
- ``params_file``: an extra ROS 2 parameters file given to all three nodes after their own.
  Its node keys must match the nodes' fully qualified names: in a namespace, write
  ``/**/controller:`` (or ``/rig1/controller:``) rather than ``controller:``.

Each node first gets the values of its own share/ehs_ros/msgs_config/<node>.params.yaml (plant,
controller) if installed, read here and passed by value so that they apply in any namespace.
Plant and controller are managed (lifecycle) nodes started with ``autostart:=false``; the launch
takes them through their transitions in the order of ``ehs-ros run``: configure the controller,
then the plant, activate the controller, then the plant (``ros2 lifecycle get /plant`` shows
where they are), each requested from a timer of launch's own ROS node once the one before was
taken and the node's ``change_state`` service is ready (launch_ros's ``ChangeState`` event is
not used: it waits for the service in a thread that the end of the launch tears down under it,
"cannot use Destroyable because destruction was requested" and exit code 1, e.g. when the
recorder refused its bag directory at start). A refused transition is logged by the node with
its reason and stops the loop (plant first, then the rest in order: the launch ends). The plant waits
for the controller and the recorder before sample 0 (in lockstep it paces on the recorder,
``recorder_window`` 50 as in ``ehs-ros run``: the bag is complete however loaded the machine; in
realtime, ``wait_for_recorder``: no sample before the recorder is ready and matched).

Stop order. When the plant exits (a finite run ends, or a fault) the loop stops in the order
that loses nothing, one process after the other: the plant has put the valve neutral and
sent its final status; then the controller gets SIGINT, and once it has exited the recorder
(it drains, then closes the bag); once the recorder has exited the launch ends. A node that
exits by itself earlier is skipped. On Ctrl-C (or a SIGINT/SIGTERM to ``ros2 launch``) launch
itself gives every process SIGINT at once (jazzy's launch has no stop order for its own
shutdown), and each node stops safely on its own: the plant puts the valve neutral first, a
controller that stops first leaves the valve to the plant's stale-command watchdog, the
recorder drains until the plant's and the controller's final status (bounded by its
``drain_timeout_s``) before it closes the bag. The recorder's SIGTERM escalation waits
``RECORDER_SIGTERM_TIMEOUT_S`` (launch's default 5 s could cut a drain short).
The pip/venv path has no ``ros2 launch``: there run the nodes as ``lib/ehs_ros/<node>``, or
``ehs-ros run --namespace /rig1``.
"""

import os

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler, Shutdown
from launch.event_handlers import OnProcessExit
from launch.events import matches_action
from launch.events.process import ShutdownProcess
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from lifecycle_msgs.msg import Transition

PACKAGE = "ehs_ros"
MODES = ("lockstep", "realtime")
RECORDER_WINDOW = 50   # samples the lockstep plant may run ahead of the recorder (ehs_ros.commands.run)
#: The recorder's SIGINT -> SIGTERM escalation [s]: above its drain (drain_timeout_s, 5 s by default).
RECORDER_SIGTERM_TIMEOUT_S = 20
#: Who stops after whom once the plant has exited (each after the one before it has exited).
STOP_ORDER = ("plant", "controller", "recorder")
#: The lifecycle transitions the launch requests, in ehs-ros run's order (each once the one
#: before it was taken).
START_SEQUENCE = (("controller", "configure"), ("plant", "configure"), ("controller", "activate"),
                  ("plant", "activate"))
TRANSITION_IDS = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE}
#: How often the launch's lifecycle driver looks at its pending request [s].
START_POLL_S = 0.05


def next_to_stop(exited):
    """The node to stop next (SIGINT) given the names of the nodes that have exited; None while
    the plant runs (the loop goes on); "" once all have exited (then the launch ends)."""
    if STOP_ORDER[0] not in exited:
        return None
    return next((name for name in STOP_ORDER if name not in exited), "")


def _node_params(node: str) -> list:
    """The node's own params file's values (a dict), or nothing if it is not installed."""
    path = os.path.join(get_package_share_directory(PACKAGE), "msgs_config", f"{node}.params.yaml")
    if not os.path.isfile(path):
        return []
    with open(path, encoding="utf-8") as stream:
        data = yaml.safe_load(stream) or {}
    values = (data.get(node) or {}).get("ros__parameters") or {}
    return [values] if values else []


def _flag(name: str, value: str) -> bool:
    if value.lower() in ("true", "1", "yes"):
        return True
    if value.lower() in ("false", "0", "no"):
        return False
    raise ValueError(f"launch argument {name}={value!r} is invalid; allowed: true or false")


def _nodes(context):
    arg = {name: LaunchConfiguration(name).perform(context)
           for name in ("law", "params_file", "namespace", "mode", "use_sim_time", "duration_s")}
    if arg["params_file"] and not os.path.isfile(arg["params_file"]):
        raise FileNotFoundError(f"params_file {arg['params_file']!r} does not exist")
    if arg["mode"] not in MODES:
        raise ValueError(f"launch argument mode={arg['mode']!r} is invalid; allowed: {', '.join(MODES)}")
    try:
        duration = float(arg["duration_s"])
    except ValueError:
        duration = -1.0
    if not duration >= 0:
        raise ValueError(f"launch argument duration_s={arg['duration_s']!r} is invalid; allowed: seconds >= 0")
    namespace = arg["namespace"].strip() or "/"
    extra_files = [arg["params_file"]] if arg["params_file"] else []
    common = {"use_sim_time": _flag("use_sim_time", arg["use_sim_time"])}

    def node(executable, extra=None, managed=False, **process):
        # plant and controller are managed nodes: started unconfigured (autostart false), the
        # transitions below take them through configure and activate
        kind = LifecycleNode if managed else Node
        return kind(
            **process,
            package=PACKAGE,
            executable=executable,
            name=executable,
            namespace=namespace,
            # the loop's own sim time and diagnostics (ehs_ros.topics.loop_ros_arguments)
            remappings=[("/clock", "clock"), ("/diagnostics", "diagnostics")],
            output="screen",
            parameters=_node_params(executable) + extra_files
            + [{**common, **(extra or {}), **({"autostart": False} if managed else {})}],
        )

    controller = node("controller", {"law": arg["law"], "mode": arg["mode"]}, managed=True)
    # lockstep: the plant paces on the recorder's watermark as in ehs-ros run (docs/loop_protocol.md):
    # without it a loaded machine can overflow a per-step queue of the recorder
    # realtime: no sample before the recorder is ready and matched (a realtime sample cannot be re-sent)
    pacing = {"recorder_window": RECORDER_WINDOW} if arg["mode"] == "lockstep" else {"wait_for_recorder": True}
    plant = node("plant", {"wait_for_subscribers": 2, "mode": arg["mode"], "duration_s": duration,
                           "exit_when_done": duration > 0, **pacing}, managed=True)
    recorder = node("recorder", sigterm_timeout=str(RECORDER_SIGTERM_TIMEOUT_S))
    actions = {"plant": plant, "controller": controller, "recorder": recorder}
    exited = set()

    def stop_in_order(name):
        # once the plant has exited: SIGINT the next node of STOP_ORDER still running, each only
        # after the one before it has exited; the launch ends after the last
        def on_exit(event, context):
            exited.add(name)
            following = next_to_stop(exited)
            if following is None and getattr(event, "returncode", 0) and not context.is_shutdown:
                # the recorder or the controller failed (e.g. a bag directory that exists)
                # while the plant runs or waits for it: stop the plant (valve neutral), the
                # rest follows in order; a clean exit leaves the decision to the plant
                return [EmitEvent(event=ShutdownProcess(process_matcher=matches_action(actions["plant"])))]
            if following is None or context.is_shutdown:
                # the loop goes on; or launch is shutting down already (Ctrl-C): it stops every
                # process itself, and a second Shutdown would fail ("Cannot shutdown a ROS
                # adapter that is not running", exit code 1)
                return None
            if following == "":
                return [Shutdown(reason="the loop stopped in order: plant, controller, recorder")]
            return [EmitEvent(event=ShutdownProcess(process_matcher=matches_action(actions[following])))]
        return on_exit

    def drive_lifecycle(context):
        # START_SEQUENCE from a timer of launch's own ROS node: each request once the one before
        # it was taken and the node's change_state service is ready, none once a node has exited
        # or launch shuts down. Nothing waits in a thread: launch_ros's ChangeState event waits
        # for the service in one, which the end of the launch tears down under it ("cannot use
        # Destroyable because destruction was requested", launch exit code 1, e.g. when the
        # recorder refused its bag directory at start). A refused transition (the node logs why)
        # stops the plant, and the rest in order: the launch ends instead of waiting forever.
        from launch_ros.ros_adapters import get_ros_node
        from lifecycle_msgs.srv import ChangeState

        ros = get_ros_node(context)
        prefix = "/" + namespace.strip("/")
        clients = {name: ros.create_client(ChangeState, f"{prefix.rstrip('/')}/{name}/change_state")
                   for name in ("controller", "plant")}
        progress = {"step": 0, "pending": None}

        def tick():
            if exited or context.is_shutdown or progress["step"] >= len(START_SEQUENCE):
                timer.cancel()
                return
            name, label = START_SEQUENCE[progress["step"]]
            pending = progress["pending"]
            if pending is None:
                if clients[name].service_is_ready():
                    request = ChangeState.Request()
                    request.transition.id = TRANSITION_IDS[label]
                    progress["pending"] = clients[name].call_async(request)
                return
            if not pending.done():
                return
            progress["pending"] = None
            if pending.exception() is not None or not pending.result().success:
                ros.get_logger().error(f"{name}: {label} refused (its log says why); stopping the loop")
                timer.cancel()
                stop = ShutdownProcess(process_matcher=matches_action(actions["plant"]))
                context.asyncio_loop.call_soon_threadsafe(lambda: context.emit_event_sync(stop))
                return
            progress["step"] += 1
            if progress["step"] == len(START_SEQUENCE):
                timer.cancel()                                   # all taken: the loop runs

        timer = ros.create_timer(START_POLL_S, tick)
        return None

    return [
        recorder,
        controller,
        plant,
        # the order of ehs-ros run: configure the controller, then the plant; activate the
        # controller, then the plant (which waits for the recorder and the controller before sample 0)
        OpaqueFunction(function=drive_lifecycle),
        # a finite run (or a plant fault) ends the launch, the nodes stopped one after the other
        *(RegisterEventHandler(OnProcessExit(target_action=action, on_exit=stop_in_order(name)))
          for name, action in actions.items()),
    ]


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "law",
                default_value="optimal_reaching",
                description="Control law for the controller node (a module of ehs_ros/laws/)",
            ),
            DeclareLaunchArgument(
                "params_file",
                default_value="",
                description="extra ROS 2 parameters YAML for all three nodes (after their own files)",
            ),
            DeclareLaunchArgument(
                "namespace",
                default_value="/",
                description="namespace of the loop's nodes and topics (e.g. /rig1); one loop per namespace",
            ),
            DeclareLaunchArgument(
                "mode", default_value="lockstep", choices=list(MODES),
                description="lockstep (deterministic, the plant waits for each command) or realtime",
            ),
            DeclareLaunchArgument(
                "use_sim_time", default_value="false", choices=["true", "false"],
                description="use_sim_time of all three nodes",
            ),
            DeclareLaunchArgument(
                "duration_s", default_value="0.0",
                description="run length [s]; 0 = forever; a finite run ends the launch when the plant exits",
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
