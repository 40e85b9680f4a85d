"""``ehs-ros virtual-bench``: a simulated hydraulic bench behind a Modbus TCP server
(:mod:`ehs_ros.virtual_bench`; a thread per connection, all at the process's scheduling)."""

from __future__ import annotations

import argparse
import json
import signal
import sys

from ..backends.register_map import DEFAULT_MAP, load_register_map
from ..config import ConfigError
from ..model import PlantParameters

NAME = "virtual-bench"
HELP = "serve the simulated cylinder as a Modbus TCP bench"
DESCRIPTION = ("Serve the simulated cylinder (wall-clock time) on Modbus TCP with the bench register map, for "
               "the modbus backend without hardware; faults on request (--fault, and a JSON-lines control port).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1; loopback only unless you mean it)")
    parser.add_argument("--port", type=int, default=None,
                        help="Modbus TCP port (default: the map's connection.port; 0 = any free port)")
    parser.add_argument("--control-port", type=int, default=None,
                        help="JSON-lines fault-injection port (default: the map's virtual_bench.control_port; "
                             "0 there = Modbus port + 1)")
    parser.add_argument("--map", default=DEFAULT_MAP, help=f"register map YAML (default {DEFAULT_MAP})")
    parser.add_argument("--plant", default=None,
                        help="plant parameter YAML (default: the map's virtual_bench.plant_file)")
    parser.add_argument("--watchdog", type=float, default=None,
                        help="valve neutral after this long without a valve write [s] (default: the map's; 0 = off)")
    parser.add_argument("--noise", type=float, default=None,
                        help="sensor noise of the integer signals, std dev [counts] (default: the map's)")
    parser.add_argument("--seed", type=int, default=None, help="noise seed")
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC",
                        help="scheduled fault KIND[:SIGNAL][=VALUE][@START_S][+DURATION_S]; KIND: drop, silence, "
                             "delay (VALUE s), freeze (SIGNAL), spike (SIGNAL, VALUE SI), fault; e.g. "
                             "freeze:pressure_a@3+1, spike:position=0.01@4, delay=0.03@2+1, drop@5+2 (repeatable)")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this long [s] (default 0 = never)")
    parser.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                        help="serve at SCHED_FIFO priority N (1..99), holding the CPU wake-up latency request as "
                             "the realtime nodes do: a bench answers each poll in time only if it wakes in time "
                             "(default 0 = normal scheduling; refused = a warning, normal scheduling)")


def _check_port(name: str, value: int | None) -> None:
    if value is not None and not 0 <= value <= 65535:
        raise ConfigError(f"{name}={value}: must be 0..65535 (0 = any free port)")


#: The largest --watchdog, --noise or --duration: 1e9 (s; counts), beyond it the clocks overflow.
MAX_TIME_S = 1e9


def run(args: argparse.Namespace) -> int:
    from ..virtual_bench import VirtualBench, parse_fault_spec

    _check_port("--port", args.port)
    _check_port("--control-port", args.control_port)
    for name in ("watchdog", "noise", "duration"):
        value = getattr(args, name)
        if value is not None and not (value == value and 0 <= value <= MAX_TIME_S):
            raise ConfigError(f"--{name}={value}: must be a finite number in [0, {MAX_TIME_S:g}]")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        raise ConfigError(f"--seed={args.seed}: must be an integer in [0, 2**32 - 1] (numpy's seed range)")
    if not 0 <= args.realtime_priority <= 99:
        raise ConfigError(f"--realtime-priority={args.realtime_priority}: allowed 0 (off) or 1..99 (SCHED_FIFO)")
    reg_map = load_register_map(args.map)
    schedule = [parse_fault_spec(spec, reg_map) for spec in args.fault]
    plant = PlantParameters.from_yaml(args.plant) if args.plant else None
    bench = VirtualBench(reg_map, host=args.host, port=args.port, control_port=args.control_port, plant=plant,
                         watchdog_s=args.watchdog, noise_counts=args.noise, seed=args.seed)

    realtime = "normal scheduling"
    if args.realtime_priority:
        from ..nodes._realtime import set_realtime_priority

        ok, realtime = set_realtime_priority(args.realtime_priority, owns_process=True)   # ehs-ros's own process
        if not ok:
            print(f"ehs-ros virtual-bench: warning: {realtime}", file=sys.stderr, flush=True)

    from ..nodes._realtime import freeze_startup_objects

    bench.start()                       # ConfigError (one line) if a port cannot be had
    stop = []
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):     # before the line: a SIGTERM right after it stops cleanly
            signal.signal(sig, lambda *_: stop.append(True))
        freeze_startup_objects()        # this process's own: no full collection walks the start-up objects
        print(json.dumps({"virtual_bench": "listening", "host": bench.host, "port": bench.port,
                          "control_port": bench.control_port, "map": reg_map.source, "scheduling": realtime,
                          "device_id": bench.device_id, "faults_scheduled": [r for _, r in schedule]}), flush=True)
        bench.serve(schedule, duration_s=args.duration, should_stop=lambda: bool(stop))
    finally:
        bench.stop()
    status = bench.model.status()
    print(json.dumps({"virtual_bench": "stopped", "requests": status["requests"], "writes": status["writes"],
                      "connections_dropped": bench.connections_dropped}), flush=True)
    return 0
