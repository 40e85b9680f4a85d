"""ehs-ros run: the closed loop over ROS 2 — plant (sim, or modbus: a bench, by default the virtual
bench started here), controller and recorder as separate
processes on a private ROS domain, or (``--composed``, the default in lockstep) as three nodes
in one process whose per-step topics go through an in-process channel
(ehs_ros.nodes.composed) — for one of the paper's scenarios; then the recorded run's
metrics (with a note when the plant's safety supervisor cut the run: valve neutral), the bag's
completeness, the bag and a figure.

Before anything starts: every option and every output path (bag directory, JSON, figure,
logs) is checked, and the loop's place is taken: one loop per namespace per domain
(``--namespace``, default the root ``/``). A lock file per domain and namespace (two
``ehs-ros run`` racing for one: one is refused) and a probe of the graph (a node already in
that namespace: refused; with a random domain, any node) guard it. The nodes run in that
namespace (``-r __ns:=<ns>``, and ``/clock`` remapped into it: each loop its own sim time), so
loops in different namespaces share a domain without cross-talk. The nodes run in their own
process group (a terminal's Ctrl-C reaches this process only). As separate processes, plant
and controller are managed nodes started unconfigured and driven through their lifecycle
services by a small manager process (ehs_ros.nodes.lifecycle_client): configure the
controller, then the plant, activate the controller, then the plant. They are stopped in the
order that loses nothing: the plant (deactivated: valve neutral; then its process ends with
its final status), then the controller likewise, then the recorder, which drains (it has the
final status of both) before it closes the bag. The exit code is non-zero when a lockstep bag
is incomplete; a realtime one gets a loud warning.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from collections.abc import Callable
from typing import Any

from ..config import ConfigError
from ..domain_lock import RTPS_MAX_UNAMBIGUOUS_DOMAIN, DomainLock, bound_domains, process_alive
from .. import preflight, topics
from ..errors import RunError
from ..laws import get_law, law_names
from ..nodes._harness import node_command, node_environment
from ..reproduction import load_scenarios, select_scenario
from ..nodes.parameters import plant_specs
from ..study.scoring import why_no_value
from ..validation import NODE_CONTROL_PERIOD_S, by_name, check_period

NAME = "run"
HELP = "run the closed loop over ROS 2 and record it in a bag"
DESCRIPTION = ("Run the closed loop over ROS 2: plant (simulated or a Modbus bench), controller and recorder on "
               "a private domain (one process in lockstep; separate processes with --no-composed or in "
               "realtime). Prints the recorded run's metrics and writes the bag and a figure.")

MODES = ("lockstep", "realtime")
BACKENDS = ("sim", "modbus")
SOURCES = ("ideal", "model", "differentiator")
STOP_TIMEOUT_S = 15.0
STARTUP_TIMEOUT_S = 60.0
RECORDER_DRAIN_S = 10.0      # the recorder's drain_timeout_s (it stops earlier once drained)
#: Lockstep samples the plant may publish beyond the recorder's watermark (plant parameter
#: ``recorder_window``): below every per-step queue depth of topics.yaml (clock: 100).
RECORDER_WINDOW = 50
PROBE_LISTEN_S = 3.0   # how long the probe listens for other nodes (it stops at the first one)
PROBE_TIMEOUT_S = 120.0   # a probe's whole life (start-up of rclpy included) on a loaded machine
#: A random domain: at most this many probes (domains locked or with DDS ports bound cost
#: none), within DOMAIN_SEARCH_S.
DOMAIN_PROBES = 12
DOMAIN_SEARCH_S = 300.0
CONTROLLER_TOPICS = ("valve_voltage", "diagnostics", "controller_settings")
#: The recorder's subscription queues (depth takes no part in QoS matching): deeper than the
#: contract's (/clock: 100) so a busy moment of the recorder never overwrites a sample.
RECORDER_QUEUE_DEPTH = 2000
#: Realtime mode: the recorder's SCHED_FIFO priority, below the plant's and the controller's
#: (50): it must keep up with a realtime loop on a loaded machine, never preempt the loop.
RECORDER_REALTIME_PRIORITY = 40


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--law", default="optimal_reaching", help=f"control law ({', '.join(law_names())})")
    p.add_argument("--scenario", default="2", help="paper scenario id (msgs_config/scenarios.yaml): 1 or 2")
    p.add_argument("--duration", type=float, default=None, help="run length [s] (default: the scenario's, 20 s)")
    p.add_argument("--mode", default="lockstep", choices=MODES,
                   help="lockstep: deterministic, the plant waits for each command; realtime: wall clock")
    p.add_argument("--rate", type=float, default=1.0 / NODE_CONTROL_PERIOD_S,
                   help=f"control rate [Hz] (tau = 1/rate; default {1.0 / NODE_CONTROL_PERIOD_S:g})")
    p.add_argument("--derivative-source", default=None, choices=SOURCES,
                   help="where e_dot, e_ddot come from (default: ideal; model with --backend modbus)")
    p.add_argument("--backend", default="sim", choices=BACKENDS,
                   help="plant backend: sim, or modbus (a Modbus TCP bench, --mode realtime only; without --bench "
                        "the virtual bench is started on a free loopback port)")
    p.add_argument("--bench", default=None, metavar="HOST:PORT",
                   help="--backend modbus: the bench's address instead of the virtual bench")
    p.add_argument("--arm", action="store_true",
                   help="--bench: arm the plant at start (the virtual bench is always armed at start)")
    p.add_argument("--params-file", type=Path, default=None,
                   help="the law's gains from a controller params YAML (e.g. the output of ehs-ros tune)")
    p.add_argument("--out", type=Path, default=None, help="bag directory (default bags/run-<law>-s<scenario>-<time>)")
    p.add_argument("--json", type=Path, default=None, help="also write the metrics as JSON here")
    p.add_argument("--tolerance", type=float, default=1e-4, help="convergence tolerance on |e| [m]")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID (default: a random one in 1..100 on which no other node is seen)")
    p.add_argument("--namespace", default="/",
                   help="ROS namespace of the loop's nodes and topics (e.g. /rig1; default /): loops in "
                        "different namespaces can share a --domain-id")
    p.add_argument("--no-figure", action="store_true", help="skip the PNG")
    p.add_argument("--timeout", type=float, default=None,
                   help="give up after this many seconds of wall time (default: 10x the duration + 60 s)")
    p.add_argument("--no-check", action="store_true",
                   help="--mode realtime: skip the short machine check (ehs-ros check-realtime) made before the "
                        "nodes start, whose floor the summary and the bag quote")
    p.add_argument("--composed", action=argparse.BooleanOptionalAction, default=None,
                   help="plant, controller and recorder as three nodes in one process, the per-step topics "
                        "in-process (lockstep only; the default in lockstep); --no-composed: separate processes "
                        "(the default in realtime)")
    preflight.add_force_argument(p)        # --json and the figure; the bag directory --out is always new


def _die_with_parent(death_signal: int = signal.SIGTERM) -> None:
    """In the child, before exec: its own process group (a terminal's Ctrl-C reaches ehs-ros
    run only, which stops the nodes in order), and ``death_signal`` if ehs-ros run dies (no
    orphan nodes)."""
    os.setpgid(0, 0)
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, death_signal)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _killed_with_parent() -> None:
    """:func:`_die_with_parent` with SIGKILL: for the lifecycle manager, which holds no state
    (it relays service calls) and, on SIGTERM, would finish the request it is waiting on
    first (up to a minute, a node on the domain all that time)."""
    _die_with_parent(signal.SIGKILL)


class _Node:
    """One node process; its output goes to <bag parent>/<name>.log. ``command``: the whole
    command line instead of ``node_command(name, parameters)``."""

    def __init__(self, name: str, parameters: dict[str, Any], domain_id: int, log_dir: Path,
                 ros_args: list[str] | None = None, command: list[str] | None = None,
                 pass_fds: tuple[int, ...] = ()):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = self.log_path.open("wb")
        self.process = subprocess.Popen(command or node_command(name, parameters, ros_args or ()),
                                        env=node_environment(domain_id),
                                        stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                        preexec_fn=_die_with_parent, pass_fds=pass_fds)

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
        """SIGINT, then SIGTERM, then SIGKILL; waits for the exit; the exit code."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.process.poll() is not None:
                break
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                print(f"ehs-ros run: {self.name} did not stop within {timeout:g} s after "
                      f"{signal.Signals(sig).name}", file=sys.stderr, flush=True)
                continue
        code = self.process.wait()
        self._log.close()
        return code

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class _LifecycleManager:
    """The lifecycle manager process (``python -m ehs_ros.nodes.lifecycle_client``): drives the
    managed plant and controller through their ``change_state`` services on our behalf (this
    process keeps no DDS threads of its own: it forks the nodes). Its log is
    <logs>/lifecycle.log; the reason for a refused transition is in the node's own log."""

    def __init__(self, domain_id: int, log_dir: Path):
        self._log = (log_dir / "lifecycle.log").open("wb")
        self.process = subprocess.Popen([sys.executable, "-m", "ehs_ros.nodes.lifecycle_client"],
                                        env=node_environment(domain_id), stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=self._log,
                                        preexec_fn=_killed_with_parent)
        self._ready = False

    def request(self, line: str, timeout: float, cancelled: Any = lambda: False,
                alive: Any = lambda: True) -> dict[str, Any]:
        """Send one request; its JSON answer, or {"ok": False, "error": ...} when the manager
        or the node (``alive()`` false) ended, ``cancelled()`` or ``timeout`` s passed."""
        import select

        deadline = time.monotonic() + timeout
        stdout, stdin = self.process.stdout, self.process.stdin
        assert stdout is not None and stdin is not None
        try:
            if not self._ready:
                self._ready = self._read(stdout, deadline, cancelled, alive, select) is not None
                if not self._ready:
                    return {"ok": False, "error": "the lifecycle manager did not start"}
            stdin.write((line + "\n").encode())
            stdin.flush()
        except (OSError, ValueError) as exc:            # ValueError: closed already (an earlier request's end)
            return {"ok": False, "error": f"the lifecycle manager ended ({exc})"}
        answer = self._read(stdout, deadline, cancelled, alive, select)
        if answer is None:
            # An answer may still come later: this manager can no longer be trusted to be in step.
            self.close()
            return {"ok": False, "error": f"{line}: no answer"}
        return answer

    def _read(self, stdout: Any, deadline: float, cancelled: Any, alive: Any, select: Any) -> dict[str, Any] | None:
        while time.monotonic() < deadline and not cancelled() and alive() and self.process.poll() is None:
            ready, _, _ = select.select([stdout], [], [], 0.05)
            if ready:
                line = stdout.readline()
                if not line:
                    return None
                try:
                    return json.loads(line)
                except ValueError:
                    continue
        return None

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                if self.process.stdin is not None:
                    self.process.stdin.close()
                self.process.wait(timeout=5.0)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait()
        self._log.close()


