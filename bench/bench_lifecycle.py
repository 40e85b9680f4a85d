"""What the managed nodes' transitions cost: each lifecycle transition of the plant and the
controller, as ``ehs-ros run`` takes it (a change_state service call over DDS, answered when
the node's hook is done), medians of ``--cycles`` cycles configure -> activate -> deactivate
-> cleanup, with the machine's load average beside them.

    PYTHONPATH=. .venv/bin/python bench/bench_lifecycle.py [--cycles 5] [--mode lockstep]

Both nodes run as separate processes (autostart:=false) on a private domain; the plant with
``wait_for_subscribers:=0`` so that activate does not wait for a controller. The controller's
configure includes compiling (loading from numba's cache) the law(s): one law in lockstep,
all four in realtime; the first configure of a process loads them (numba's on-disk cache),
later ones reuse them, hence "first configure" beside the medians.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from contextlib import ExitStack

from ehs_ros.nodes._harness import Listener
from ehs_ros.nodes.lifecycle_client import LifecycleClient

TRANSITIONS = ("configure", "activate", "deactivate", "cleanup")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5)
    parser.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    args = parser.parse_args(argv)
    times: dict[tuple[str, str], list[float]] = {}
    with ExitStack() as stack:
        listener = stack.enter_context(Listener(topics=()))
        client = LifecycleClient(listener.node)
        processes = {
            "controller": stack.enter_context(listener.node_process(
                "controller", {"autostart": False, "mode": args.mode})),
            "plant": stack.enter_context(listener.node_process(
                "plant", {"autostart": False, "mode": args.mode, "wait_for_subscribers": 0})),
        }
        targets = {name: f"/{listener.prefix}/{name}" for name in processes}
        for name, target in targets.items():
            if not client.wait_for(target, 120.0):
                print(f"{name} did not come up:\n{processes[name].output()}", file=sys.stderr)
                return 1
        for _ in range(args.cycles):
            for transition in TRANSITIONS:
                for name in ("controller", "plant"):
                    start = time.perf_counter()
                    if not client.change(targets[name], transition, 120.0):
                        print(f"{name}: {transition} refused:\n{processes[name].output()}", file=sys.stderr)
                        return 1
                    times.setdefault((name, transition), []).append(time.perf_counter() - start)
        for target in targets.values():
            client.change(target, "shutdown", 60.0)
    load = os.getloadavg()
    print(f"lifecycle transitions ({args.mode}), median of {args.cycles} cycles [ms]; "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    for name in ("controller", "plant"):
        cells = "  ".join(f"{t} {statistics.median(times[(name, t)]) * 1e3:7.1f}" for t in TRANSITIONS)
        print(f"  {name:<10} {cells}   (first configure {times[(name, 'configure')][0] * 1e3:.0f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
