#!/usr/bin/env python3
"""Closed loop over Modbus TCP on loopback: period jitter and missed samples at 500 Hz.

Starts ``ehs-ros virtual-bench --port 0`` in its own process (the bench; with ``--priority`` it
runs at that SCHED_FIFO priority too, ``--server-priority`` to differ), connects the modbus
backend to it (its polling thread reads the signals and writes the valve at ``--rate``) and
runs the core Controller (derivative source ``model``) in this process on the project's
absolute-deadline thread (ehs_ros.nodes._realtime.PeriodicThread) at the same rate for
``--duration`` seconds. No DDS: this measures the fieldbus path alone. It reports

- control loop period jitter: |t_k+1 - t_k - tau| of the control ticks (p50 / p99 / max) [us];
- reading period jitter: the same for the polling thread's device readings [us];
- read round trip: one Modbus read request and its reply (p50 / p99 / max) [us];
- missed samples, each also as a fraction of the expected count:
  *missed samples*: control ticks without a reading of their own, i.e. *late samples* (the
  backend's ``late_samples``: the reading taken for the tick was not in by ``late_wait_s``
  after it) plus the loop's overruns (deadlines it skipped);
  *missed readings*: phase-locked, ticks for which no reading was taken plus readings taken
  that no tick was served (the loop never got them); free running, readings missing from the
  poll grid (a gap of n periods = n - 1 missed; also reported phase-locked as *grid gaps*);
  *ticks without a new reading* (served the same reading as the tick before); stale (NaN)
  samples; connection losses;
- why each late sample was late (``causes``; from the backend's per-reading log, see
  :func:`classify_late`): the whole process stalled (the loop thread woke late as well), the
  read started late (behind a valve write, or the polling thread woke late), the reply was
  slow, the read for the tick was skipped, or the reading came in time but the loop missed it;
- the reading's age at the tick (tick time minus the reading's time) [us];
- CPU used by this process and by the bench server [% of one CPU], and the server's own timing
  (service time per request, event-loop lag, GC pauses: its control port's ``status``);
- the tracking error after the first 2 s, as a sanity check that the loop was closed;
- the missed samples split by where they came from: the loop thread itself not running in time
  (its overruns, and late samples with it stalled on the tick or a neighbour: the machine) and
  the fieldbus path (late samples with the loop thread on time).

By default the backend is phase-locked to the loop (``backend.sync``: each read starts
``poll_lead_s`` before a tick, three quarters of a period by default); ``--free`` lets the
polling thread run on its own grid as before, for comparison. ``--option KEY=VALUE`` passes a
backend option (e.g. ``poll_lead_s=0.001``).

``--floor``: what the machine itself allows, beside the result. First a bare PeriodicThread at
the same rate and priority that does nothing, in a child process, without and with the CPU
wake-up latency request (:func:`ehs_ros.nodes._realtime.hold_cpu_wakeup_latency`), then with
it and the loop's backup thread on the other CPU: how late its ticks start (p99 / max) and the
share of periods started more than 0.5 ms / 1 ms late (what the backup thread buys on a bare
loop: the ticks a CPU held by a task in the kernel delayed). Then, right before each Modbus
run, the *echo floor* (:func:`echo_floor_child`): the same pipeline (loop thread, polling
thread, a server process, loopback TCP, the same lead and wait) with an 8-byte echo in place of
Modbus, the model and the controller, without backup threads; its missed share is the
machine's for this pipeline at that moment (VM freezes come in bursts, so a run and its floor
can differ).

Target (issue 8): p99 period jitter <= 1 ms and <= 0.1 % missed samples on a quiet machine.
The machine's load average is printed beside the numbers (a shared 2-core VM).

    PYTHONPATH=. .venv/bin/python bench/bench_modbus.py --priority 50 --repeat 3 --duration 20 --floor
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_ros.backends import BackendConfig, create_backend  # noqa: E402
from ehs_ros.backends.modbus import LATE_WAIT_FRACTION, POLL_LEAD_FRACTION  # noqa: E402
from ehs_ros.control import Controller, ControllerSettings, Reference  # noqa: E402
from ehs_ros.model import N_MEASUREMENTS, PlantParameters  # noqa: E402
from ehs_ros.nodes._realtime import (  # noqa: E402
    BACKUP_AFTER_NS, PeriodicThread, hold_cpu_wakeup_latency, prepare_loop_process, set_realtime_priority)
from ehs_ros.virtual_bench import spawn  # noqa: E402
from ehs_ros.validation import check_period  # noqa: E402

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
#: A late tick counts as a stall of the whole process when the loop thread woke this late on it
#: or on one of its neighbours [ns].
STALL_NS = 300_000
#: A read counts as started late when it began this long after its scheduled start [ns].
LATE_START_NS = 200_000


def _jitter_us(times_ns: np.ndarray, tau_ns: int) -> dict[str, float]:
    d = np.abs(np.diff(times_ns) - tau_ns) * 1e-3
    return {"p50": float(np.percentile(d, 50)), "p99": float(np.percentile(d, 99)), "max": float(d.max())}


def _server_timing(ready: dict[str, Any]) -> dict[str, Any]:
    """The virtual bench's own timing report (its control port's ``status``: ``server``)."""
    import socket

    try:
        with socket.create_connection((ready["host"], ready["control_port"]), timeout=10) as sock:
            sock.sendall(b'{"status": true}\n')
            return json.loads(sock.makefile().readline()).get("server", {})
    except (OSError, ValueError) as exc:
        return {"error": str(exc)}


def _server_log(ready: dict[str, Any]) -> np.ndarray:
    """The virtual bench's per-request log (its control port's ``timing_log``): rows (request
    handed to the server, reply written [CLOCK_MONOTONIC ns], function code); empty if none."""
    import socket

    try:
        with socket.create_connection((ready["host"], ready["control_port"]), timeout=10) as sock:
            sock.sendall(b'{"timing_log": true}\n')
            rows = json.loads(sock.makefile().readline()).get("log", [])
    except (OSError, ValueError):
        rows = []
    return np.array(rows, dtype=np.int64).reshape(-1, 3)


def _server_text(server: dict[str, Any]) -> str:
    service = server.get("service_us")
    if not service:
        return f"server timing: {server.get('error', 'none')}"
    return (f"server service p50/p99/max {service['p50']:.0f}/{service['p99']:.0f}/{service['max']:.0f} us "
            f"({service['over_1ms']} > 1 ms), server loop > 2 ms late {server['loop_lags_over_2ms']} times "
            f"(max {server['loop_lag_max_ms']:.1f} ms), server GC pause max {server['gc_pause_max_ms']:.2f} ms")


def _cpu_s(pid: int | str = "self") -> float:
    """User + system CPU time of a process so far [s] (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def _steal_s() -> list[float]:
    """Each CPU's steal time so far [s] (/proc/stat: the host ran something else on its vCPU)."""
    rows = [line.split() for line in Path("/proc/stat").read_text().splitlines() if line.startswith("cpu")]
    return [int(r[8]) / CLOCK_TICKS if len(r) > 8 else 0.0 for r in rows if r[0] != "cpu"]


CAUSES = ("loop_stalled", "read_skipped", "after_late_read", "behind_write", "poll_late_loop_busy",
          "poll_late_command_busy", "poll_late", "slow_reply", "taken_by_late_tick", "loop_missed_it")
#: Where a slow reply's time went (with the server's per-request log): the server took the
#: request late (it woke late: its CPU taken, or its event loop busy), served it slowly, or the
#: client took the reply late (the polling thread woke late for it).
SLOW_REPLY_PARTS = ("server_woke_late", "server_slow", "client_woke_late")
READ_FUNCTIONS = (3, 4, 23)


def classify_late(grid: np.ndarray, wake_ns: np.ndarray, end_ns: np.ndarray, late: np.ndarray,
                  poll_log: np.ndarray, write_log: np.ndarray, first_ns: int, tau_ns: int,
                  late_wait_ns: int, served_cycle: np.ndarray | None = None,
                  gc_log: np.ndarray | None = None, shared_connection: bool = True,
                  server_log: np.ndarray | None = None, command_log: np.ndarray | None = None) -> dict[str, Any]:
    """Why each control tick that got no reading of its own (``late``: the backend counted a
    late sample in its sample() call) did not.

    ``grid``: each tick's index on the tick grid (deadline = first_ns + grid*tau_ns);
    ``wake_ns`` / ``end_ns``: when the loop thread started / ended it; ``poll_log`` rows (seq,
    cycle, scheduled start, polling thread woke, sent, reply) and ``write_log`` rows (sent,
    reply) as the modbus backend records them. One cause per late tick, the first that applies:

    - ``loop_stalled``: the loop thread itself ran the tick a period or more late (the
      process, or the machine, stopped; the deadlines it skipped are its overruns);
    - ``read_skipped``: no read was taken for the tick, none was in flight at the tick
      (the polling thread did not run);
    - ``slow_reply`` also when no read was taken for the tick because an earlier one was still
      in flight at the tick (its reply came late);
    - ``after_late_read``: the read before was still in flight at this one's scheduled start;
    - ``behind_write``: one connection for reads and writes (``shared_connection``): the read
      started more than LATE_START_NS late — and later than its reply came after the run's
      median round trip (this holds for all the ``poll_late*`` causes; else the reply was the
      larger delay: ``slow_reply``) — because a valve write was in flight between its scheduled
      start and its start;
    - ``poll_late_loop_busy``: it started that late with no request in the way while the loop
      thread was running a tick (the polling thread waited for this process's interpreter lock,
      or for a CPU);
    - ``poll_late_command_busy``: own command connection: it started that late while the
      command thread was writing the valve (``command_log`` rows: the command thread woke,
      reply; the interpreter lock, or both threads' CPU taken);
    - ``poll_late``: it started that late with nothing of this process in the way (the kernel
      ran the polling thread late: both CPUs busy, or the virtual CPU not running);
    - ``slow_reply``: it started in time and the reply came after the tick's wait window
      (the server answered late, or the polling thread ran late after the reply);
    - ``taken_by_late_tick``: the reply came in time, but the tick before ran after it and
      served it (the loop thread was late);
    - ``loop_missed_it``: the reply came in time, yet the tick served an older one.

    Each event also says whether the loop thread itself woke more than STALL_NS late on the
    tick or a neighbour (``loop_stall``: the whole process, or the machine, stopped), and
    with ``served_cycle`` (the tick each tick's reading was taken for) what this tick and the
    one before were served; with ``poll_log``'s 7th column, whether the backup reader took the
    read (``backup_read``). With ``server_log`` (the virtual bench's per-request rows: handed
    to the server, reply written, function code) a ``slow_reply`` says where its time went
    (``slow_reply_part``, one of SLOW_REPLY_PARTS, and ``to_server_us`` / ``service_us`` /
    ``from_server_us``; counted in ``slow_reply_parts``). With ``gc_log`` (rows: start, end [ns]
    of this process's garbage collections) each event says how long collections ran in its window (from the scheduled
    start of the read before the tick to the end of its wait; ``gc_us``), and ``stalls`` lists
    every stretch where the loop thread skipped deadlines (overruns) with the collections in it.
    Returns {"late": n, "causes": {cause: n}, "slow_reply_parts": {part: n}, "with_loop_stall": n,
    "with_gc": n, "events": [...], "stalls": [...]}."""
    deadline = first_ns + grid * tau_ns
    lateness = wake_ns - deadline
    # a late read started late is late because of its start if it started later than its reply
    # came after a usual round trip (else: its reply was slow)
    typical_rtt = int(np.median(poll_log[:, 5] - poll_log[:, 4])) if len(poll_log) else 0
    late_idx = np.nonzero(late)[0]
    by_cycle = {int(row[1]): row for row in poll_log}
    causes = dict.fromkeys(CAUSES, 0)
    parts = dict.fromkeys(SLOW_REPLY_PARTS, 0)
    reads = server_log[np.isin(server_log[:, 2], READ_FUNCTIONS)] if server_log is not None and len(server_log) \
        else None
    if reads is not None:
        reads = reads[np.argsort(reads[:, 0])]

    def slow_reply_part(event: dict[str, Any], sent: int, reply: int) -> None:
        """Where the time of the read sent at ``sent`` and answered at ``reply`` went."""
        if reads is None:
            return
        j = int(np.searchsorted(reads[:, 0], sent))
        if j >= len(reads) or reads[j, 0] > reply or reads[j, 1] > reply:
            return                                      # no server request between the two (not this read's)
        arrived, answered = int(reads[j, 0]), int(reads[j, 1])
        split = {"server_woke_late": arrived - sent, "server_slow": answered - arrived,
                 "client_woke_late": reply - answered}
        part = max(split, key=lambda k: split[k])
        event.update(to_server_us=split["server_woke_late"] * 1e-3, service_us=split["server_slow"] * 1e-3,
                     from_server_us=split["client_woke_late"] * 1e-3, slow_reply_part=part)
        parts[part] += 1

    events = []
    stalls = 0

    def loop_busy(t: int) -> bool:
        j = int(np.searchsorted(wake_ns, t, side="right")) - 1
        return j >= 0 and wake_ns[j] <= t <= end_ns[j]

    def in_flight(log: np.ndarray, a: int, b: int) -> np.ndarray:
        return log[(log[:, 0] < b) & (log[:, 1] > a)] if len(log) else log

    def gc_us(a: int, b: int) -> float:
        """Microseconds of garbage collection between a and b [ns]."""
        if gc_log is None or not len(gc_log):
            return 0.0
        overlap = np.minimum(gc_log[:, 1], b) - np.maximum(gc_log[:, 0], a)
        return float(overlap[overlap > 0].sum() * 1e-3)

    with_gc = 0
    stall_list = []
    for i in np.nonzero(np.diff(grid) > 1)[0]:           # deadlines skipped between tick i and i + 1
        a, b = int(deadline[i]), int(wake_ns[i + 1])
        stall_list.append({"after_tick": int(grid[i]), "deadline_ns": a, "skipped": int(grid[i + 1] - grid[i] - 1),
                           "stall_ms": (b - a) * 1e-6, "gc_us": gc_us(a, b)})

    for i in late_idx:
        g = int(grid[i])
        row = by_cycle.get(g)
        stall = bool(lateness[max(0, i - 1):i + 2].max() > STALL_NS)
        stalls += stall
        event: dict[str, Any] = {"tick": g, "deadline_ns": int(deadline[i]),
                                 "loop_woke_late_us": float(lateness[i] * 1e-3), "loop_stall": stall}
        if gc_log is not None:
            event["gc_us"] = gc_us(int(deadline[i]) - tau_ns, int(deadline[i]) + late_wait_ns)
            with_gc += event["gc_us"] > 0
        if served_cycle is not None:
            event["served"] = int(served_cycle[i])
            if i > 0:
                event.update(previous_tick=int(grid[i - 1]), previous_served=int(served_cycle[i - 1]),
                             previous_ended_us=float((end_ns[i - 1] - deadline[i]) * 1e-3))
        if lateness[i] >= tau_ns:
            cause = "loop_stalled"
        elif row is None:
            pending = poll_log[(poll_log[:, 4] < deadline[i]) & (poll_log[:, 5] > deadline[i])] \
                if len(poll_log) else poll_log
            if len(pending):
                cause = "slow_reply"
                event.update(in_flight_tick=int(pending[0, 1]), rtt_us=float((pending[0, 5] - pending[0, 4]) * 1e-3))
                slow_reply_part(event, int(pending[0, 4]), int(pending[0, 5]))
            else:
                cause = "read_skipped"
        else:
            _, _, scheduled, woke, sent, reply = (int(v) for v in row[:6])
            if len(row) > 6 and row[6]:
                event["backup_read"] = True
            event.update(start_delay_us=(sent - scheduled) * 1e-3, woke_late_us=(woke - scheduled) * 1e-3,
                         rtt_us=(reply - sent) * 1e-3, reply_after_tick_us=(reply - deadline[i]) * 1e-3)
            before = by_cycle.get(g - 1)
            if reply <= deadline[i] + late_wait_ns:
                cause = "taken_by_late_tick" if i > 0 and end_ns[i - 1] > reply else "loop_missed_it"
            elif before is not None and int(before[5]) > scheduled:
                cause = "after_late_read"
            elif sent - scheduled > LATE_START_NS and sent - scheduled > reply - sent - typical_rtt:
                writes = in_flight(write_log, scheduled, sent)
                if len(writes):
                    event["write_rtt_us"] = float((writes[0, 1] - writes[0, 0]) * 1e-3)
                if shared_connection and len(writes):
                    cause = "behind_write"
                elif loop_busy(scheduled) or loop_busy(woke):
                    cause = "poll_late_loop_busy"
                elif len(writes) or (command_log is not None and len(in_flight(command_log, scheduled, sent))):
                    cause = "poll_late_command_busy"
                else:
                    cause = "poll_late"
            else:
                cause = "slow_reply"
                slow_reply_part(event, sent, reply)
        event["cause"] = cause
        causes[cause] += 1
        events.append(event)
    return {"late": int(len(late_idx)), "causes": causes, "slow_reply_parts": parts if reads is not None else None,
            "with_loop_stall": stalls, "with_gc": with_gc,
            "events": events, "stalls": stall_list}


def run(rate_hz: float, duration_s: float, law: str, free: bool = False, map_file: str | None = None,
        server_priority: int = 0, options: dict[str, Any] | None = None, keep_gc: bool = False,
        backup: bool = False) -> dict:
    tau = 1.0 / rate_hz
    period = check_period(tau)
    tau_ns = period.tau_ns
    plant = PlantParameters()
    server_args = ["--map", map_file] if map_file else []
    popen: dict[str, Any] = {}
    if server_priority:
        server_args += ["--realtime-priority", str(server_priority)]
    else:                                          # do not inherit this process's SCHED_FIFO
        popen["preexec_fn"] = lambda: os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    proc, ready = spawn(server_args, **popen)
    port = ready["port"]
    backend = create_backend("modbus", BackendConfig(plant, period, options={
        "port": port, "poll_rate_hz": rate_hz, "connect_timeout_s": 10.0, "backup_reader": backup,
        **({"map_file": map_file} if map_file else {}), **(options or {})}))
    settings = ControllerSettings(law=law, period=period, derivative_source="model",
                                  reference=Reference(0.05, 0.2 * math.pi, 0.0))
    Controller(settings, plant).step(0.0, np.zeros(N_MEASUREMENTS))    # compile the law before the clock runs
    controller = Controller(settings, plant)
    n_ticks = int(duration_s * rate_hz)
    ticks = np.zeros(n_ticks, dtype=np.int64)
    deadlines = np.zeros(n_ticks, dtype=np.int64)
    seqs = np.zeros(n_ticks, dtype=np.int64)
    late_flags = np.zeros(n_ticks, dtype=bool)          # sample() counted a late sample
    ends = np.zeros(n_ticks, dtype=np.int64)            # the tick's command stored
    ages = np.zeros(n_ticks, dtype=np.int64)
    errors = np.full(n_ticks, np.nan)
    out = np.empty(N_MEASUREMENTS)
    state = {"k": 0, "stale": 0}
    done = threading.Event()
    load_before = os.getloadavg()
    try:
        backend.configure()
        backend.activate()
        if not keep_gc:
            prepare_loop_process(backup)           # as the plant node does when its realtime loop starts
        t0 = time.monotonic_ns() + tau_ns
        if not free:
            backend.sync(t0, tau_ns)

        def tick(deadline_ns: int) -> None:
            k = state["k"]
            if k >= n_ticks:
                done.set()
                return
            now = time.monotonic_ns()
            ticks[k] = now
            deadlines[k] = deadline_ns
            before = backend.late_samples
            backend.sample(0, out)
            late_flags[k] = backend.late_samples != before
            latest = backend.served                        # the reading this sample() served
            seqs[k] = latest.seq if latest is not None else 0
            ages[k] = now - latest.t_mono_ns if latest is not None else 0
            if np.isfinite(out[:4]).all():
                backend.apply(0, controller.step((now - t0) * 1e-9, out))
                errors[k] = controller.diag[0]
            else:
                state["stale"] += 1
                backend.neutral()
            ends[k] = time.monotonic_ns()
            state["k"] = k + 1

        gc_log: list[tuple[int, int, int]] = []
        gc_start = [0]

        def on_gc(phase: str, info: dict[str, Any]) -> None:
            if phase == "start":
                gc_start[0] = time.monotonic_ns()
            else:
                gc_log.append((gc_start[0], time.monotonic_ns(), info["generation"]))

        gc.callbacks.append(on_gc)
        cpu0, server_cpu0, wall0 = _cpu_s(), _cpu_s(proc.pid), time.monotonic()
        steal0 = _steal_s()
        thread = PeriodicThread(tau_ns, tick, t0, on_error=lambda exc: done.set(), name="bench-modbus",
                                backup_after_ns=BACKUP_AFTER_NS if backup else 0)
        thread.start()
        tids = {"loop": thread.native_id, "poll": getattr(backend._thread, "native_id", None),
                "command": getattr(backend._writer, "native_id", None), "server_pid": proc.pid}
        done.wait(duration_s * 3 + 30)
        thread.stop()
        thread.join(5)
        wall = time.monotonic() - wall0
        steal_ms = [1e3 * (b - a) for a, b in zip(steal0, _steal_s())]
        gc.callbacks.remove(on_gc)
        cpu_pct = 100.0 * (_cpu_s() - cpu0) / wall
        server_cpu_pct = 100.0 * (_cpu_s(proc.pid) - server_cpu0) / wall
        status = backend.status()
        described = backend.describe()
        server = _server_timing(ready)
        server_log = _server_log(ready)
        log = np.array(backend.reading_log, dtype=np.int64)
        poll_log = np.array(backend.poll_log, dtype=np.int64).reshape(-1, 7)
        write_log = np.array(backend.write_log, dtype=np.int64).reshape(-1, 2)
    finally:
        backend.close()
        proc.terminate()
        proc.wait(10)
    load_after = os.getloadavg()
    k = state["k"]
    ticks, deadlines, seqs, ages, late_flags, ends = (a[:k] for a in (ticks, deadlines, seqs, ages, late_flags, ends))
    reads = log[(log[:, 0] >= ticks[0]) & (log[:, 0] <= ticks[-1])]
    gaps = np.diff(reads[:, 0])
    missed_readings = int(np.sum(np.maximum(np.rint(gaps / tau_ns) - 1, 0)))
    expected = int((ticks[-1] - ticks[0]) / tau_ns)
    no_new = int(np.sum(np.diff(seqs) == 0))
    late = np.abs(errors[int(2.0 * rate_hz):k])
    result: dict[str, Any] = {
        "rate_hz": rate_hz, "duration_s": duration_s, "law": law, "phase_locked": not free, "ticks": k,
        "overruns": thread.overruns, "late_samples": status["late_samples"], "fc23": described["use_fc23"],
        "backup": {"ticks": thread.backup_ticks, "reads": status["backup_reads"],
                   "loop_wakeups": thread.backup_wake.wakeups if thread.backup_wake else 0,
                   "reader_wakeups": backend._backup_wake.wakeups if backend._backup_wake else 0,
                   "loop_after_us": thread.backup_after_ns * 1e-3 if thread.cpus else None,
                   "reader": backup and described["command_connection"] == "own"},
        "server_priority": server_priority, "poll_lead_s": described["poll_lead_s"],
        "late_wait_s": described["late_wait_s"],
        "transactions_per_tick": status["transactions"] / max(k, 1),
        "late_samples_pct": 100.0 * status["late_samples"] / max(k, 1),
        # Every tick of the run's span that did not get a reading of its own: late, or never run.
        "missed_samples": status["late_samples"] + thread.overruns,
        "missed_samples_pct": 100.0 * (status["late_samples"] + thread.overruns) / max(k + thread.overruns, 1),
        "reading_age_us": {"p50": float(np.percentile(ages, 50) * 1e-3), "p99": float(np.percentile(ages, 99) * 1e-3)},
        "loop_jitter_us": _jitter_us(ticks, tau_ns),
        "reading_jitter_us": _jitter_us(reads[:, 0], tau_ns),
        "read_rtt_us": {"p50": float(np.percentile(reads[:, 1], 50) * 1e-3),
                        "p99": float(np.percentile(reads[:, 1], 99) * 1e-3), "max": float(reads[:, 1].max() * 1e-3)},
        "readings": int(len(reads)), "expected_readings": expected,
        "reading_grid_gaps": missed_readings, "reading_grid_gaps_pct": 100.0 * missed_readings / max(expected, 1),
        "missed_readings": missed_readings, "missed_readings_pct": 100.0 * missed_readings / max(expected, 1),
        "ticks_without_new_reading": no_new, "ticks_without_new_reading_pct": 100.0 * no_new / max(k, 1),
        "stale_samples": state["stale"], "connection_losses": status["connection_losses"],
        "mean_abs_error_after_2s_m": float(np.nanmean(late)) if late.size else None,
        "cpu_pct": cpu_pct, "server_cpu_pct": server_cpu_pct, "server": server,
        "gc": {"collections": len(gc_log), "by_generation": [sum(1 for g in gc_log if g[2] == n) for n in range(3)],
               "longest_us": max(((b - a) * 1e-3 for a, b, _ in gc_log), default=0.0),
               "log": [(g, (b - a) * 1e-3) for a, b, g in gc_log]},
        "loadavg_before": load_before, "loadavg_after": load_after, "tids": tids, "first_tick_ns": t0,
        "steal_ms": steal_ms,
    }
    if not free and len(poll_log):
        grid = (deadlines - t0) // tau_ns
        cycle_of = dict(zip(poll_log[:, 0].tolist(), poll_log[:, 1].tolist()))
        served_cycle = np.array([cycle_of.get(int(q), -2) for q in seqs], dtype=np.int64)
        result["why_late"] = classify_late(grid, ticks, ends, late_flags, poll_log, write_log, t0, tau_ns,
                                           int(round(described["late_wait_s"] * 1e9)), served_cycle,
                                           np.array([(a, b) for a, b, _ in gc_log], dtype=np.int64).reshape(-1, 2),
                                           shared_connection=described["command_connection"] == "shared",
                                           server_log=server_log)
        # Phase-locked, a missed reading is a tick of the run's span for which no reading was
        # taken, or a reading taken for one that no tick was served (the loop never got it).
        span = poll_log[(poll_log[:, 1] >= grid[0]) & (poll_log[:, 1] <= grid[-1])]
        not_taken = int(grid[-1] - grid[0] + 1 - len(np.unique(span[:, 1])))
        unused = int(np.sum(~np.isin(span[:, 0], seqs)))
        missed = not_taken + unused
        result.update(readings_not_taken=not_taken, readings_never_served=unused, missed_readings=missed,
                      expected_readings=int(grid[-1] - grid[0] + 1),
                      missed_readings_pct=100.0 * missed / max(int(grid[-1] - grid[0] + 1), 1))
    # The missed samples split by where they came from: the loop thread itself did not run in
    # time (its overruns; late samples with it stalled on the tick or a neighbour), or the
    # fieldbus path (polling thread, server, bus) with the loop thread on time.
    stalled = result.get("why_late", {}).get("with_loop_stall", 0)
    total = k + thread.overruns
    result["machine_missed_pct"] = 100.0 * (thread.overruns + stalled) / max(total, 1)
    result["fieldbus_missed_pct"] = 100.0 * (status["late_samples"] - stalled) / max(total, 1)
    return result


# ====================================================================== the machine's floor
def floor_child(rate_hz: float, duration_s: float, priority: int, qos: bool, backup: bool = False) -> dict[str, Any]:
    """A bare PeriodicThread at rate_hz doing nothing, at SCHED_FIFO priority (0: normal), with
    or without the CPU wake-up latency request, and with ``backup`` its backup thread on the
    other CPU (ehs_ros.nodes._realtime.BACKUP_AFTER_NS, as in a loop process): how late its
    ticks start (run in a child process, so that the request, held for a process's life, does
    not leak into the other runs)."""
    _set_fifo(priority)
    held = hold_cpu_wakeup_latency(0)[0] if qos else False
    tau_ns = check_period(1.0 / rate_hz).tau_ns
    n = int(duration_s * rate_hz)
    wake = np.zeros(n, dtype=np.int64)
    deadlines = np.zeros(n, dtype=np.int64)
    state = {"k": 0}
    done = threading.Event()

    def tick(deadline_ns: int) -> None:
        k = state["k"]
        if k >= n:
            done.set()
            return
        wake[k] = time.monotonic_ns()
        deadlines[k] = deadline_ns
        state["k"] = k + 1

    load = os.getloadavg()
    thread = PeriodicThread(tau_ns, tick, time.monotonic_ns() + tau_ns, on_error=lambda exc: done.set(),
                            name="bench-floor", backup_after_ns=BACKUP_AFTER_NS if backup else 0)
    thread.start()
    done.wait(duration_s * 3 + 30)
    thread.stop()
    thread.join(5)
    k = state["k"]
    lateness = (wake[:k] - deadlines[:k]) * 1e-3
    return {"rate_hz": rate_hz, "duration_s": duration_s, "priority": priority, "qos_requested": qos,
            "qos_held": held, "periods": k, "overruns": thread.overruns, "backup": backup,
            "backup_ticks": thread.backup_ticks,
            "backup_moves": thread.backup_wake.moves if thread.backup_wake else 0,
            "lateness_us": {"p50": float(np.percentile(lateness, 50)), "p99": float(np.percentile(lateness, 99)),
                            "max": float(lateness.max())},
            "loop_jitter_us": _jitter_us(wake[:k], tau_ns),
            # a skipped deadline counts as a late period
            "late_0_5ms_pct": 100.0 * float(np.sum(lateness > 500) + thread.overruns) / max(k + thread.overruns, 1),
            "late_1ms_pct": 100.0 * float(np.sum(lateness > 1000) + thread.overruns) / max(k + thread.overruns, 1),
            "loadavg_before": load, "loadavg_after": os.getloadavg()}


def _set_fifo(priority: int) -> None:
    """SCHED_FIFO ``priority`` for every thread of this floor child (0: nothing), without the
    wake-up latency request (the child takes it or not itself); a refusal ends the child."""
    ok, what = set_realtime_priority(priority, wakeup_latency_us=None, owns_process=True)
    if not ok:
        raise RuntimeError(what)


def echo_child(priority: int) -> None:
    """The echo server of :func:`echo_floor_child`: at SCHED_FIFO ``priority``, on loopback TCP,
    one thread (as the virtual bench's one event loop) sends back each 8-byte message of its
    client's connections (two: reads and commands) at once. Prints its port, then serves until
    the connections it took are closed."""
    import selectors
    import socket

    _set_fifo(priority)
    with socket.socket() as server, selectors.DefaultSelector() as selector:
        server.bind(("127.0.0.1", 0))
        server.listen(2)
        print(server.getsockname()[1], flush=True)
        selector.register(server, selectors.EVENT_READ)
        served = 0
        while served == 0 or len(selector.get_map()) > 1:
            for key, _ in selector.select():
                sock = key.fileobj
                assert isinstance(sock, socket.socket)
                if sock is server:
                    conn, _ = server.accept()
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    selector.register(conn, selectors.EVENT_READ)
                    served += 1
                elif data := sock.recv(8):
                    sock.sendall(data)
                else:
                    selector.unregister(sock)
                    sock.close()


def echo_floor_child(rate_hz: float, duration_s: float, priority: int, lead_s: float,
                     late_wait_s: float) -> dict[str, Any]:
    """The Modbus loop's pipeline with nothing in it: the same threads in two processes at the
    same priority, with the CPU wake-up latency request, and no Modbus, no model, no
    controller. A polling thread sends an 8-byte request ``lead_s`` before each tick to an echo
    process (:func:`echo_child`) over loopback TCP and waits for the echo; a PeriodicThread tick
    waits for the echo of its own request at most ``late_wait_s``, then wakes a command thread
    that sends an 8-byte "command" on a second connection and waits for its echo (as the modbus
    backend's command thread writes the valve). Ticks without their echo are the *late samples
    the machine itself makes* for this pipeline at this load (run in a child)."""
    import socket

    _set_fifo(priority)
    held = hold_cpu_wakeup_latency(0)[0]
    echo = subprocess.Popen([sys.executable, __file__, "--echo-child", str(priority)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert echo.stdout is not None
        port = int(echo.stdout.readline())
        sock = socket.create_connection(("127.0.0.1", port))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        csock = socket.create_connection(("127.0.0.1", port))
        csock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        command = threading.Event()
        tau_ns = check_period(1.0 / rate_hz).tau_ns
        lead_ns, wait_ns = int(lead_s * 1e9), int(late_wait_s * 1e9)
        n = int(duration_s * rate_hz)
        first = time.monotonic_ns() + 5 * tau_ns
        echoed = threading.Condition()
        state = {"cycle": -1, "k": 0}
        rtt = np.zeros(n + 2, dtype=np.int64)
        late = np.zeros(n, dtype=bool)
        done, stop = threading.Event(), threading.Event()

        def poll() -> None:
            wake = threading.Event()
            for cycle in range(n + 2):
                if stop.is_set():
                    return
                remaining = (first + cycle * tau_ns - lead_ns - time.monotonic_ns()) * 1e-9
                if remaining > 0:
                    wake.wait(remaining)
                t0 = time.monotonic_ns()
                sock.sendall(cycle.to_bytes(8, "little"))
                got = b""
                while len(got) < 8:
                    got += sock.recv(8 - len(got))
                rtt[cycle] = time.monotonic_ns() - t0
                with echoed:
                    state["cycle"] = cycle
                    echoed.notify_all()

        def write() -> None:
            while not stop.is_set():
                if not command.wait(0.1):
                    continue
                command.clear()
                csock.sendall(b"command!")
                got = b""
                while len(got) < 8:
                    got += csock.recv(8 - len(got))

        def tick(deadline_ns: int) -> None:
            k = state["k"]
            if k >= n:
                done.set()
                return
            g = (deadline_ns - first) // tau_ns
            with echoed:
                while state["cycle"] < g:
                    remaining = (deadline_ns + wait_ns - time.monotonic_ns()) * 1e-9
                    if remaining <= 0:
                        break
                    echoed.wait(remaining)
                late[k] = state["cycle"] < g
            state["k"] = k + 1
            command.set()

        load = os.getloadavg()
        poller = threading.Thread(target=poll, daemon=True, name="floor-poll")
        poller.start()
        writer = threading.Thread(target=write, daemon=True, name="floor-command")
        writer.start()
        thread = PeriodicThread(tau_ns, tick, first, on_error=lambda exc: done.set(), name="floor-loop")
        thread.start()
        done.wait(duration_s * 3 + 30)
        thread.stop()
        stop.set()
        thread.join(5)
        poller.join(5)
        writer.join(5)
        sock.close()
        csock.close()
    finally:
        echo.kill()
        echo.wait(10)
    k = state["k"]
    missed = int(late[:k].sum()) + thread.overruns
    r = rtt[rtt > 0] * 1e-3
    return {"kind": "echo", "rate_hz": rate_hz, "duration_s": duration_s, "priority": priority, "qos_held": held,
            "lead_s": lead_s, "late_wait_s": late_wait_s, "ticks": k, "overruns": thread.overruns,
            "late": int(late[:k].sum()), "missed_pct": 100.0 * missed / max(k + thread.overruns, 1),
            "rtt_us": {"p50": float(np.percentile(r, 50)), "p99": float(np.percentile(r, 99)), "max": float(r.max())},
            "loadavg_before": load, "loadavg_after": os.getloadavg()}


def floor(rate_hz: float, duration_s: float, priority: int, qos: bool, backup: bool = False) -> dict[str, Any]:
    """:func:`floor_child` in a fresh interpreter (this script with --floor-child)."""
    return _in_child({"rate_hz": rate_hz, "duration_s": duration_s, "priority": priority, "qos": qos,
                      "backup": backup}, duration_s)


def echo_floor(rate_hz: float, duration_s: float, priority: int, lead_s: float, late_wait_s: float) -> dict[str, Any]:
    """:func:`echo_floor_child` in a fresh interpreter."""
    return _in_child({"kind": "echo", "rate_hz": rate_hz, "duration_s": duration_s, "priority": priority,
                      "lead_s": lead_s, "late_wait_s": late_wait_s}, duration_s)


def _in_child(spec: dict[str, Any], duration_s: float) -> dict[str, Any]:
    done = subprocess.run([sys.executable, __file__, "--floor-child", json.dumps(spec)], capture_output=True,
                          text=True, timeout=duration_s * 3 + 60, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _print_echo_floor(f: dict[str, Any]) -> None:
    rtt = f["rtt_us"]
    print(f"floor: the same pipeline with an echo instead of Modbus, no backup threads ({f['rate_hz']:g} Hz, "
          f"{f['duration_s']:g} s, "
          f"priority {f['priority']}, lead {f['lead_s'] * 1e6:.0f} us, wait {f['late_wait_s'] * 1e6:.0f} us, "
          f"{'with' if f['qos_held'] else 'without'} the latency request): echo rtt p50/p99/max "
          f"{rtt['p50']:.0f}/{rtt['p99']:.0f}/{rtt['max']:.0f} us; missed samples {f['late'] + f['overruns']} "
          f"({f['missed_pct']:.3f} %) = late {f['late']} + overruns {f['overruns']} of {f['ticks']} ticks; "
          f"load {f['loadavg_before'][0]:.2f} -> {f['loadavg_after'][0]:.2f}", flush=True)


def _print_floor(f: dict[str, Any]) -> None:
    la = f["lateness_us"]
    print(f"floor: bare {f['rate_hz']:g} Hz loop, {f['duration_s']:g} s, priority {f['priority']}, "
          f"{'with' if f['qos_held'] else 'without'} the CPU wake-up latency request"
          + (f", with its backup thread ({f['backup_ticks']} ticks run by it)" if f.get("backup") else "")
          + ": started late p50/p99/max "
          f"{la['p50']:.0f}/{la['p99']:.0f}/{la['max']:.0f} us, period jitter p99 {f['loop_jitter_us']['p99']:.0f} us; "
          f"> 0.5 ms late {f['late_0_5ms_pct']:.3f} %, > 1 ms late {f['late_1ms_pct']:.3f} % of {f['periods']} "
          f"periods (+ {f['overruns']} skipped, counted late); "
          f"load {f['loadavg_before'][0]:.2f} -> {f['loadavg_after'][0]:.2f}", flush=True)


def _option(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"--option {text!r}: expected KEY=VALUE")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=500.0, help="loop and poll rate [Hz] (default 500)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per run (default 30)")
    parser.add_argument("--law", default="pid", help="control law (default pid; derivative source model)")
    parser.add_argument("--priority", type=int, nargs="+", default=[0],
                        help="SCHED_FIFO priorities to try (0 = normal scheduling; default 0)")
    parser.add_argument("--server-priority", type=int, default=None,
                        help="SCHED_FIFO priority of the virtual bench server (default: the loop's; 0 = normal)")
    parser.add_argument("--repeat", type=int, default=1, help="runs per priority; the median is reported")
    parser.add_argument("--json", type=Path, default=None, help="write all results here")
    parser.add_argument("--free", action="store_true", help="do not phase-lock the polling thread to the loop")
    parser.add_argument("--fc23", action="store_true",
                        help="function 23: the map's signals mirrored into holding registers, one read/write "
                             "transaction per tick (ehs_ros.backends.register_map.fc23_variant)")
    parser.add_argument("--option", type=_option, action="append", default=[], metavar="KEY=VALUE",
                        help="a modbus backend option, e.g. poll_lead_s=0.0015 (repeatable)")
    parser.add_argument("--floor", action="store_true",
                        help="first measure the machine's floor: a bare loop at the same rate and priority, "
                             "without and with the CPU wake-up latency request, and with it and a backup thread; "
                             "before each run the echo floor")
    parser.add_argument("--floor-duration", type=float, default=None, help="seconds per floor run (default --duration)")
    parser.add_argument("--verbose", action="store_true", help="print every late sample with its cause")
    parser.add_argument("--no-gc-freeze", action="store_true",
                        help="do not prepare this process as the plant node does before its loop "
                             "(ehs_ros.nodes._realtime.prepare_loop_process: start-up objects frozen out of the "
                             "garbage collector, 0.1 ms switch interval); for comparison")
    parser.add_argument("--backup-variant", choices=("pinned-sleep", "pinned-timer", "follow-timer", "follow-sleep"),
                        default=None, help="how the backup threads wait and where they run (default: "
                                           "ehs_ros.nodes._realtime's BACKUP_PLACEMENT / BACKUP_TIMER)")
    parser.add_argument("--backup", action="store_true",
                        help="with backup threads (the loop's, ehs_ros.nodes._realtime.PeriodicThread, and the "
                             "backend's backup reader; off by default, as in the nodes); for comparison")
    parser.add_argument("--floor-child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--echo-child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.floor_child:
        spec = json.loads(args.floor_child)
        child = echo_floor_child if spec.pop("kind", None) == "echo" else floor_child
        print(json.dumps(child(**spec)))
        return 0
    if args.echo_child is not None:
        echo_child(args.echo_child)
        return 0
    if args.backup_variant:
        import ehs_ros.nodes._realtime as realtime

        placement, wait = args.backup_variant.split("-")
        realtime.BACKUP_PLACEMENT, realtime.BACKUP_TIMER = placement, wait == "timer"
    results: list[dict[str, Any]] = []
    floors: list[dict[str, Any]] = []
    options = dict(args.option)
    if args.floor:                       # before this process holds the latency request
        for priority in args.priority:
            for qos, backup in ((False, False), (True, False), (True, True)):
                floors.append(floor(args.rate, args.floor_duration or args.duration, priority, qos, backup))
                _print_floor(floors[-1])
    tau = 1.0 / args.rate
    lead = options.get("poll_lead_s", POLL_LEAD_FRACTION * tau)
    wait = options.get("late_wait_s", LATE_WAIT_FRACTION * tau)
    for priority in args.priority:
        if priority:
            ok, what = set_realtime_priority(priority, owns_process=True)    # this script is its own process
            print(f"priority {priority}: {what}", file=sys.stderr)
        server_priority = priority if args.server_priority is None else args.server_priority
        map_file = None
        if args.fc23:
            import tempfile

            import yaml

            from ehs_ros.backends.register_map import fc23_variant
            map_file = str(Path(tempfile.mkdtemp(prefix="bench_modbus_")) / "bench_fc23.yaml")
            Path(map_file).write_text(yaml.safe_dump(fc23_variant()))
        runs, echoes = [], []
        for _ in range(args.repeat):
            if args.floor:               # the machine's floor for this pipeline, right before each run
                echoes.append(echo_floor(args.rate, args.floor_duration or args.duration, priority, lead, wait))
                _print_echo_floor(echoes[-1])
            runs.append(run(args.rate, args.duration, args.law, args.free, map_file, server_priority, options,
                            args.no_gc_freeze, args.backup))
            if args.repeat > 1:
                _print_run(runs[-1], 1, priority, brief=True)
        floors.extend(echoes)
        runs.sort(key=lambda r: r["missed_samples_pct"])
        median = runs[len(runs) // 2]
        median["priority"] = priority
        for key in ("missed_samples_pct", "late_samples_pct", "missed_readings_pct", "machine_missed_pct",
                    "fieldbus_missed_pct"):
            median[f"{key}_runs"] = [r[key] for r in runs]          # in missed-samples order
        median["loop_jitter_p99_us_runs"] = sorted(r["loop_jitter_us"]["p99"] for r in runs)
        results.append(median)
        _print_run(median, len(runs), priority)
        _print_verdict(median, echoes)
        if args.verbose and "why_late" in median:
            for event in median["why_late"]["events"]:
                print("  late:", json.dumps(event), file=sys.stderr)
            for stall in median["why_late"]["stalls"]:
                print("  stall:", json.dumps(stall), file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps({"floor": floors, "runs": results}, indent=2))
    return 0


def _print_verdict(r: dict[str, Any], echoes: list[dict[str, Any]]) -> None:
    """The issue's target against the median run, and the machine's floor beside it."""
    missed, p99 = r["missed_samples_pct_runs"], r["loop_jitter_p99_us_runs"]
    machine = r["machine_missed_pct_runs"]
    fieldbus = r["fieldbus_missed_pct_runs"]
    line = (f"target (p99 period jitter <= 1 ms, <= 0.1 % missed): loop jitter p99 {p99[len(p99) // 2]:.0f} us "
            f"({'met' if p99[len(p99) // 2] <= 1000 else 'NOT met'}; runs {', '.join(f'{v:.0f}' for v in p99)}); "
            f"missed samples {missed[len(missed) // 2]:.3f} % "
            f"({'met' if missed[len(missed) // 2] <= 0.1 else 'NOT met'}; runs "
            f"{', '.join(f'{v:.3f}' for v in missed)} %), missed readings "
            f"{r['missed_readings_pct_runs'][len(missed) // 2]:.3f} %; of the missed samples, the loop thread "
            f"itself not running (overruns, late samples with it stalled: the machine) "
            f"{', '.join(f'{v:.3f}' for v in machine)} %, the fieldbus path "
            f"{', '.join(f'{v:.3f}' for v in fieldbus)} %")
    if echoes:
        floor_pct = sorted(e["missed_pct"] for e in echoes)
        line += (f"; the machine's floor for this pipeline (echo instead of Modbus, right before each run): "
                 f"{floor_pct[len(floor_pct) // 2]:.3f} % missed (runs {', '.join(f'{v:.3f}' for v in floor_pct)} %)")
    print(line + f"; load {os.getloadavg()[0]:.2f}", flush=True)


def _print_run(r: dict[str, Any], n_runs: int, priority: int, brief: bool = False) -> None:
    why = r.get("why_late")
    causes = ", ".join(f"{k} {v}" for k, v in why["causes"].items() if v) if why else "n/a"
    if why and why.get("slow_reply_parts") and why["causes"]["slow_reply"]:
        causes += " (slow replies: " + ", ".join(f"{k} {v}" for k, v in why["slow_reply_parts"].items() if v) + ")"
    if why:
        causes = (f"{causes or 'none'}; {why['with_loop_stall']} with the loop thread stalled, "
                  f"{why.get('with_gc', 0)} with a garbage collection")
    load = f"load {r['loadavg_before'][0]:.2f} -> {r['loadavg_after'][0]:.2f}"
    g = r["gc"]
    gen = "/".join(str(n) for n in g["by_generation"])
    stalls = why.get("stalls", []) if why else []
    b = r["backup"]
    load = (f"backup threads: {b['ticks']} ticks, {b['reads']} reads (woke {b.get('loop_wakeups', 0)} / "
            f"{b.get('reader_wakeups', 0)} times); "
            f"garbage collections {g['collections']} (gen 0/1/2: {gen}), longest {g['longest_us']:.0f} us; "
            f"{len(stalls)} stalls with skipped deadlines ({sum(1 for x in stalls if x['gc_us'] > 0)} with a "
            f"collection); steal time {' + '.join(f'{v:.0f}' for v in r.get('steal_ms', []))} ms; {load}")
    if brief:
        print(f"  run: missed samples {r['missed_samples']} ({r['missed_samples_pct']:.3f} %): late samples "
              f"{r['late_samples']} ({causes}) + overruns {r['overruns']}, missed readings "
              f"{r['missed_readings']} ({r['missed_readings_pct']:.3f} %), loop jitter p99 "
              f"{r['loop_jitter_us']['p99']:.0f} us; {load}", flush=True)
        return
    lj, rj, rtt = r["loop_jitter_us"], r["reading_jitter_us"], r["read_rtt_us"]
    print(f"{r['rate_hz']:g} Hz, {r['duration_s']:g} s, priority {priority} (server {r['server_priority']}), "
          f"{'phase-locked' if r['phase_locked'] else 'free-running poll'}"
          f"{', function 23' if r['fc23'] else ''}, lead {r['poll_lead_s'] * 1e6:.0f} us, wait "
          f"{r['late_wait_s'] * 1e6:.0f} us (median of {n_runs}): "
          f"{r['transactions_per_tick']:.2f} transactions per tick; "
          f"loop jitter p50/p99/max {lj['p50']:.0f}/{lj['p99']:.0f}/{lj['max']:.0f} us; "
          f"reading jitter p50/p99/max {rj['p50']:.0f}/{rj['p99']:.0f}/{rj['max']:.0f} us; "
          f"read rtt p50/p99 {rtt['p50']:.0f}/{rtt['p99']:.0f} us; "
          f"missed samples {r['missed_samples']} ({r['missed_samples_pct']:.3f} %) = late samples "
          f"{r['late_samples']} (why: {causes}) + overruns {r['overruns']}, "
          f"missed readings {r['missed_readings']} ({r['missed_readings_pct']:.3f} %"
          + (f": {r['readings_not_taken']} not taken, {r['readings_never_served']} never served" if r["phase_locked"]
             else "") + f"; reading grid gaps {r['reading_grid_gaps']}), "
          f"ticks without a new reading {r['ticks_without_new_reading']} "
          f"({r['ticks_without_new_reading_pct']:.2f} %), reading age p50/p99 {r['reading_age_us']['p50']:.0f}/"
          f"{r['reading_age_us']['p99']:.0f} us, stale {r['stale_samples']}, "
          f"connection losses {r['connection_losses']}; CPU {r['cpu_pct']:.0f} % + server {r['server_cpu_pct']:.0f} %; "
          f"{_server_text(r['server'])}; "
          f"mean|e| after 2 s {r['mean_abs_error_after_2s_m'] * 1e3:.2f} mm; {load}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