def _transition(manager: _LifecycleManager, node: _Node, target: str, label: str, timeout: float,
                cancelled: Any = lambda: False) -> None:
    """Take ``label`` on the managed node ``target``; RunError (with the node's log) if refused."""
    if label == "configure":
        answer = manager.request(f"wait {target} {timeout:g}", timeout + 5.0, cancelled, node.running)
        if not answer.get("ok"):
            if cancelled():
                return
            raise RunError(f"{node.name} did not come up within {timeout:g} s ({answer.get('error')}):\n{node.tail()}")
    answer = manager.request(f"change {target} {label} {timeout:g}", timeout + 5.0, cancelled, node.running)
    if not answer.get("ok") and not cancelled():
        raise RunError(f"{node.name}: {label} refused ({answer.get('error') or 'state ' + str(answer.get('state'))}):"
                       f"\n{node.tail()}")


_PROBE_MARK = "ehs-ros-probe:"
_PROBE = """
import json, sys, time, rclpy
from rclpy.context import Context
ctx = Context()
rclpy.init(context=ctx, domain_id=int(sys.argv[1]))
node = rclpy.create_node("ehs_run_domain_probe", context=ctx)
wanted = sys.argv[3] or None
def others():
    return sorted(ns.rstrip("/") + "/" + n for n, ns in node.get_node_names_and_namespaces()
                  if n != "ehs_run_domain_probe" and (wanted is None or ns == wanted))
deadline = time.monotonic() + float(sys.argv[2])
while time.monotonic() < deadline and not others():
    time.sleep(0.05)
print(sys.argv[4] + json.dumps(others()), flush=True)
node.destroy_node()
rclpy.try_shutdown(context=ctx)
"""


