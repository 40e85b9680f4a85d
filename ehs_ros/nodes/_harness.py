"""Running the nodes as separate processes and listening to them (tests and benchmarks).

- :func:`node_command` builds ``python -m ehs_ros.nodes.<node> --ros-args -p name:=value ...``.
- :class:`NodeProcess` starts one node with a private ROS domain, and stops it (SIGINT,
  then SIGKILL after a timeout); its combined output is kept in a temporary file.
- :class:`Listener` is an rclpy node in the calling process, in its own rclpy context on the
  same domain, spun by a background thread; it records the loop's topics as they arrive.
  ``listener.node_process(node, parameters)`` starts a node on the listener's domain and
  inside its private prefix (:func:`isolation_args`), so that another run that happens to
  pick the same domain neither sees nor disturbs this one.

Not used by the nodes themselves.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from ._cdr import read_joint_state, read_valve_command

ROOT = Path(__file__).resolve().parents[2]


def random_domain_id() -> int:
    """A ROS domain id in 1..100 (each test/bench run its own)."""
    return random.SystemRandom().randint(1, 100)


def format_parameter(value: Any) -> str:
    """A value as rcl parses it on the command line (-p name:=value). A string that starts
    with ``{`` (a JSON object: no ROS 2 parameter value is a mapping) is passed YAML-quoted,
    so that it arrives as that string."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str) and value.startswith("{"):
        return "'" + value.replace("'", "''") + "'"
    return str(value)


def node_command(node: str, parameters: Mapping[str, Any] | None = None,
                 extra_ros_args: Sequence[str] = ()) -> list[str]:
    args = [sys.executable, "-m", f"ehs_ros.nodes.{node}", "--ros-args"]
    for name, value in (parameters or {}).items():
        args += ["-p", f"{name}:={format_parameter(value)}"]
    return args + list(extra_ros_args)


def isolation_args(prefix: str) -> list[str]:
    """ROS arguments that put a node in namespace /prefix: the loop's topics are relative, so
    that is the whole loop (and its clock, :func:`ehs_ros.topics.loop_ros_arguments`)."""
    from .. import topics

    return topics.loop_ros_arguments(f"/{prefix}")


def node_environment(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    path = env.get("PYTHONPATH", "")
    if str(ROOT) not in path.split(os.pathsep):
        env["PYTHONPATH"] = str(ROOT) + (os.pathsep + path if path else "")
    return env


class NodeProcess:
    """One node in a subprocess: ``with NodeProcess('plant', params, domain) as p: ...``."""

    def __init__(self, node: str, parameters: Mapping[str, Any] | None, domain_id: int,
                 extra_ros_args: Sequence[str] = ()):
        self.node = node
        self.command = node_command(node, parameters, extra_ros_args)
        self.domain_id = domain_id
        self._log = tempfile.TemporaryFile(mode="w+b")  # noqa: SIM115 - open as long as the node
        self.process: subprocess.Popen | None = None

    def start(self) -> NodeProcess:
        self.process = subprocess.Popen(self.command, env=node_environment(self.domain_id), cwd=str(ROOT),
                                        stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return self

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def returncode(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def wait(self, timeout: float) -> int:
        """Wait for the process to end by itself; TimeoutExpired after ``timeout`` s."""
        assert self.process is not None
        return self.process.wait(timeout=timeout)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGINT, then SIGKILL if it has not ended within ``timeout`` s; the exit code."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=timeout)
        return self.process.returncode

    def output(self) -> str:
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode("utf-8", errors="replace")

    def wait_for_output(self, text: str, timeout: float) -> bool:
        """True once ``text`` appears in the output, False on timeout or exit."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if self.returncode is not None:
                return text in self.output()
            time.sleep(0.05)
        return False


class Listener:
    """Records joint_state, valve_voltage, diagnostics and the settings topics of one domain.

    ``rows[key]`` holds tuples as they arrive (see the ``_on_*`` methods for their fields);
    ``settings[key]`` the latest settings JSON string. Any other String topic of topics.yaml
    (``plant_status``, ``controller_status``, ``safety_events``, ``recorder_progress``) may be
    listed in ``topics`` too: its rows are ``(json_text,)``, ``settings[key]`` the latest one.
    ``publisher(key)`` plays a node's part (e.g. a rogue controller, or a fake recorder
    publishing ``recorder_progress``). Use as a context manager.

    Without ``domain_id`` it picks a random domain on which no other node is seen after
    ``DISCOVERY_WAIT_S`` (other test runs on this machine use random domains too); the nodes
    under test are then started on ``listener.domain_id``.
    """

    TOPICS = ("joint_state", "valve_voltage", "diagnostics", "controller_settings", "plant_settings")
    DISCOVERY_WAIT_S = 0.7
    DOMAIN_TRIES = 8

    def __init__(self, domain_id: int | None = None, topics: Sequence[str] = TOPICS, name: str = "ehs_listener"):
        import rclpy

        from . import _spin

        self.prefix = f"ehs_{os.getpid()}_{random.SystemRandom().randrange(16 ** 6):06x}"

        from ..domain_lock import DomainLock

        self._domain_lock: DomainLock | None = None
        for _ in range(self.DOMAIN_TRIES if domain_id is None else 1):
            self.domain_id: int = random_domain_id() if domain_id is None else domain_id
            if domain_id is None:
                # the lock ehs-ros run takes too: no other run or Listener of this machine
                # picks this domain while we hold it (nodes of other tools still show below)
                self._domain_lock = DomainLock.acquire(self.domain_id)
                if self._domain_lock is None:
                    continue
            self._init_context(name)
            if domain_id is not None or not self._foreign_nodes():
                break
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)
            if self._domain_lock is not None:
                self._domain_lock.release()
        else:
            raise RuntimeError(f"no free ROS domain found in {self.DOMAIN_TRIES} tries")
        self.rows: dict[str, list[tuple]] = {key: [] for key in topics}
        self.valve_tokens: dict[float | None, int] = {}  # pairing token of valve commands -> count
        self.settings: dict[str, str] = {}
        self._lock = threading.Lock()
        self.subscriptions = {key: self._subscribe(key) for key in topics}
        from rclpy.experimental import EventsExecutor
        from rclpy.task import Future

        self._stop = Future()
        self._executor = EventsExecutor(context=self.context)
        self._thread = threading.Thread(target=_spin.spin, args=(self._executor, self.node, self._stop),
                                        name="ehs-listener", daemon=True)
        self._thread.start()

    def _init_context(self, name: str) -> None:
        import rclpy
        from rclpy.context import Context

        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, namespace=f"/{self.prefix}", context=self.context)

    def _foreign_nodes(self) -> list[str]:
        """Names of other nodes on this domain, after a discovery wait."""
        time.sleep(self.DISCOVERY_WAIT_S)
        own = (self.node.get_name(), self.node.get_namespace())
        return [f"{ns}/{n}" for n, ns in self.node.get_node_names_and_namespaces() if (n, ns) != own]

    def topic_name(self, key: str) -> str:
        """The name of topic ``key`` inside this listener's prefix (its namespace)."""
        from .. import topics

        name = topics.topic(key).name
        if name.startswith("/"):            # /clock, /diagnostics: remapped into the namespace (isolation_args)
            return f"/{self.prefix}{name}"
        return topics.topic_name(key, f"/{self.prefix}")

    def node_process(self, node: str, parameters: Mapping[str, Any] | None = None) -> NodeProcess:
        """A (not yet started) node process on this domain, inside this listener's prefix."""
        return NodeProcess(node, parameters, self.domain_id, extra_ros_args=isolation_args(self.prefix))

    RAW = ("joint_state", "valve_voltage", "diagnostics")   # read from the CDR bytes (cheaper at 1 kHz)

    def _subscribe(self, key: str) -> Any:
        from .. import topics

        spec = topics.topic(key)
        cls = topics.message_class(spec.type)
        callback = getattr(self, f"_on_{key}", None)
        if callback is None and spec.type == "std_msgs/msg/String":
            def callback(msg: Any, key: str = key) -> None:     # JSON topics: status, events, progress
                self.settings[key] = msg.data
                self.rows[key].append((msg.data,))
        if callback is None:
            raise ValueError(f"Listener: no handler for topic {key!r} ({spec.type})")
        return self.node.create_subscription(cls, self.topic_name(key), callback, topics.topic_qos(key),
                                             raw=key in self.RAW)

    # ------------------------------------------------------------------ callbacks
    def _on_joint_state(self, data: bytes) -> None:   # (stamp_ns, y, y_dot, F_net, receive wall time ns)
        sample = read_joint_state(data)
        if sample is not None:
            self.rows["joint_state"].append((*sample, time.time_ns()))

    def _on_valve_voltage(self, data: bytes) -> None:  # (stamp_ns, u, receive wall time ns)
        command = read_valve_command(data)
        if command is not None:
            self.rows["valve_voltage"].append((command[0], command[1], time.time_ns()))
            token = command[2]
            key = None if token is None or token != token else token      # NaN: an unpaired controller's
            self.valve_tokens[key] = self.valve_tokens.get(key, 0) + 1

    def _on_diagnostics(self, data: bytes) -> None:   # the diagnostics fields, in DIAGNOSTIC_FIELDS order
        from ..loop.step_diagnostics import DIAGNOSTIC_FIELDS, decode, to_float

        decoded = decode(data)
        if decoded is not None:
            values = decoded[1]
            self.rows["diagnostics"].append(tuple(to_float(values.get(f, "nan")) for f in DIAGNOSTIC_FIELDS))

    def _on_controller_settings(self, msg: Any) -> None:
        self.settings["controller_settings"] = msg.data
        self.rows["controller_settings"].append((msg.data,))

    def _on_plant_settings(self, msg: Any) -> None:
        self.settings["plant_settings"] = msg.data
        self.rows["plant_settings"].append((msg.data,))

    def pair(self, timeout: float = 10.0) -> tuple[bool, str]:
        """Ask the plant inside this listener's prefix to pair (its ``plant/pair`` service), as a
        controller does: (success, message); the message of a granted pairing is its JSON
        (``token``, ``pairing``, ``controller``, ``plant``, ``run``). A test that plays the
        controller publishes its commands with that token (:func:`valve_command`)."""
        from std_srvs.srv import Trigger

        from ..loop.supervisor import PAIR_SERVICE

        client = self.node.create_client(Trigger, f"/{self.prefix}/{PAIR_SERVICE}")
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                return False, f"no {PAIR_SERVICE} service within {timeout:g} s"
            future = client.call_async(Trigger.Request())
            deadline = time.monotonic() + timeout
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.01)
            if not future.done():
                return False, f"no answer of {PAIR_SERVICE} within {timeout:g} s"
            answer = future.result()
            return bool(answer.success), str(answer.message)
        finally:
            self.node.destroy_client(client)

    # ------------------------------------------------------------------ access
    def json_rows(self, key: str) -> list[Any]:
        """The JSON messages received on a String topic ``key``, decoded, in order."""
        import json

        return [json.loads(row[0]) for row in list(self.rows[key])]

    def latest_json(self, key: str) -> Any:
        """The last JSON message of a String topic ``key`` (None before the first)."""
        import json

        text = self.settings.get(key)
        return None if text is None else json.loads(text)

    def array(self, key: str) -> np.ndarray:
        rows = list(self.rows[key])
        return np.array(rows, dtype=float) if rows else np.empty((0, 0))

    def count(self, key: str) -> int:
        return len(self.rows[key])

    def wait_until(self, predicate: Callable[[], bool], timeout: float, poll: float = 0.02) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(poll)
        return predicate()

    def publisher(self, key: str) -> Any:
        """A publisher on the topic ``key`` with its contract QoS (to play a node's part)."""
        from .. import topics

        spec = topics.topic(key)
        return self.node.create_publisher(topics.message_class(spec.type), self.topic_name(key),
                                          topics.topic_qos(key))

    def matched(self, key: str) -> int:
        """Publishers matched with our subscription of ``key``."""
        return self.subscriptions[key].get_publisher_count()

    def wait_for_subscribers(self, status_key: str, keys: Sequence[str], timeout: float, count: int = 1) -> bool:
        """True once the node's latest ``status_key`` JSON (``controller_status``: its
        ``subscribers``) says that its publisher of each topic in ``keys`` has matched at least
        ``count`` subscriptions, within ``timeout`` s. That is the writers' end of discovery,
        which this process cannot see (:meth:`matched` is its readers' end; DDS matches each
        end on its own): a message published before it never reaches us. Subscribes to
        ``status_key`` (latched) if it is not among the listener's topics."""
        if status_key not in self.subscriptions:
            self.rows.setdefault(status_key, [])
            self.subscriptions[status_key] = self._subscribe(status_key)
        names = [self.topic_name(key) for key in keys]

        def matched() -> bool:
            status = self.latest_json(status_key) or {}
            subscribers = status.get("subscribers") or {}
            return all(subscribers.get(name, 0) >= count for name in names)

        return self.wait_until(matched, timeout)

    def call(self, future_factory: Callable[[], Any], timeout: float) -> Any:
        """Create an rclpy future (e.g. a service call) and wait for its result."""
        future = future_factory()
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError(f"no answer within {timeout} s")
            time.sleep(0.01)
        return future.result()

    def close(self) -> None:
        import rclpy

        if not self._stop.done():
            self._stop.set_result(None)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        if self._domain_lock is not None:
            self._domain_lock.release()

    def __enter__(self) -> Listener:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def valve_command(stamp_ns: int, u: float, token: float | None = None) -> Any:
    """A valve command (sensor_msgs/JointState) as the controller sends it: u [V] in effort[0],
    the pairing token in effort[1] (None: a command without one), header.frame_id empty."""
    from sensor_msgs.msg import JointState

    from ..loop.supervisor import PAIRING_TOKEN_NAME

    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.name = ["servo_valve"] if token is None else ["servo_valve", PAIRING_TOKEN_NAME]
    msg.effort = [float(u)] if token is None else [float(u), float(token)]
    return msg


def pairing_token(message: str) -> float:
    """The token of a granted pairing's answer (:meth:`Listener.pair`), as the wire carries it."""
    import json

    return float(json.loads(message)["token"])

