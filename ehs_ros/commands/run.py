"""ehs-ros run: the closed loop over ROS 2 — plant (sim), controller and recorder as separate
processes on a private ROS domain — for one of the paper's scenarios; then the recorded run's
metrics, the bag and a figure."""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..laws import get_law, law_names
from ..nodes._harness import node_command, node_environment, random_domain_id
from ..reproduction import load_scenarios, select_scenarios

NAME = "run"
HELP = ("closed loop over ROS 2: plant (sim), controller and recorder processes on a private domain; "
        "prints the recorded run's metrics, writes the bag and a figure")

MODES = ("lockstep", "realtime")
SOURCES = ("ideal", "model", "differentiator")
STOP_TIMEOUT_S = 15.0
STARTUP_TIMEOUT_S = 60.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--law", default="optimal_reaching", help=f"control law ({', '.join(law_names())})")
    p.add_argument("--scenario", default="2", help="paper scenario id (msgs_config/scenarios.yaml): 1 or 2")
    p.add_argument("--duration", type=float, default=None, help="run length [s] (default: the scenario's, 20 s)")
    p.add_argument("--mode", default="lockstep", choices=MODES,
                   help="lockstep: deterministic, the plant waits for each command; realtime: wall clock")
    p.add_argument("--rate", type=float, default=1000.0, help="control rate [Hz] (tau = 1/rate)")
    p.add_argument("--derivative-source", default="ideal", choices=SOURCES, help="where e_dot, e_ddot come from")
    p.add_argument("--out", type=Path, default=None, help="bag directory (default bags/run-<law>-<time>)")
    p.add_argument("--json", type=Path, default=None, help="also write the metrics as JSON here")
    p.add_argument("--tolerance", type=float, default=1e-4, help="convergence tolerance on |e| [m]")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID (default: a random one in 1..100 on which no other node is seen)")
    p.add_argument("--no-figure", action="store_true", help="skip the PNG")
    p.add_argument("--timeout", type=float, default=None,
                   help="give up after this many seconds of wall time (default: 10x the duration + 60 s)")


def _die_with_parent() -> None:
    """In the child, before exec: receive SIGTERM if ehs-ros run dies (no orphan nodes)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class _Node:
    """One node process; its output goes to <bag parent>/<name>.log."""

    def __init__(self, name: str, parameters: dict[str, Any], domain_id: int, log_dir: Path):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = self.log_path.open("wb")
        self.process = subprocess.Popen(node_command(name, parameters), env=node_environment(domain_id),
                                        stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                        preexec_fn=_die_with_parent)

    def running(self) -> bool:
        return self.process.poll() is None

    def wait_for_log(self, text: str, timeout: float, cancelled: Any = lambda: False) -> bool:
        """True once ``text`` is in the node's log; False if it exits, ``cancelled()`` or
        ``timeout`` s pass."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not cancelled():
            try:
                if text in self.log_path.read_text(errors="replace"):
                    return True
            except OSError:
                pass
            if not self.running():
                return False
            time.sleep(0.05)
        return False

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; the exit code."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.process.poll() is not None:
                break
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                continue
        code = self.process.wait()
        self._log.close()
        return code

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


_PROBE = """
import sys, time, rclpy
from rclpy.context import Context
ctx = Context()
rclpy.init(context=ctx, domain_id=int(sys.argv[1]))
node = rclpy.create_node("ehs_run_domain_probe", context=ctx)
time.sleep(float(sys.argv[2]))
print(len([n for n in node.get_node_names() if n != "ehs_run_domain_probe"]))
"""


def _free_domain(tries: int = 5, listen_s: float = 1.0) -> int:
    """A random ROS domain on which no other node is seen (a separate process probes it, so
    this process starts its nodes without DDS threads of its own)."""
    domain = random_domain_id()
    for _ in range(tries):
        probe = subprocess.run([sys.executable, "-c", _PROBE, str(domain), str(listen_s)],
                               env=node_environment(domain), capture_output=True, text=True, timeout=60)
        if probe.returncode == 0 and probe.stdout.strip() == "0":
            return domain
        domain = random_domain_id()
    return domain


def _check(args: argparse.Namespace) -> None:
    get_law(args.law)
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise ConfigError(f"--rate={args.rate!r} Hz: must be > 0")
    if args.tolerance <= 0 or not math.isfinite(args.tolerance):
        raise ConfigError(f"--tolerance={args.tolerance!r} m: must be > 0")
    if args.domain_id is not None and not 0 <= args.domain_id <= 101:
        raise ConfigError(f"--domain-id={args.domain_id!r}: must be in 0..101")