def _probe_answer(stdout: str) -> list[str] | None:
    """The node names in the probe's output: its marked line (the DDS library may log its own
    lines to stdout too); None without one."""
    for line in reversed(stdout.splitlines()):
        if line.startswith(_PROBE_MARK):
            try:
                names = json.loads(line[len(_PROBE_MARK):])
            except ValueError:
                return None
            return [str(n) for n in names] if isinstance(names, list) else None
    return None


def _probe(domain: int, listen_s: float = PROBE_LISTEN_S, namespace: str | None = None,
           timeout_s: float = PROBE_TIMEOUT_S) -> tuple[list[str] | None, str]:
    """The nodes seen on ``domain`` (only those in ``namespace`` if given; a separate process
    probes it, so this process starts its nodes without DDS threads of its own), and "";
    or None and why the probe failed."""
    try:
        probe = subprocess.run([sys.executable, "-c", _PROBE, str(domain), str(listen_s), namespace or "", _PROBE_MARK],
                               env=node_environment(domain), capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None, f"the probe did not finish within {timeout_s:g} s (machine overloaded?)"
    except OSError as exc:
        return None, f"the probe could not start: {exc.strerror or exc}"
    names = _probe_answer(probe.stdout)
    if names is not None:
        return names, ""      # an exit code of a crash in the DDS library's teardown does not matter then
    last = (probe.stderr.strip().splitlines() or probe.stdout.strip().splitlines() or ["no output"])[-1]
    return None, f"the probe failed (exit code {probe.returncode}: {last[:200]})"


def _nodes_on(domain: int, listen_s: float = PROBE_LISTEN_S, namespace: str | None = None) -> list[str] | None:
    """The nodes seen on ``domain`` (see :func:`_probe`); None if the probe failed."""
    return _probe(domain, listen_s, namespace)[0]


def _lock_message(domain: int, namespace: str) -> str:
    """Who holds ``namespace`` of ``domain`` (or the whole domain), for a refused run."""
    holder = DomainLock.holder(domain, namespace)
    if holder == "?":
        holder = DomainLock.holder(domain)
    if holder != "?" and not process_alive(holder):
        return (f"taken by the nodes of process {holder}, which has exited (killed?): they are still "
                "stopping; retry in a few seconds")
    return f"taken by process {holder} (another ehs-ros run in this namespace, or a test holding the whole domain)"


def _take_domain(requested: int | None, namespace: str = "/", probes: int = DOMAIN_PROBES,
                 search_s: float = DOMAIN_SEARCH_S) -> DomainLock:
    """Lock ``namespace`` of a domain: of ``requested`` if no node runs in that namespace
    there, else of a domain of 1..100 on which no node is seen at all. The lock is taken before
    the probe, so two runs never both pass it. Without ``requested`` every domain is a
    candidate, in random order: those locked by another run or test of this machine, or with
    a DDS participant's ports bound, are passed over at once; at most ``probes`` of the others
    are probed, within ``search_s`` s."""
    if requested is not None:
        lock = DomainLock.acquire(requested, namespace)
        if lock is None:
            raise ConfigError(f"--domain-id {requested} --namespace {namespace}: "
                              f"{_lock_message(requested, namespace)}; one loop per namespace per domain")
        nodes, why = _probe(requested, namespace=namespace)
        if nodes:
            lock.release()
            shown = ", ".join(nodes[:5]) + (", ..." if len(nodes) > 5 else "")
            raise ConfigError(f"--domain-id {requested}: {len(nodes)} node(s) already running in namespace "
                              f"{namespace} ({shown}); one loop per namespace per domain (another --namespace "
                              "shares the domain)")
        if nodes is None:
            lock.release()
            raise RunError(f"--domain-id {requested}: cannot probe the domain for other nodes: {why}")
        return lock
    candidates = list(range(1, RTPS_MAX_UNAMBIGUOUS_DOMAIN + 1))
    random.SystemRandom().shuffle(candidates)
    bound = bound_domains() & set(candidates)
    locked: list[int] = []
    busy: list[int] = []
    failures: list[str] = []
    deadline = time.monotonic() + search_s
    for domain in candidates:
        if domain in bound:
            continue
        if len(busy) + len(failures) >= probes or time.monotonic() > deadline:
            break
        lock = DomainLock.acquire(domain, namespace)
        if lock is None:
            locked.append(domain)
            continue
        nodes, why = _probe(domain, timeout_s=max(10.0, min(PROBE_TIMEOUT_S, deadline - time.monotonic())))
        if nodes == []:
            return lock
        lock.release()
        if nodes is None:
            failures.append(f"{domain}: {why}")
        else:
            busy.append(domain)
    probed = len(busy) + len(failures)
    detail = (f"{len(bound)} with DDS participants of this machine, {len(locked)} locked by other runs or tests "
              f"({DomainLock.directory()}), {probed} probed: {len(busy)} showing nodes, {len(failures)} probe(s) failed"
              + (f" (last: {failures[-1]})" if failures else ""))
    raise RunError(f"no free ROS domain in 1..{RTPS_MAX_UNAMBIGUOUS_DOMAIN}: {detail}; give one with --domain-id "
                   "(loops in different --namespace values share a domain), or retry when fewer runs are active")


def _check(args: argparse.Namespace) -> None:
    get_law(args.law)
    args.namespace = topics.check_namespace(args.namespace, "--namespace")
    # The plant's and the controller's own checks (one check, in one place), named as typed here:
    # a rate they would refuse at start is refused before any work (no empty bag left behind).
    check_period(rate_hz=args.rate, rate_name="--rate")
    if args.tolerance <= 0 or not math.isfinite(args.tolerance):
        raise ConfigError(f"--tolerance={args.tolerance!r} m: must be > 0")
    if args.domain_id is not None and not 0 <= args.domain_id <= 101:
        raise ConfigError(f"--domain-id={args.domain_id!r}: must be in 0..101")
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ConfigError(f"--timeout={args.timeout!r} s: must be a finite number of seconds > 0")
    if args.duration is not None:       # the plant's duration_s, but > 0 (0 is its "forever")
        replace(by_name(plant_specs())["duration_s"], min_open=True).check(args.duration, "--duration")
    _check_backend(args)
    if args.composed is None:
        args.composed = args.mode == "lockstep"
    if args.composed and args.mode != "lockstep":
        raise ConfigError("--composed runs lockstep only; realtime runs the nodes as separate processes "
                          "(drop --composed)")


def _check_backend(args: argparse.Namespace) -> None:
    """--backend, --bench, --arm and the derivative source they allow (sets its default)."""
    from ..backends import backend_class, check_derivative_source

    modbus = args.backend == "modbus"
    if args.derivative_source is None:
        args.derivative_source = "model" if modbus else "ideal"
    if not modbus:
        if args.bench is not None or args.arm:
            raise ConfigError(f"--{'bench' if args.bench is not None else 'arm'} is for --backend modbus")
        return
    if args.mode != "realtime":
        raise ConfigError("--backend modbus runs in real time only: add --mode realtime")
    check_derivative_source(args.derivative_source, backend_class("modbus").provides_net_force, "modbus")
    if args.bench is not None:
        host, _, port = args.bench.rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ConfigError(f"--bench={args.bench!r}: expected HOST:PORT with a port 1..65535")
    elif args.arm:
        raise ConfigError("--arm is for --bench (the virtual bench is armed at start anyway)")


def _modbus_plant(args: argparse.Namespace, log_dir: Path) -> tuple[dict[str, Any], Any]:
    """The plant parameters for --backend modbus, and the virtual bench process (or None)."""
    # The pressure limits [Pr, Ps] allow for the transducers' accuracy (the register map's).
    params: dict[str, Any] = {"backend": "modbus"}
    if args.bench is not None:
        host, _, port = args.bench.rpartition(":")
        params.update({"backend.host": host, "backend.port": int(port), "auto_arm": bool(args.arm)})
        return params, None
    from ..virtual_bench import spawn

    from ..nodes.parameters import DEFAULT_REALTIME_PRIORITY

    # At the loop's priority: the bench has to wake up to answer each poll in time.
    with open(log_dir / "virtual_bench.log", "w") as log:
        process, ready = spawn(["--realtime-priority", str(DEFAULT_REALTIME_PRIORITY)], stderr=log,
                               preexec_fn=_die_with_parent)
    # The virtual bench shares this host: a host stall (tens of ms on a busy machine) is not a
    # bench failure, so the reply time-out and staleness limit are wider than a bench's.
    params.update({"backend.host": ready["host"], "backend.port": int(ready["port"]), "auto_arm": True,
                   "backend.timeout_s": 0.5, "backend.stale_after_s": 0.1})
    print(f"ehs-ros run: virtual bench on {ready['host']}:{ready['port']} (faults: JSON lines to port "
          f"{ready['control_port']}; {ready.get('scheduling', 'normal scheduling')})", flush=True)
    return params, process


def _machine_check(rate_hz: float, log_dir: Path) -> dict[str, Any] | None:
    """``ehs-ros check-realtime`` at the run's rate for RUN_CHECK_S, in a process of its own
    (it sets up its process as a node's); its lines printed (a warning naming the floor when the
    rate is beyond it), its result returned for the plant's settings and the summary, or None
    (one line) if it could not be made: the run goes on without a floor."""
    from ..realtime_check import RUN_CHECK_S, from_dict

    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / "check-realtime.json"
    command = [sys.executable, "-m", "ehs_ros.cli", "check-realtime", "--rate", repr(float(rate_hz)),
               "--duration", repr(RUN_CHECK_S), "--json", str(path)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=60.0 + 2 * RUN_CHECK_S)
        result = from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError, subprocess.TimeoutExpired) as exc:
        print(f"ehs-ros run: machine check not made ({type(exc).__name__}: {exc}); running without a floor",
              file=sys.stderr, flush=True)
        return None
    (log_dir / "check-realtime.log").write_text(done.stdout + done.stderr)
    print(f"ehs-ros run: {result.summary_line()}", flush=True)
    if result.warning:
        print(f"ehs-ros run: {result.warning}", file=sys.stderr, flush=True)
    return result.as_dict()


