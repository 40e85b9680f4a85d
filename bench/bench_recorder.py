"""Recorder throughput: publish N JointState messages as fast as possible into the recorder.

    python bench/bench_recorder.py [--messages 100000] [--runs 3] [--config both]
                                   [--executor events] [--rate 0]

Each run starts ``python -m ehs_ros.nodes.recorder`` in its own process (own ROS domain,
localhost discovery, recording /plant/joint_state only), waits until both ends are matched
(our publisher sees the subscription and the recorder lists the topic in metadata.yaml),
publishes N samples back to back (position[0] = sequence number, frame_id = a per-run marker,
stamp = sequence number x 1 ms, with a latched lockstep plant settings message so the
recorder's completeness accounting and watermark run as in a lockstep loop), waits until the
recorder has drained, stops it with SIGINT and reads the bag back. Reported:

* written msg/s: our messages in the bag / span of their receive times (log_time);
* lost: N minus the distinct sequence numbers in the bag;
* published msg/s, for reference (the recorder cannot write faster than this);
* the watermark of the recorder's last recorder_progress message (through_ns, which must be
  the last sample's stamp when nothing was lost) and the load average of the machine
  (os.getloadavg) at the end of each configuration.

Two configurations (``--config contract|deep|both``):

* ``contract``: the QoS of msgs_config/topics.yaml on both ends (reliable, keep_last 1000).
  A Python publisher outruns a Python subscriber here, and keep_last lets the publisher drop
  samples the subscriber has not acknowledged yet: losses measure that QoS, not the writer.
* ``deep``: the same but with queues that cannot overflow during the run (publisher keep_last
  depth N, recorder ``queue_depth:=N``): the recorder's lossless throughput.

The median over the runs is printed per configuration. Target: >= 20,000 msg/s written, 0 lost.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_ros import topics  # noqa: E402
from ehs_ros.bag import BagFormatError, read_metadata  # noqa: E402

JS_TOPIC = topics.topic_name("joint_state")
PLANT_SETTINGS = topics.topic_name("plant_settings")
PROGRESS = topics.topic_name("recorder_progress")
TAU_NS = 1_000_000
CONFIGS = ("contract", "deep")


@dataclass(frozen=True)
class RunResult:
    published: int
    written: int
    lost: int
    foreign: int
    publish_rate: float
    write_rate: float
    through_ns: int | None = None


def _metadata_topics_and_count(bag_dir: Path) -> tuple[set[str], int]:
    try:
        metadata = read_metadata(bag_dir)
    except BagFormatError:
        return set(), -1
    return {t.topic_metadata.name for t in metadata.topics_with_message_count}, \
        metadata.message_count


def _wait(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def run_once(messages: int, config: str, executor: str, rate: float, workdir: Path) -> RunResult:
    import json

    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    domain = random.randint(1, 100)
    marker = f"bench-{os.getpid()}-{time.monotonic_ns()}"  # our samples, not a stranger's
    deep = config == "deep"
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    bag_dir = workdir / f"bench_{config}_{time.monotonic_ns()}"
    args = [sys.executable, "-m", "ehs_ros.nodes.recorder", "--ros-args",
            "-p", f"output_dir:={bag_dir}", "-p", f"topics:=['{JS_TOPIC}', '{PLANT_SETTINGS}']",
            "-p", f"executor:={executor}"]
    if deep:
        args += ["-p", f"queue_depth:={messages}"]
    with (workdir / "recorder.log").open("ab") as log:
        recorder = subprocess.Popen(args, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("bench_publisher", context=context)
    try:
        qos = topics.topic_qos("joint_state")
        if deep:
            qos.depth = messages
        pub = node.create_publisher(JointState, JS_TOPIC, qos)
        settings = node.create_publisher(String, PLANT_SETTINGS, topics.topic_qos("plant_settings"))
        settings.publish(String(data=json.dumps({"mode": "lockstep", "tau_s": TAU_NS * 1e-9})))
        progress = []
        node.create_subscription(String, PROGRESS, lambda m: progress.append(m.data),
                                 topics.topic_qos("recorder_progress"))
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        _wait(lambda: pub.get_subscription_count() >= 1, 60, "the recorder to subscribe")
        _wait(lambda: JS_TOPIC in _metadata_topics_and_count(bag_dir)[0], 60,
              "the recorder to match this publisher")
        msg = JointState(name=["cylinder"], position=[0.0], velocity=[0.0], effort=[0.0])
        msg.header.frame_id = marker
        start = time.perf_counter()
        stamp = msg.header.stamp
        for seq in range(messages):
            msg.position[0] = float(seq)
            stamp.sec, stamp.nanosec = divmod(seq * TAU_NS, 1_000_000_000)
            pub.publish(msg)
            if rate and seq % 50 == 49:
                ahead = (seq + 1) / rate - (time.perf_counter() - start)
                if ahead > 0:
                    time.sleep(ahead)
        publish_s = time.perf_counter() - start
        last, last_change = -1, time.monotonic()

        def drained() -> bool:  # all counted, or nothing new for 2 s (the rest was lost)
            nonlocal last, last_change
            count = _metadata_topics_and_count(bag_dir)[1]
            if count != last:
                last, last_change = count, time.monotonic()
            executor.spin_once(timeout_sec=0.0)
            return count >= messages + 1 or time.monotonic() - last_change > 2.0

        _wait(drained, 300, "the recorder to drain")
        spun = time.monotonic() + 0.5
        while time.monotonic() < spun:
            executor.spin_once(timeout_sec=0.05)
        recorder.send_signal(signal.SIGINT)
        if recorder.wait(timeout=60) != 0:
            raise RuntimeError(f"recorder exited with {recorder.returncode}")
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    result = _read_back(bag_dir, marker, messages, messages / publish_s)
    last = json.loads(progress[-1]) if progress else {}
    return RunResult(**{**result.__dict__, "through_ns": last.get("through_ns")})


def _read_back(bag_dir: Path, marker: str, messages: int, publish_rate: float) -> RunResult:
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    seqs: set[float] = set()
    times: list[int] = []
    foreign = 0
    for info in read_metadata(bag_dir).files:
        with (bag_dir / info.path).open("rb") as stream:
            for _schema, _channel, message in make_reader(stream).iter_messages(topics=[JS_TOPIC]):
                sample = deserialize_message(message.data, JointState)
                if sample.header.frame_id != marker:  # another process shares the domain
                    foreign += 1
                    continue
                seqs.add(sample.position[0])
                times.append(message.log_time)
    span_s = (max(times) - min(times)) / 1e9 if len(times) > 1 else float("nan")
    return RunResult(messages, len(times), messages - len(seqs), foreign, publish_rate,
                     len(times) / span_s if span_s else float("nan"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--messages", type=int, default=100_000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--config", choices=(*CONFIGS, "both"), default="both")
    parser.add_argument("--executor", choices=("events", "single_threaded"), default="events")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="publish at this rate in msg/s (default 0: as fast as possible)")
    args = parser.parse_args(argv)
    configs = CONFIGS if args.config == "both" else (args.config,)
    summary = []
    with tempfile.TemporaryDirectory(prefix="bench_recorder_") as tmp:
        for config in configs:
            results = []
            for run in range(args.runs):
                result = run_once(args.messages, config, args.executor, args.rate, Path(tmp))
                results.append(result)
                extra = f" (ignored {result.foreign} of another process)" if result.foreign else ""
                print(f"{config} run {run + 1}: published {result.published} at "
                      f"{result.publish_rate:,.0f} msg/s; written {result.written} at "
                      f"{result.write_rate:,.0f} msg/s; lost {result.lost}; watermark "
                      f"{'ok' if result.through_ns == (args.messages - 1) * TAU_NS else result.through_ns}{extra}",
                      flush=True)
            summary.append(
                f"{config}: median over {len(results)} runs ({args.executor} executor, "
                f"{args.messages} messages): written "
                f"{statistics.median(r.write_rate for r in results):,.0f} msg/s, lost "
                f"{statistics.median(r.lost for r in results):g}, published "
                f"{statistics.median(r.publish_rate for r in results):,.0f} msg/s; load average "
                f"{' '.join(f'{x:.2f}' for x in os.getloadavg())} (1/5/15 min)")
    print("\n".join(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
