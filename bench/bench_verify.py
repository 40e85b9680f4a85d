#!/usr/bin/env python3
"""Speed of bag verification and repair (ehs_ros.bag.verify / ehs_ros.bag.repair).

    PYTHONPATH=. .venv/bin/python bench/bench_verify.py [--messages 300000] [--runs 5]

Writes a bag of ``--messages`` JointState messages (one topic, the project's BagWriter, the
default 768 KiB chunks, no compression) in a temporary directory, then reports the median and
min of ``--runs`` wall times of:

1. ``verify_bag`` on the intact bag (what ``read_run`` adds before reading a run);
2. ``verify_bag`` on a copy cut in the middle of a chunk;
3. ``repair_bag(..., output_dir=...)`` of that cut copy (a full rewrite of what is readable).

The machine is shared and noisy: read the medians with the load average printed beside them.
Nothing here is a test.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_typestore

from ehs_ros.bag import BagWriter, TopicMetadata
from ehs_ros.bag.repair import repair_bag
from ehs_ros.bag.verify import verify_bag

JOINT_STATE = "sensor_msgs/msg/JointState"
T0 = 1_700_000_000_000_000_000


def joint_state(ts, seq: int) -> bytes:
    types = ts.types
    msg = types[JOINT_STATE](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=seq // 1000, nanosec=seq % 1000 * 10**6),
            frame_id=""),
        name=["cylinder"], position=np.array([float(seq)]), velocity=np.array([0.5]),
        effort=np.array([-1.0]))
    return bytes(ts.serialize_cdr(msg, JOINT_STATE))


def timed(runs: int, work) -> tuple[float, float]:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=300_000)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    ts = get_typestore(Stores.ROS2_JAZZY)
    root = Path(tempfile.mkdtemp(prefix="bench-verify-"))
    try:
        bag = root / "bag"
        data = joint_state(ts, 1)
        with BagWriter(bag) as writer:
            topic = writer.add_topic(TopicMetadata("/ehs/plant/joint_state", JOINT_STATE))
            for seq in range(args.messages):
                writer.write(topic, data, T0 + seq)
        size = sum(p.stat().st_size for p in bag.glob("*.mcap"))
        print(f"bag: {args.messages} messages, {size / 1e6:.1f} MB; load {os.getloadavg()}")
        median, best = timed(args.runs, lambda: verify_bag(bag))
        print(f"verify intact:    median {median:.3f} s, min {best:.3f} s "
              f"({size / 1e6 / median:.1f} MB/s); load {os.getloadavg()}")
        cut = root / "cut"
        shutil.copytree(bag, cut)
        path = next(cut.glob("*.mcap"))
        content = path.read_bytes()
        path.write_bytes(content[: len(content) // 2 + 12345])
        median, best = timed(args.runs, lambda: verify_bag(cut))
        print(f"verify truncated: median {median:.3f} s, min {best:.3f} s; load {os.getloadavg()}")
        counter = iter(range(10**6))
        median, best = timed(max(1, args.runs // 2),
                             lambda: repair_bag(cut, output_dir=root / f"out{next(counter)}"))
        print(f"repair truncated: median {median:.3f} s, min {best:.3f} s; load {os.getloadavg()}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
