"""Replay speed: as fast as possible (messages/s) and real-time timing error (vs the recorded schedule).

    PYTHONPATH=. .venv/bin/python bench/bench_replay.py [--seconds 20] [--runs 3]
        [--realtime-seconds 10] [--realtime-priority 0] [--skip-recorder]

The bag holds the loop's small messages, as the recorder writes them: joint_state,
chamber_pressure_a/b, valve_voltage and diagnostics at 1 kHz each (5,000 msg/s of bag time,
64-132 bytes of CDR), ``--seconds`` long (default 20 s = 100,000 messages), written by
ehs_ros.bag.BagWriter. Printed, each with the load average beside it (medians of ``--runs``):

As fast as possible (rate 0):
  1. reader     ehs_ros.bag.reader iterating the raw messages (rosbags underneath)
  2. core       the Player (read-ahead thread, schedule) with a publish that does nothing
  3. publish    rclpy ``Publisher.publish(bytes)`` alone, one topic, no subscriber: rclpy's floor
  4. node       the replay node process (python -m ehs_ros.nodes.replay, rate:=0) with no
                subscriber: its own "played N messages in X s" line
  5. node→recorder  the node into the project's recorder process (queue_depth big enough):
                messages in the re-recorded bag / span of their receive times, and how many
                arrived (the publishers' keep_last history drops what the subscriber did not take)

Real time (rate 1): the Player with the node's publishers (rclpy, raw CDR) in this process,
``--realtime-seconds`` of the bag; error = monotonic time just before each publish minus its
scheduled time (wall anchor + log-time offset). p50, p99, max over all messages. With
``--realtime-priority N`` (default 50, the node's default) the player thread runs SCHED_FIFO N
as the node's ``realtime_priority`` parameter does; 0 = normal scheduling. The process's GIL
switch interval is the node's (ehs_ros.nodes._realtime.LOOP_SWITCH_INTERVAL_S, which
``prepare_loop_process`` sets) unless ``--switch-interval``.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_ros import topics as contract  # noqa: E402
from ehs_ros.bag import BagWriter, BagWriterOptions, TopicMetadata, open_bag  # noqa: E402
from ehs_ros.nodes._harness import NodeProcess, random_domain_id  # noqa: E402
from ehs_ros.replay import Player, PlayOptions  # noqa: E402

MS = 1_000_000
T0 = 1_700_000_000_000_000_000


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f}"


def make_bag(path: Path, seconds: float) -> int:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import FluidPressure, JointState

    from ehs_ros.loop.step_diagnostics import StepDiagnosticsEncoder
    from ehs_ros.bag.qos import QosProfileRecord
    from ehs_ros.nodes.recorder import qos_record

    keys = ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage", "diagnostics")
    n = int(seconds * 1000)
    count = 0
    with BagWriter(path, BagWriterOptions()) as bag:
        handles = {}
        for key in keys:
            spec = contract.topic(key)
            profile: QosProfileRecord = qos_record(contract.topic_qos(key))
            handles[key] = bag.add_topic(TopicMetadata(contract.topic_name(key), spec.type,
                                                       offered_qos_profiles=(profile,)))
        js = JointState(name=["cylinder"], position=[0.0], velocity=[0.0], effort=[0.0])
        valve = JointState(name=["servo_valve"], effort=[0.0])
        p = FluidPressure()
        diag = StepDiagnosticsEncoder()
        row = [0.0] * 9
        for k in range(n):
            t = T0 + k * MS
            sec, nsec = divmod(t, 10**9)
            for msg in (js, valve, p):
                msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            js.position[0] = 1e-3 * k
            p.fluid_pressure = 5e6 + k
            valve.effort[0] = 0.1 * (k % 7)
            row[0] = k * 1e-3
            bag.write(handles["joint_state"], serialize_message(js), t)
            bag.write(handles["chamber_pressure_a"], serialize_message(p), t + 1000)
            bag.write(handles["chamber_pressure_b"], serialize_message(p), t + 2000)
            bag.write(handles["valve_voltage"], serialize_message(valve), t + 50_000)
            bag.write(handles["diagnostics"], diag.encode(t, row), t + 60_000)
            count += 5
    return count


def rate_of(runs: int, fn) -> tuple[float, str]:
    values = []
    for _ in range(runs):
        count, seconds = fn()
        values.append(count / seconds)
    return statistics.median(values), load()


def bench_reader(bag_dir: Path):
    with open_bag(bag_dir) as bag:
        t = time.perf_counter()
        n = sum(1 for _ in bag.messages())
        return n, time.perf_counter() - t


def bench_core(bag_dir: Path):
    with open_bag(bag_dir) as bag:
        count = [0]

        def publish(message):
            count[0] += 1
        player = Player(bag, publish, PlayOptions(rate=0.0))
        t = time.perf_counter()
        player.run()
        return count[0], time.perf_counter() - t


class RosSide:
    """An rclpy context/node in this process with the replay node's publishers."""

    def __init__(self, bag, domain: int) -> None:
        import rclpy
        from rclpy.context import Context

        from ehs_ros.nodes.replay import _rclpy_qos
        from ehs_ros.replay.qos import replay_qos

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(f"bench_replay_{os.getpid()}", context=self.context)
        self.publish = {}
        for name, info in bag.topics.items():
            cls = contract.message_class(info.type)
            self.publish[name] = self.node.create_publisher(
                cls, name, _rclpy_qos(replay_qos(info.offered_qos_profiles))).publish

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def bench_publish(bag_dir: Path, ros: RosSide, n: int = 100_000):
    with open_bag(bag_dir) as bag:
        data = next(iter(bag.messages(topics=[contract.topic_name("joint_state")]))).data
    publish = ros.publish[contract.topic_name("joint_state")]
    t = time.perf_counter()
    for _ in range(n):
        publish(data)
    return n, time.perf_counter() - t