def _check_outputs(bag_dir: Path, json_path: Path | None, figure: Path | None, log_dir: Path,
                   force: bool = False) -> None:
    """Every path the run will write, before anything starts (one line per problem; the bag's
    parent directory and the JSON's are created and write-probed by ehs_ros.preflight)."""
    if bag_dir.exists() or bag_dir.is_symlink():
        raise ConfigError(f"--out {bag_dir}: already exists; give a new directory (a bag is never replaced, "
                          "not even with --force)")
    if json_path is not None:
        resolved = json_path.resolve()
        if resolved in (bag_dir, log_dir) or bag_dir in resolved.parents or log_dir in resolved.parents:
            raise ConfigError(f"--json {json_path}: inside the bag directory {bag_dir}; give a path outside it")
    preflight.output_dir(bag_dir.parent, "--out")
    if log_dir.exists() and not log_dir.is_dir():
        raise ConfigError(f"--out {bag_dir}: the log directory {log_dir} exists and is not a directory")
    if json_path is not None:
        preflight.output_file(json_path, "--json", force=force)
    if figure is not None:
        preflight.output_file(figure, "--out (figure)", force=force)


def run(args: argparse.Namespace) -> int:
    _check(args)
    scenario = select_scenario(args.scenario, load_scenarios())
    duration = scenario.check_duration(args.duration if args.duration is not None else scenario.duration_s)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    bag_dir = (args.out or Path("bags") / f"run-{args.law}-s{scenario.id}-{stamp}").resolve()
    log_dir = bag_dir.parent / f"{bag_dir.name}.logs"
    figure = None if args.no_figure else bag_dir.parent / f"{bag_dir.name}.png"
    _check_outputs(bag_dir, args.json, figure, log_dir, args.force)
    from ..loop.completeness import PER_STEP_KEYS
    preflight.check_disk_space(bag_dir.parent, args.rate, duration, len(PER_STEP_KEYS),
                               f"--duration={duration:g} s at --rate={args.rate:g} Hz")
    timeout = args.timeout if args.timeout is not None else 10.0 * duration + 60.0
    args.machine_check = None
    if args.mode == "realtime" and not args.no_check:
        args.machine_check = _machine_check(args.rate, log_dir)
    lock = _take_domain(args.domain_id, args.namespace)
    try:
        return _run_on(lock.domain, args, scenario, duration, bag_dir, log_dir, figure, timeout, lock.fds())
    finally:
        lock.release()