def run(args: argparse.Namespace) -> int:
    _check(args)
    (scenario,) = select_scenarios(args.scenario, load_scenarios())
    duration = scenario.check_duration(args.duration if args.duration is not None else scenario.duration_s)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    bag_dir = (args.out or Path("bags") / f"run-{args.law}-s{scenario.id}-{stamp}").resolve()
    if bag_dir.exists():
        raise ConfigError(f"--out {bag_dir}: already exists; give a new directory")
    log_dir = bag_dir.parent / f"{bag_dir.name}.logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    domain = args.domain_id if args.domain_id is not None else _free_domain()
    timeout = args.timeout if args.timeout is not None else 10.0 * duration + 60.0
    ref = scenario.reference
    common = {"mode": args.mode, "rate_hz": float(args.rate)}
    controller_params = {
        **common, "law": args.law, "derivative_source": args.derivative_source,
        "reference.amplitude_m": ref.amplitude_m, "reference.frequency_rad_per_s": ref.frequency_rad_per_s,
        "reference.offset_m": ref.offset_m, "activation_delay_s": scenario.activation_delay_s,
    }
    plant_params = {**common, "duration_s": float(duration), "wait_for_subscribers": 2, "exit_when_done": True}
    print(f"ehs-ros run: law {args.law}, scenario {scenario.id}, {duration:g} s, {args.mode} at {args.rate:g} Hz, "
          f"ROS_DOMAIN_ID={domain}, bag {bag_dir}", flush=True)

    nodes: list[_Node] = []
    interrupted = False

    def on_signal(signum: int, _frame: Any) -> None:
        nonlocal interrupted
        interrupted = True

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    start = time.monotonic()
    try:
        # Start in order, each once it is up, so that by the time the plant (which waits for
        # the controller's and the recorder's subscriptions) publishes sample 0 the recorder
        # has long discovered the controller's publishers too: the bag gets every sample.
        failed = None
        for name, params, ready in (("recorder", {"output_dir": str(bag_dir)}, "recording"),
                                    ("controller", controller_params, "controller at"),
                                    ("plant", plant_params, None)):
            node = _Node(name, params, domain, log_dir)
            nodes.append(node)
            if ready is not None and not node.wait_for_log(ready, STARTUP_TIMEOUT_S, lambda: interrupted):
                if interrupted:
                    break
                raise ConfigError(f"{name} did not start within {STARTUP_TIMEOUT_S:g} s:\n{node.tail()}")
        while not interrupted and nodes[-1].running():
            for node in nodes[:-1]:
                if not node.running():
                    failed = node
            if failed is not None or time.monotonic() - start > timeout:
                break
            time.sleep(0.05)
        wall = time.monotonic() - start
    finally:
        # Stop in the order that keeps the bag complete: plant and controller first, recorder last.
        codes = {node.name: node.stop() for node in nodes}
        for s, handler in previous.items():
            signal.signal(s, handler)
    if interrupted:
        print(f"ehs-ros run: interrupted after {wall:.1f} s; nodes stopped, bag finalized in {bag_dir}",
              file=sys.stderr)
    problems = [f"{name} exited with {code}" for name, code in codes.items() if code not in (0, -2, 130)]
    if failed is not None:
        problems.insert(0, f"{failed.name} stopped during the run")
    if not interrupted and not problems and wall > timeout:
        problems.append(f"no end after {timeout:g} s (--timeout)")
    if problems:
        for node in nodes:
            print(f"--- {node.name} log ({node.log_path}):\n{node.tail()}", file=sys.stderr)
        raise ConfigError("; ".join(problems))

    from ..runs import read_run, run_figure

    recorded = read_run(bag_dir)
    metrics = recorded.metrics(window_start_s=scenario.metrics_window_start_s, tolerance_m=args.tolerance)
    metrics.update({"law": args.law, "scenario": scenario.id, "mode": args.mode, "wall_time_s": wall,
                    "bag": str(bag_dir), "message_counts": recorded.message_counts})
    _print_metrics(metrics)
    if not args.no_figure:
        png = run_figure(recorded, bag_dir.parent / f"{bag_dir.name}.png",
                         f"{args.law}, scenario {scenario.id}, {args.mode} at {args.rate:g} Hz (recorded over ROS 2)")
        print(f"figure: {png}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(metrics, indent=2, sort_keys=True))
        print(f"json: {args.json}")
    return 130 if interrupted else 0


def _print_metrics(m: dict[str, Any]) -> None:
    def fmt(v: Any) -> str:
        return "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))

    rows = [
        ("samples recorded", m["samples"]),
        ("wall time, start-up included [s]", m["wall_time_s"]),
        ("loop wall time, first to last sample [s]", m.get("loop_wall_time_s")),
        ("samples per second (wall)", m.get("samples_per_s_wall")),
        (f"mean |e| for t >= {m['window_start_s']:g} s [m]", m["mean_abs_error_m"]),
        ("RMS e [m]", m["rms_error_m"]),
        (f"convergence time (|e| < {m['convergence_tolerance_m']:g} m) [s]", m["convergence_time_s"]),
        ("max |e| after convergence [m]", m["max_abs_error_after_convergence_m"]),
        ("var(u) [V^2]", m["var_u"]),
        ("total variation of u [V/s]", m["u_total_variation_per_s"]),
        ("RMS e_ddot after convergence [m/s^2]", m.get("rms_e_ddot_after_convergence_m_per_s2")),
        ("sensor-to-command latency p99 [s]", m.get("latency_p99_s")),
        ("controller period p99 [s]", m.get("period_p99_s")),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"recorded run ({m['law']}, scenario {m['scenario']}, {m['mode']}):")
    for name, value in rows:
        print(f"  {name:<{width}}  {fmt(value)}")
    print(f"bag: {m['bag']}  ({', '.join(f'{k} {v}' for k, v in m['message_counts'].items())})")
