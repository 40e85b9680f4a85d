"""ehs-ros replay: play a rosbag2 bag into ROS 2 (the ``replay`` node, options as ``ros2 bag play``)."""

from __future__ import annotations

import argparse
import re
import sys
from typing import Any

from ..config import ConfigError

NAME = "replay"
HELP = "play a bag into ROS 2 with its recorded timing"
DESCRIPTION = ("Play a rosbag2 bag into ROS 2 with its recorded timing (the replay node; options as ros2 bag "
               "play).")
DEFAULT_CLOCK_HZ = 40.0   # ros2 bag play --clock without a value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="bag directory or .mcap/.db3 file (any rosbag2 bag: v4-v9, mcap/sqlite3, split, zstd)")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="rate factor; 0 = as fast as possible (default 1)")
    p.add_argument("-l", "--loop", action="store_true", help="play again at the end, until stopped")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                   help="start this many bag seconds after the first message")
    p.add_argument("--playback-duration", type=float, default=0.0, metavar="S",
                   help="play this many bag seconds (default: to the end)")
    p.add_argument("-d", "--delay", type=float, default=0.0, metavar="S",
                   help="wait this many seconds before playing (subscribers match)")
    p.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="play only these topics")
    p.add_argument("-e", "--regex", default="", help="also play topics matching this regex")
    p.add_argument("--exclude-topics", nargs="+", default=[], metavar="TOPIC", help="do not play these topics")
    p.add_argument("-x", "--exclude-regex", default="", help="do not play topics matching this regex")
    p.add_argument("--qos-profile-overrides-path", default="", metavar="YAML",
                   help="per-topic QoS overrides (rosbag2's format)")
    p.add_argument("--clock", type=float, nargs="?", const=DEFAULT_CLOCK_HZ, default=0.0, metavar="HZ",
                   help=f"publish /clock with the bag time at HZ (default {DEFAULT_CLOCK_HZ:g} when given alone)")
    p.add_argument("-p", "--start-paused", action="store_true", help="start paused (services ~/resume, ~/play_next)")
    p.add_argument("-m", "--remap", nargs="+", default=[], metavar="OLD:=NEW", help="remap topics")
    p.add_argument("--best-effort", action="store_true", help="play the readable part of a damaged bag")
    p.add_argument("--strict", action="store_true",
                   help="also count the messages published while no subscriber was matched as not delivered "
                        "(any message known not delivered, not played or not acknowledged, is exit 1 anyway)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--node-name", default="",
                   help="node name (default replay; rosbag2_player gives rosbag2's services)")
    p.add_argument("--info", action="store_true", help="print the bag's topics, counts and QoS, and exit")


def _quoted(value: str) -> str:
    """A YAML single-quoted string (rcl parses -p values as YAML: '[a-z]' would be a list)."""
    return "'" + value.replace("'", "''") + "'"


def _list(values: list[str]) -> str:
    return "[" + ", ".join(_quoted(v) for v in values) + "]"


def ros_arguments(args: Any) -> list[str]:
    """The node's command line (``--ros-args -p ...``) for these options."""
    out = ["--ros-args", "-p", f"bag:={_quoted(str(args.bag))}", "-p", f"rate:={float(args.rate)!r}",
           "-p", f"loop:={'true' if args.loop else 'false'}",
           "-p", f"start_offset_s:={float(args.start_offset)!r}",
           "-p", f"duration_s:={float(args.playback_duration)!r}", "-p", f"delay_s:={float(args.delay)!r}",
           "-p", f"clock:={float(args.clock)!r}",
           "-p", f"start_paused:={'true' if args.start_paused else 'false'}",
           "-p", f"best_effort:={'true' if args.best_effort else 'false'}",
           "-p", f"strict:={'true' if args.strict else 'false'}",
           "-p", f"quiet:={'true' if args.quiet else 'false'}"]
    if args.topics:
        out += ["-p", f"topics:={_list(args.topics)}"]
    if args.exclude_topics:
        out += ["-p", f"exclude_topics:={_list(args.exclude_topics)}"]
    if args.regex:
        out += ["-p", f"topics_regex:={_quoted(args.regex)}"]
    if args.exclude_regex:
        out += ["-p", f"exclude_regex:={_quoted(args.exclude_regex)}"]
    if args.qos_profile_overrides_path:
        out += ["-p", f"qos_profile_overrides_path:={_quoted(args.qos_profile_overrides_path)}"]
    for remap in args.remap:
        if ":=" not in remap:
            raise ConfigError(f"--remap {remap!r}: allowed OLD:=NEW")
        out += ["-r", remap]
    if args.node_name:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,254}", args.node_name):   # rcl's rule (was: RCLError, rc 1)
            raise ConfigError(f"--node-name={args.node_name!r}: must be a ROS node name: letters, digits and '_', "
                              "not starting with a digit, at most 255 characters")
        out += ["-r", f"__node:={args.node_name}"]
    return out


def print_info(path: str, best_effort: bool) -> int:
    from ..bag.reader import BagReadError, open_bag
    from ..replay.qos import DEFAULT_DEPTH, UNANNOUNCED, describe_offered, describe_replayed, replay_qos

    try:
        bag = open_bag(path, best_effort=best_effort)
    except BagReadError as exc:
        raise ConfigError(f"cannot read bag: {exc}") from None
    with bag:
        count = bag.message_count
        print(f"bag:       {bag.path}")
        print(f"storage:   {bag.storage_identifier}, {len(bag.files)} file(s)"
              + (f", metadata version {bag.metadata.version}" if bag.metadata else ", no metadata.yaml"))
        if count:
            print(f"duration:  {bag.duration_ns / 1e9:.6f} s from {bag.start_time_ns / 1e9:.6f}")
        print(f"messages:  {count}")
        unannounced = False
        for topic in bag.topics.values():
            offers = topic.offered_qos_profiles
            offered = "; ".join(f"[{describe_offered(q)}]" for q in offers) or "none recorded"
            unannounced = unannounced or any(q.history == "unknown" for q in offers)
            print(f"  {topic.name}  {topic.type}  {topic.message_count} msgs")
            print(f"      offered QoS: {offered}; replayed as {describe_replayed(replay_qos(offers))}")
        if unannounced:
            print(f"note:      {UNANNOUNCED}: a publisher's history and depth do not travel over DDS discovery, "
                  f"so a recorder (ros2 bag record too) stores history unknown, depth 0; the replay then "
                  f"publishes keep_last {DEFAULT_DEPTH} (--qos-profile-overrides-path sets another)")
        for problem in bag.problems:
            print(f"problem:   {problem}")
    return 0


def check_topics(path: str, topics: list[str], best_effort: bool) -> None:
    """``--topics`` given alone (no --regex) and none of them in the bag: nothing would play;
    refused naming the bag's topics. (A bag that cannot be read is the node's to report.)"""
    from ..bag.reader import BagReadError, open_bag

    try:
        bag = open_bag(path, best_effort=best_effort)
    except BagReadError:
        return
    with bag:
        names = sorted(bag.topics)
    if not set(topics) & set(names):
        raise ConfigError(f"--topics {' '.join(topics)}: none of them is in the bag {path}; its topics: "
                          f"{', '.join(names) or 'none'}")


def run(args: argparse.Namespace) -> int:
    if args.info:
        return print_info(args.bag, args.best_effort)
    if args.topics and not args.regex:
        check_topics(args.bag, args.topics, args.best_effort)
    from ..nodes import replay

    return replay.main([sys.argv[0], *ros_arguments(args)])