def _run_on(domain: int, args: argparse.Namespace, scenario: Any, duration: float, bag_dir: Path,
            log_dir: Path, figure: Path | None, timeout: float, lock_fds: tuple[int, ...] = ()) -> int:
    """The run on ``domain``; the nodes inherit ``lock_fds`` (the domain lock's): a node that
    outlives this process (killed) keeps the loop's namespace locked until it ends."""
    log_dir.mkdir(parents=True, exist_ok=True)
    ref = scenario.reference
    common = {"mode": args.mode, "rate_hz": float(args.rate)}
    controller_params = {
        **common, "law": args.law, "derivative_source": args.derivative_source,
        "reference.amplitude_m": ref.amplitude_m, "reference.frequency_rad_per_s": ref.frequency_rad_per_s,
        "reference.offset_m": ref.offset_m, "activation_delay_s": scenario.activation_delay_s,
    }
    if args.params_file is not None:
        from ..laws import gains_from_params_file
        file_gains = gains_from_params_file(args.params_file)[1]
        if args.law not in file_gains:
            raise ConfigError(f"--params-file {args.params_file}: holds no gains of {args.law}")
        controller_params.update({f"{args.law}.{k}": float(v) for k, v in file_gains[args.law].items()})
    # recorder_window: the lockstep plant paces on the recorder's watermark
    # (docs/loop_protocol.md); a plant without the parameter ignores it.
    # wait_for_recorder: a realtime plant takes no sample before the recorder is ready and matched
    # (ehs_ros.loop.recorder_gate): a realtime sample cannot be re-sent, one before would be lost.
    plant_params = {**common, "duration_s": float(duration), "wait_for_subscribers": 2, "exit_when_done": True,
                    "recorder_window": RECORDER_WINDOW, "wait_for_recorder": args.mode == "realtime"}
    check = getattr(args, "machine_check", None)
    if check is not None:             # the floor this run is measured on, in its plant settings (the bag)
        from ..nodes.parameters import stale_timeout_default_s
        from ..realtime_check import from_dict, stale_timeout_for

        plant_params["machine_check"] = json.dumps(check, sort_keys=True, separators=(",", ":"))
        stale, why = stale_timeout_for(from_dict(check), stale_timeout_default_s(1.0 / float(args.rate)))
        if why is not None:           # sized to this machine's stalls (the plant's settings record it)
            plant_params["stale_timeout_s"] = stale
            print(f"ehs-ros run: {why}", flush=True)
    recorder_params = {"output_dir": str(bag_dir), "drain_timeout_s": RECORDER_DRAIN_S,
                       "queue_depth": RECORDER_QUEUE_DEPTH,
                       "realtime_priority": RECORDER_REALTIME_PRIORITY if args.mode == "realtime" else 0}
    bench = None
    if args.backend == "modbus":
        modbus_params, bench = _modbus_plant(args, log_dir)
        plant_params.update(modbus_params)
    print(f"ehs-ros run: law {args.law}, scenario {scenario.id}, {duration:g} s, {args.mode} at {args.rate:g} Hz, "
          f"backend {args.backend}, {'composed (one process)' if args.composed else 'separate processes'}, "
          f"ROS_DOMAIN_ID={domain}, namespace {args.namespace}, bag {bag_dir}", flush=True)
    ros_args = topics.loop_ros_arguments(args.namespace)

    nodes: dict[str, _Node] = {}
    targets = {name: topics.resolve_name(name, args.namespace) for name in ("plant", "controller")}
    interrupted = False
    timed_out = False
    failed = None

    def on_signal(signum: int, _frame: Any) -> None:
        nonlocal interrupted
        interrupted = True

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    start = time.monotonic()
    wall = 0.0
    manager = None if args.composed else _LifecycleManager(domain, log_dir)
    try:
        if args.composed:
            nodes["composed"] = _composed_process(plant_params, controller_params, recorder_params, domain, log_dir,
                                                  ros_args, lock_fds)
        # Start in order, each once it is up: the recorder first, so that it matches every
        # publisher as it appears; the controller and the plant are managed nodes started
        # unconfigured (autostart:=false) and configured one after the other (the recorder
        # matches the controller's topics before the plant exists), then activated: the
        # controller first, then the plant, which waits for the recorder's `ready` before sample 0.
        cancelled = lambda: interrupted  # noqa: E731
        separate = () if args.composed else (("recorder", recorder_params),
                                             ("controller", {**controller_params, "autostart": False}),
                                             ("plant", {**plant_params, "autostart": False}))
        for name, params in separate:
            node = _Node(name, params, domain, log_dir, ros_args, pass_fds=lock_fds)
            nodes[name] = node
            if name == "recorder":
                if not node.wait_for_log("recording", STARTUP_TIMEOUT_S, cancelled):
                    if interrupted:
                        break
                    raise RunError(f"{name} did not start within {STARTUP_TIMEOUT_S:g} s:\n{node.tail()}")
                continue
            assert manager is not None                  # separate processes: the manager drives them
            _transition(manager, node, targets[name], "configure", STARTUP_TIMEOUT_S, cancelled)
            if interrupted:
                break
            if name == "controller" and not _recorder_matched(nodes["recorder"], CONTROLLER_TOPICS,
                                                              args.namespace, cancelled):
                if interrupted:
                    break
                raise RunError(f"the recorder did not match the controller's topics within "
                                  f"{STARTUP_TIMEOUT_S:g} s:\n{nodes['recorder'].tail()}")
        for name in () if args.composed else ("controller", "plant"):
            if interrupted:
                break
            assert manager is not None
            _transition(manager, nodes[name], targets[name], "activate", STARTUP_TIMEOUT_S, cancelled)
        plant = nodes.get("plant") or nodes.get("composed")
        while not interrupted and plant is not None and plant.running():
            for node in nodes.values():
                if node is not plant and not node.running():
                    failed = node
            if failed is not None:
                break
            if time.monotonic() - start > timeout:
                timed_out = True
                break
            time.sleep(0.05)
        wall = time.monotonic() - start
    finally:
        codes = _stop_in_order(nodes, manager, targets)
        if manager is not None:
            manager.close()
        if bench is not None:             # after the plant: it left the valve neutral and disabled
            bench.terminate()
            try:
                bench.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                bench.kill()
                bench.wait()
        for s, handler in previous.items():
            signal.signal(s, handler)
    if interrupted:
        print(f"ehs-ros run: interrupted after {wall:.1f} s; nodes stopped (plant, controller, then the recorder "
              f"after draining), bag finalized in {bag_dir}", file=sys.stderr)
    problems = [f"{name} exited with {code}" for name, code in codes.items() if code not in (0, -2, 130)]
    if failed is not None:
        problems.insert(0, f"{failed.name} stopped during the run")
    if problems:
        for node in nodes.values():
            print(f"--- {node.name} log ({node.log_path}):\n{node.tail()}", file=sys.stderr)
        raise RunError("; ".join(problems))

    compiled = nodes_compile_seconds({name: node.log_path for name, node in nodes.items()})
    if compiled:
        print("the nodes compiled the kernels (first run only; the start-up time includes it): "
              + ", ".join(f"{name} {seconds:.1f} s" for name, seconds in compiled.items()))
    return _interruptible_read_back(bag_dir, lambda: _read_back(args, scenario, bag_dir, figure, wall, interrupted,
                                                                timed_out, timeout))


