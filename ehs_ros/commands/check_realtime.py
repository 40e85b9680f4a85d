"""``ehs-ros check-realtime``: what this machine's scheduling does to a periodic loop at a rate
(:mod:`ehs_ros.realtime_check`): late and missed ticks, their distribution and maximum, whether
SCHED_FIFO and the CPU wake-up latency request were granted, steal time, the machine's floor
and the rate it holds; a warning naming the floor when the rate asked for is beyond it. It
never refuses (exit 0 with the warning); a bad option is a usage error (exit 2)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from .. import preflight
from ..config import ConfigError

NAME = "check-realtime"
HELP = "measure this machine's floor for realtime runs"
DESCRIPTION = ("Run a bare periodic loop at --rate for --duration seconds with the nodes' real-time set-up "
               "(SCHED_FIFO, CPU wake-up latency request) and report the late and missed ticks, steal time, the "
               "machine's floor and the rate it can hold; warns when --rate is beyond it. ehs-ros run --mode "
               "realtime makes a short one first.")
MAX_DURATION_S = 3600.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..realtime_check import DEFAULT_DURATION_S, DEFAULT_RATE_HZ

    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help=f"loop rate [Hz] (default {DEFAULT_RATE_HZ:g})")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                   help=f"how long to measure [s] (default {DEFAULT_DURATION_S:g})")
    p.add_argument("--priority", type=int, default=None,
                   help="SCHED_FIFO priority 1..99, 0 = normal scheduling (default: the nodes', 50)")
    p.add_argument("--json", type=Path, default=None, help="also write the result as JSON here")
    preflight.add_force_argument(p)


def check_arguments(args: argparse.Namespace) -> None:
    """One line per bad option (ConfigError, exit 2)."""
    if not (math.isfinite(args.rate) and args.rate > 0) or args.rate > 1e6:
        raise ConfigError(f"--rate={args.rate!r} Hz: must be a number > 0 and <= 1e6")
    if not (math.isfinite(args.duration) and 0 < args.duration <= MAX_DURATION_S):
        raise ConfigError(f"--duration={args.duration!r} s: must be a number > 0 and <= {MAX_DURATION_S:g}")
    if args.priority is not None and not 0 <= args.priority <= 99:
        raise ConfigError(f"--priority={args.priority!r}: allowed 0 (normal scheduling) or 1..99 (SCHED_FIFO)")
    if args.json is not None:
        preflight.output_file(args.json, "--json", force=getattr(args, "force", False))


def run(args: argparse.Namespace) -> int:
    from ..realtime_check import check

    check_arguments(args)
    result = check(args.rate, args.duration, args.priority)
    for line in result.lines():
        print(line, file=sys.stderr if line.startswith("WARNING") else sys.stdout, flush=True)
    if args.json is not None:
        preflight.write_results(args.json, json.dumps(result.as_dict(), indent=2, sort_keys=True), "result")
    return 0