_PLAYED = re.compile(r"played (\d+) messages of \d+ topics in ([0-9.]+) s")


def bench_node(bag_dir: Path, domain: int, cpu: list[float] | None = None):
    """The node's messages and its play time; ``cpu`` gets the process's whole CPU time [s]
    (user + system, start-up included: rusage of the reaped child)."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    process = NodeProcess("replay", {"bag": str(bag_dir), "rate": 0.0, "quiet": True}, domain)
    with process:
        process.wait(600)
        match = _PLAYED.search(process.output())
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if not match:
        raise RuntimeError(process.output())
    if cpu is not None:
        cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return int(match.group(1)), float(match.group(2))


def bench_node_to_recorder(bag_dir: Path, expected: int, rate: float):
    """The replay node into the recorder: (received, span of receive times [s], timing errors [ns]
    of the re-recorded log times against the source's, after removing their median)."""
    import rclpy
    from rclpy.context import Context
    from std_srvs.srv import Trigger

    from ehs_ros.bag import read_metadata

    domain = random_domain_id()
    out = Path(tempfile.mkdtemp(prefix="bench_replay_")) / "rerecorded"
    names = list(open_bag(bag_dir).topics)
    recorder = NodeProcess("recorder", {"output_dir": str(out), "queue_depth": expected,
                                        "topics": "[" + ", ".join(f"'{n}'" for n in names) + "]"}, domain)
    node_name = f"replay_bench_{os.getpid()}"
    replay = NodeProcess("replay", {"bag": str(bag_dir), "rate": rate, "quiet": True, "start_paused": True},
                         domain, extra_ros_args=["-r", f"__node:={node_name}"])
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node(f"bench_client_{os.getpid()}", context=context)
    try:
        with recorder, replay:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                try:
                    if len(read_metadata(out).topics_with_message_count) == len(names):
                        break
                except Exception:
                    pass
                time.sleep(0.1)
            time.sleep(1.0)
            client = node.create_client(Trigger, f"/{node_name}/resume")
            assert client.wait_for_service(timeout_sec=60)
            future = client.call_async(Trigger.Request())
            from rclpy.executors import SingleThreadedExecutor

            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            executor.spin_until_future_complete(future, timeout_sec=60)
            executor.shutdown()
            replay.wait(600)
            last, stable = -1, 0
            while stable < 3:          # until the recorder's count stops growing
                time.sleep(1.0)
                try:
                    count = read_metadata(out).message_count
                except Exception:
                    count = -1
                stable = stable + 1 if count == last else 0
                last = count
            recorder.stop()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    with open_bag(out) as again, open_bag(bag_dir) as source:
        got = [(m.topic, m.data, m.log_time_ns) for m in again.messages()]
        sent = {(m.topic, m.data): m.log_time_ns for m in source.messages()}
    times = np.array([t for _, _, t in got], dtype=np.int64)
    errors = []
    for topic, data, t in got:
        for cut in range(4):   # DDS pads a payload to a multiple of 4 bytes with zeros
            original = sent.get((topic, data[:len(data) - cut] if cut else data))
            if original is not None:
                errors.append(t - original)
                break
    errors = np.array(errors, dtype=np.int64)
    span = (times.max() - times.min()) / 1e9 if len(times) > 1 else float("nan")
    return len(got), span, errors - np.median(errors) if len(errors) else errors


def bench_realtime(bag_dir: Path, ros: RosSide, seconds: float, priority: int):
    with open_bag(bag_dir) as bag:
        stamps: list[tuple[int, int]] = []
        publish = ros.publish
        now = time.monotonic_ns

        def on_message(message):
            stamps.append((now(), message.log_time_ns))
            publish[message.topic](message.data)

        player = Player(bag, on_message, PlayOptions(rate=1.0, duration_s=seconds))
        note = "normal scheduling"

        def run():
            nonlocal note
            if priority:
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
                    note = f"SCHED_FIFO {priority}"
                except OSError as exc:
                    note = f"SCHED_FIFO refused ({exc.strerror})"
            player.run()
        thread = threading.Thread(target=run)
        thread.start()
        thread.join()
        wall = np.array([w for w, _ in stamps], dtype=np.int64)
        bag_t = np.array([b for _, b in stamps], dtype=np.int64)
        scheduled = player._wall_anchor + (bag_t - player._bag_anchor)  # rate 1, no re-anchoring
        return wall - scheduled, note


def _node_switch_interval() -> float:
    """The interpreter switch interval the replay node's process runs with [s]."""
    from ehs_ros.nodes._realtime import LOOP_SWITCH_INTERVAL_S

    return LOOP_SWITCH_INTERVAL_S


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="bag length [s] (5,000 msg/s)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--realtime-seconds", type=float, default=10.0)
    parser.add_argument("--realtime-priority", type=int, default=50,
                        help="SCHED_FIFO of the player thread, as the node's default; 0 = normal scheduling")
    parser.add_argument("--skip-recorder", action="store_true")
    parser.add_argument("--switch-interval", type=float, default=None,
                        help="sys.setswitchinterval for this process [s] (default: as the replay node's process runs)")
    parser.add_argument("--only-realtime", action="store_true")
    args = parser.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    sys.setswitchinterval(_node_switch_interval() if args.switch_interval is None else args.switch_interval)
    work = Path(tempfile.mkdtemp(prefix="bench_replay_"))
    bag_dir = work / "loop"
    n = make_bag(bag_dir, args.seconds)
    if args.only_realtime:
        with open_bag(bag_dir) as bag:
            ros = RosSide(bag, random_domain_id())
        for priority in (args.realtime_priority, 0):
            errors, note = bench_realtime(bag_dir, ros, args.realtime_seconds, priority)
            us = np.abs(errors) / 1e3
            print(f"real time, publish side ({note}): p50 {np.percentile(us, 50):.1f} us, "
                  f"p99 {np.percentile(us, 99):.1f} us, max {us.max():.1f} us   ({load()})")
        ros.close()
        return 0
    print(f"bag: {n} messages, 5 topics at 1 kHz, {args.seconds:g} s ({bag_dir}); {load()}")
    value, ld = rate_of(args.runs, lambda: bench_reader(bag_dir))
    print(f"1. reader                      {value:12,.0f} msg/s   ({ld})")
    value, ld = rate_of(args.runs, lambda: bench_core(bag_dir))
    print(f"2. player core, no publish     {value:12,.0f} msg/s   ({ld})")
    domain = random_domain_id()
    with open_bag(bag_dir) as bag:
        ros = RosSide(bag, domain)
    try:
        value, ld = rate_of(args.runs, lambda: bench_publish(bag_dir, ros))
        print(f"3. rclpy publish(bytes) alone  {value:12,.0f} msg/s   ({ld})")
        cpu: list[float] = []
        value, ld = rate_of(args.runs, lambda: bench_node(bag_dir, random.randint(101, 200), cpu))
        # CPU per message: the process's CPU time less that of a node playing a 1,000-message
        # bag (start-up and teardown), over the messages in between
        tiny = work / "tiny"
        n_tiny = make_bag(tiny, 0.2)
        startup: list[float] = []
        for _ in range(args.runs):
            bench_node(tiny, random.randint(101, 200), startup)
        per_message = (statistics.median(cpu) - statistics.median(startup)) / (n - n_tiny)
        print(f"4. replay node, rate 0         {value:12,.0f} msg/s   (process CPU {per_message * 1e6:.2f} us/msg "
              f"beyond its start-up {statistics.median(startup):.2f} s; switch interval "
              f"{_node_switch_interval() * 1e3:g} ms; {ld})")
        if not args.skip_recorder:
            received, span, _ = bench_node_to_recorder(bag_dir, n, 0.0)
            print(f"5. node -> recorder, rate 0    {received / span:12,.0f} msg/s   "
                  f"({received}/{n} recorded; {load()})")
        errors, note = bench_realtime(bag_dir, ros, args.realtime_seconds, args.realtime_priority)
        us = np.abs(errors) / 1e3
        print(f"real time, publish side ({note}, {len(errors)} msgs): error p50 {np.percentile(us, 50):.1f} us, "
              f"p99 {np.percentile(us, 99):.1f} us, max {us.max():.1f} us, "
              f"early {int((errors < 0).sum())}   ({load()})")
        if not args.skip_recorder:
            short = work / "short"
            m = make_bag(short, args.realtime_seconds)
            received, _, rec_errors = bench_node_to_recorder(short, m, 1.0)
            us = np.abs(rec_errors) / 1e3
            print(f"real time, at the recorder ({received}/{m} msgs, receive times vs the bag's, "
                  f"median removed): p50 {np.percentile(us, 50):.1f} us, p99 {np.percentile(us, 99):.1f} us, "
                  f"max {us.max():.1f} us   ({load()})")
    finally:
        ros.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