def nodes_compile_seconds(logs: dict[str, Path]) -> dict[str, float]:
    """{node process: seconds} of the kernels' compile its log reports (COMPILED_LOG), for the
    processes that compiled; a log that cannot be read counts as none."""
    from ..nodes._managed import COMPILED_LOG

    found: dict[str, float] = {}
    pattern = re.compile(re.escape(COMPILED_LOG) + r" ([0-9.]+) s")
    for name, path in logs.items():
        try:
            seconds = [float(s) for s in pattern.findall(path.read_text(errors="replace"))]
        except OSError:
            continue
        if seconds:
            found[name] = sum(seconds)
    return found


def _interruptible_read_back(bag_dir: Path, read_back: Callable[[], int]) -> int:
    """Run the read-back of a finished run. The nodes have stopped and the bag is finalized by
    then, so a Ctrl-C here ends the command (exit 130) with the bag named, not with a bare
    "interrupted"."""
    try:
        return read_back()
    except KeyboardInterrupt:
        print(f"ehs-ros run: interrupted while reading the bag back (the nodes had stopped): the bag is finalized "
              f"in {bag_dir}; `ehs-ros compare {bag_dir}` reads it", file=sys.stderr)
        return 130


def _read_back(args: argparse.Namespace, scenario: Any, bag_dir: Path, figure: Path | None, wall: float,
               interrupted: bool, timed_out: bool, timeout: float | None) -> int:
    """Read the bag back: metrics, completeness, figure, JSON; the exit code of the run."""
    from ..runs import RunReadError, read_run, run_figure, safety_cut_note

    recorded = read_run(bag_dir, namespace=args.namespace)
    complete = recorded.complete
    cut = recorded.valve_neutral_events()
    summary = recorded.completeness_summary()
    try:
        metrics = recorded.metrics(window_start_s=scenario.metrics_window_start_s, tolerance_m=args.tolerance)
    except RunReadError as exc:
        metrics = {"error": str(exc)}
    metrics.update({"law": args.law, "scenario": scenario.id, "mode": args.mode, "wall_time_s": wall,
                    "bag": str(bag_dir), "message_counts": recorded.message_counts,
                    "complete": complete, "completeness": recorded.completeness,
                    "interrupted": interrupted, "timed_out": timed_out, "cut_by_safety_supervisor": cut,
                    "missed_ticks": recorded.missed_ticks})
    if "error" not in metrics:
        _print_metrics(metrics)
    else:
        print(f"ehs-ros run: no metrics: {metrics['error']}", file=sys.stderr)
    if cut:
        print(f"  note: {safety_cut_note(cut)}")
    missed = recorded.missed_ticks_line()
    if missed is not None:
        print(f"  note: {missed}")
    policy = recorded.stale_policy_line() if args.mode == "realtime" else None
    if policy is not None:
        print(f"  {policy}")
    check = getattr(args, "machine_check", None)
    if check is not None:
        from ..realtime_check import from_dict

        print(f"  {from_dict(check).summary_line()}")
    metrics["machine_check"] = check
    _print_completeness(recorded.completeness, summary, args.mode)
    if figure is not None and "error" not in metrics:
        png = run_figure(recorded, figure,
                         f"{args.law}, scenario {scenario.id}, {args.mode} at {args.rate:g} Hz (recorded over ROS 2)")
        print(f"figure: {png}")
    status = 0
    if args.json:
        status = _write_json(args.json, metrics)
    if timed_out:
        print(f"ehs-ros run: error: no end after {timeout:g} s (--timeout); nodes stopped in order, bag kept",
              file=sys.stderr)
        return 1
    intruders = _intruders(recorded)
    if intruders:
        print(f"ehs-ros run: error: another node on this loop's topics ({intruders}): one plant and one "
              "controller per loop; this run is not a run of its law alone", file=sys.stderr)
        return 1
    if args.mode == "lockstep" and complete is not True:
        print("ehs-ros run: error: the lockstep bag is not complete (see above)", file=sys.stderr)
        return 1
    if interrupted:
        return 130
    return status


def _intruders(recorded: Any) -> str:
    """Who else published on the run's topics: the plant's second_publisher events (a second
    publisher on its command topic) and the recorder's mixed_publishers (more than one at once
    on a per-step topic); '' if nobody."""
    seen: list[str] = []
    named = [e["value"] for e in recorded.safety_events
             if e.get("event") == "second_publisher" and isinstance(e.get("value"), list)]
    if named:   # the graph may know an endpoint a moment before its node's name: the best-named one
        best = max(named, key=lambda names: sum(not str(n).startswith("(") for n in names))
        seen.append(f"valve commands: {', '.join(map(str, best))}")
    mixed = (recorded.completeness or {}).get("mixed_publishers") or {}
    seen += [f"{name}: {', '.join(nodes)}" for name, nodes in sorted(mixed.items())]
    return "; ".join(seen)


def _recorder_matched(recorder: _Node, keys: tuple[str, ...], namespace: str, cancelled: Any) -> bool:
    """Wait until the recorder has registered these topics (matched their publishers): a
    plant started before would run with a bag missing the controller's first samples."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    for key in keys:
        if not recorder.wait_for_log(f"registered {topics.topic_name(key, namespace)} ", deadline - time.monotonic(),
                                     cancelled):
            return False
    return True


def _composed_process(plant: dict[str, Any], controller: dict[str, Any], recorder: dict[str, Any], domain: int,
                      log_dir: Path, ros_args: list[str], lock_fds: tuple[int, ...] = ()) -> _Node:
    """The composed loop (ehs_ros.nodes.composed): one process, each node's parameters in its
    section of a params file. The recorder is in-process and writes each sample as it is
    published: no recorder pacing (recorder_window 0)."""
    import yaml

    sections = {"/**/plant": {**plant, "recorder_window": 0},
                "/**/controller": controller,
                "/**/recorder": {k: v for k, v in recorder.items() if k in ("output_dir", "drain_timeout_s")}}
    path = log_dir / "composed.params.yaml"
    path.write_text(yaml.safe_dump({name: {"ros__parameters": values} for name, values in sections.items()},
                                   sort_keys=False))
    command = [sys.executable, "-m", "ehs_ros.nodes.composed", "--ros-args", "--params-file", str(path), *ros_args]
    return _Node("composed", {}, domain, log_dir, command=command, pass_fds=lock_fds)


def _stop_in_order(nodes: dict[str, _Node], manager: _LifecycleManager | None = None,
                   targets: dict[str, str] | None = None) -> dict[str, int]:
    """Plant first (deactivated: valve neutral, no new sample; then its process ends with its
    final status), then the controller likewise (it has answered what it got), then the
    recorder, which drains before it closes the bag. A node that is not active (or does not
    answer within STOP_TIMEOUT_S) is stopped by its signal alone: it goes neutral at exit. The
    composed process does the same inside on SIGINT."""
    codes = {}
    if "composed" in nodes:
        codes["composed"] = nodes["composed"].stop(timeout=RECORDER_DRAIN_S + STOP_TIMEOUT_S)
    for name in ("plant", "controller"):
        if name not in nodes:
            continue
        node = nodes[name]
        if manager is not None and targets is not None and node.running():
            state = manager.request(f"state {targets[name]} {STOP_TIMEOUT_S:g}", STOP_TIMEOUT_S + 5.0,
                                    alive=node.running)
            if state.get("state") == "active":
                answer = manager.request(f"change {targets[name]} deactivate {STOP_TIMEOUT_S:g}",
                                         STOP_TIMEOUT_S + 5.0, alive=node.running)
                if not answer.get("ok") and node.running():
                    print(f"ehs-ros run: {name}: deactivate failed ({answer.get('error') or answer.get('state')}); "
                          "stopping it by signal", file=sys.stderr, flush=True)
        codes[name] = node.stop()
    if "recorder" in nodes:
        codes["recorder"] = nodes["recorder"].stop(timeout=RECORDER_DRAIN_S + STOP_TIMEOUT_S)
    return codes


def _write_json(path: Path, metrics: dict[str, Any]) -> int:
    """Write the run's JSON; if that fails, print it (a completed run's numbers are never lost)."""
    text = json.dumps(metrics, indent=2, sort_keys=True)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    except OSError as exc:
        print(f"ehs-ros run: error: cannot write --json {path}: {exc.strerror or exc}; the JSON follows on stdout",
              file=sys.stderr)
        print(text)
        return 1
    print(f"json: {path}")
    return 0


def _print_completeness(record: dict[str, Any] | None, summary: str, mode: str) -> None:
    print(f"bag completeness: {summary}")
    if record is None or record.get("complete"):
        return
    loud = "ERROR" if mode == "lockstep" else "WARNING"
    for name, entry in sorted((record.get("topics") or {}).items()):
        if entry.get("missing"):             # per-step topics; other deficits are warnings
            ranges = entry.get("missing_ranges") or []
            shown = ", ".join(f"[{a * 1e-9:.6f}, {b * 1e-9:.6f}] s" for a, b in ranges[:5])
            print(f"  {loud}: {name}: published {entry.get('published')}, written {entry.get('written')}, "
                  f"{entry.get('missing', 0)} missing{': ' + shown if shown else ''}"
                  f"{' (approximate)' if not entry.get('exact', True) else ''}", file=sys.stderr)
    for problem in record.get("problems") or []:
        if "missing" not in problem:         # the ones not shown per topic above
            print(f"  {loud}: {problem}", file=sys.stderr)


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
    for why in why_no_value(m, str(m["law"])):
        print(f"  — : {why}")
    if m.get("latency_p99_s") is None and m.get("mode") == "lockstep":
        print("  — : no latency in lockstep: the stamps are simulated time")
    print(f"bag: {m['bag']}  ({', '.join(f'{k} {v}' for k, v in m['message_counts'].items())})")
