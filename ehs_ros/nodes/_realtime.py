"""Timing helpers of the plant and controller nodes (spinning: :mod:`ehs_ros.nodes._spin`).

- :class:`PeriodicThread`: calls a function at absolute CLOCK_MONOTONIC deadlines
  ``first + k*period`` (sleep until shortly before the deadline with 1 ns timer slack, then
  spin on the clock), skipping and counting deadlines it could not meet; in a loop process
  with a backup thread on another CPU that runs a tick the main thread could not start (its
  CPU taken by a task the kernel does not preempt). It is the ``timing: thread`` choice of the
  nodes; ``timing: ros_timer`` uses an rclpy timer instead. :class:`BackupWake`: a backup
  thread's wake-up (a timer its main thread re-arms, on another CPU than it), also the modbus
  backend's backup reader's.
- :func:`set_realtime_priority`: SCHED_FIFO for every thread of the process (DDS threads
  included), or nothing when the priority is 0; with it, :func:`hold_cpu_wakeup_latency`.
  Only for a node in its own process: a node made in a process it does not own (the composed
  loop, a test, another program) is refused, and the process stays as it is.
- :func:`hold_cpu_wakeup_latency`: a PM QoS request on ``/dev/cpu_dma_latency`` (as
  cyclictest makes by default) so that idle CPUs stay in their shallowest idle state while the
  process runs. Without it an idle CPU halts, and waking it costs up to milliseconds — on a
  virtual machine more than on bare metal (docs/lab/2026-12-15-code-timings.md).
  :class:`CpuWakeupLatencyRequest` is the same request owned by one node (the nodes'
  ``cpu_wakeup_latency_us`` parameter): held while the node is active, released after.
- :class:`TickLateness`: how late a periodic thread woke for its deadlines (1 us bins), the
  timer jitter the nodes report.
- :func:`freeze_startup_objects`: the process's objects so far moved out of the garbage
  collector's sight before a loop starts (a full collection would otherwise walk them all,
  stopping every thread of the process for tens of milliseconds).
- :func:`prepare_loop_process`: what a process owner does as its realtime loop starts: that
  freeze, a short interpreter switch interval (:data:`LOOP_SWITCH_INTERVAL_S`), so that
  the loop thread waits at most ~0.1 ms for the interpreter lock held by a busy thread, and
  the PeriodicThread backup (:data:`BACKUP_AFTER_NS`) for the loops started afterwards.
"""

from __future__ import annotations

import ctypes
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

PR_SET_TIMERSLACK = 29
DEFAULT_SPIN_NS = 50_000        # busy-wait the last 50 us before a deadline


def freeze_startup_objects() -> None:
    """Collect, then move every object this process holds so far out of the garbage
    collector's sight (``gc.freeze``): called by a process owner just before its loop runs,
    after the start-up (imports, compiled kernels, connections). A process with numpy, numba,
    pymodbus and rclpy loaded holds a few hundred thousand objects; a full (generation 2)
    collection walks them all and holds the interpreter lock meanwhile, tens of milliseconds in
    which every thread of the process skips its deadlines (bench/bench_modbus.py). Objects
    made afterwards are collected as before; garbage among the
    frozen ones is never freed (start-up objects live as long as the process anyway).
    Idempotent (a second call freezes what came since)."""
    import gc

    gc.collect()
    gc.freeze()


#: The interpreter's switch interval in a process running a realtime loop [s] (Python's default
#: 5 ms): how long a thread that wants the interpreter lock waits before the thread holding it
#: is made to let go. A loop thread woken for its tick while another thread runs Python code
#: (a ROS executor's callbacks, a polling thread decoding) waits that long at worst, so a
#: shorter interval bounds the loop thread's wait (measured: docs/lab/2026-12-15-code-timings.md).
#: The cost is a forced switch now and then between two busy threads.
LOOP_SWITCH_INTERVAL_S = 1e-4


def prepare_loop_process(backup: bool = False) -> None:
    """A process owner's set-up just before its realtime loop runs (the plant and controller
    nodes in their own process, ``bench/bench_modbus.py``): :func:`freeze_startup_objects`,
    the interpreter switch interval :data:`LOOP_SWITCH_INTERVAL_S` (never lengthened), and,
    with ``backup``, a backup thread for every :class:`PeriodicThread` made afterwards
    (:data:`BACKUP_AFTER_NS`).

    Backups are off by default: each main thread is then bound to the process's first CPU, so
    the plant's and the controller's loops (two processes, one SCHED_FIFO thread each) shared
    CPU 0 and a tick waited for the other loop until its backup took it (the 1 kHz realtime
    bench's guard timer was later with them than without). The Modbus benchmark opts in with
    ``--backup``."""
    import sys

    global _backup_after_ns
    freeze_startup_objects()
    sys.setswitchinterval(min(sys.getswitchinterval(), LOOP_SWITCH_INTERVAL_S))
    _backup_after_ns = BACKUP_AFTER_NS if backup else 0


def set_up_loop_scheduling(priority: int, *, owns_process: bool) -> tuple[bool, str] | None:
    """The real-time set-up of a process as its loop starts, one for every realtime loop (the
    plant's and the controller's nodes, ``ehs-ros check-realtime``'s bare loop, so that the
    check measures what the nodes get): :func:`prepare_loop_process` when the caller owns its
    process, then :func:`set_realtime_priority` (SCHED_FIFO at ``priority``; the CPU wake-up
    latency request is the caller's own :class:`CpuWakeupLatencyRequest`). Returns (granted,
    a line for the log), or None for ``priority`` 0 (normal scheduling: nothing to say)."""
    if owns_process:
        prepare_loop_process()
    if not priority:
        return None
    return set_realtime_priority(priority, wakeup_latency_us=None, owns_process=owns_process)


def reduce_timer_slack() -> bool:
    """Set this thread's timer slack to 1 ns (Linux default 50 us); False if unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
_process_request: CpuWakeupLatencyRequest | None = None


def hold_cpu_wakeup_latency(latency_us: int = 0, path: str = CPU_DMA_LATENCY) -> tuple[bool, str]:
    """Ask the kernel (PM QoS) to keep every CPU's wake-up latency at or below ``latency_us``
    for the life of this process: one :class:`CpuWakeupLatencyRequest` of the process, never
    released (it ends when the process exits, however it exits). Idempotent. Returns (success,
    a short description)."""
    global _process_request
    if latency_us < 0:
        raise ValueError(f"latency_us={latency_us!r}: must be >= 0")
    if _process_request is not None:
        return True, f"CPU wake-up latency request already held ({_process_request.path})"
    request = CpuWakeupLatencyRequest(path)
    ok, what = request.hold(latency_us)
    if ok:
        _process_request = request
    return ok, what


class CpuWakeupLatencyRequest:
    """One PM QoS CPU wake-up latency request (``/dev/cpu_dma_latency``), owned by one node:
    :meth:`hold` opens it, :meth:`release` ends it (so does the process's exit, however it
    exits). The kernel honours the smallest of all requests held; several nodes of one process
    (the composed loop) each hold their own."""

    def __init__(self, path: str = CPU_DMA_LATENCY):
        self.path = path
        self.fd: int | None = None
        self.latency_us: int | None = None

    @property
    def held(self) -> bool:
        return self.fd is not None

    def hold(self, latency_us: int) -> tuple[bool, str]:
        """Request that every CPU wakes within ``latency_us`` [us] (>= 0); a request already
        held is replaced. Returns (success, a short description for the log)."""
        if isinstance(latency_us, bool) or not isinstance(latency_us, int) or latency_us < 0:
            raise ValueError(f"latency_us={latency_us!r}: must be an integer >= 0")
        self.release()
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            return False, (f"CPU wake-up latency request refused ({self.path}: {exc.strerror}); idle CPUs may "
                           "take milliseconds to wake (run as root, give the user write access to it, or set "
                           "cpu_wakeup_latency_us:=-1)")
        try:
            os.write(fd, int(latency_us).to_bytes(4, "little", signed=True))
        except OSError as exc:
            os.close(fd)
            return False, f"CPU wake-up latency request refused ({self.path}: {exc.strerror})"
        self.fd, self.latency_us = fd, latency_us
        return True, f"CPU wake-up latency <= {latency_us} us held ({self.path})"

    def release(self) -> None:
        """End the request (nothing if none is held); never raises."""
        fd, self.fd, self.latency_us = self.fd, None, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass


def set_realtime_priority(priority: int, wakeup_latency_us: int | None = 0, *, owns_process: bool) -> tuple[bool, str]:
    """SCHED_FIFO at ``priority`` (1-99) for all threads of this process; 0: leave as is.
    Returns (success, a short description for the log). Threads started later inherit the
    policy of the thread that starts them. With SCHED_FIFO granted, the process also holds the
    CPU wake-up latency request (:func:`hold_cpu_wakeup_latency`) of ``wakeup_latency_us``
    (None: none; a node holding its own :class:`CpuWakeupLatencyRequest` passes None); its
    refusal is only noted.

    ``owns_process``: the caller's node runs in its own process
    (:attr:`ehs_ros.nodes._params.NodeHost.owned`). If not, nothing is changed and the
    answer is (False, why): the policy would reach every thread of the host process (an
    executor shared with other nodes, a test runner and the processes it starts)."""
    if priority == 0:
        return True, "normal scheduling"
    if not 1 <= priority <= 99:
        raise ValueError(f"realtime_priority={priority!r}: allowed 0 (off) or 1..99 (SCHED_FIFO)")
    if not owns_process:
        return False, (f"SCHED_FIFO {priority} not set: this node runs in a process it does not own (composed, "
                       "or made by a test or another program), where it would reach every thread of that "
                       "process; running with normal scheduling (realtime priority is for a node in its own "
                       "process, e.g. ehs-ros run --mode realtime)")
    tids = [int(t) for t in os.listdir("/proc/self/task")]
    failed = []
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            failed.append(f"{tid}: {exc.strerror}")
    if failed:
        return False, (f"SCHED_FIFO {priority} refused for {len(failed)} of {len(tids)} threads ({failed[0]}); "
                       "running with normal scheduling (grant CAP_SYS_NICE or rtprio, or set realtime_priority:=0)")
    if wakeup_latency_us is None:
        return True, f"SCHED_FIFO {priority} for {len(tids)} threads"
    _, latency = hold_cpu_wakeup_latency(wakeup_latency_us)
    return True, f"SCHED_FIFO {priority} for {len(tids)} threads; {latency}"


class TickLateness:
    """Lateness of a periodic thread's ticks: how long after its deadline each tick began,
    counted in 1 us bins up to ``max_us`` (later ones in the last bin; the maximum is kept
    exactly). ``add`` is cheap; percentiles are the bins' upper edges (exact to 1 us)."""

    def __init__(self, max_us: int = 20_000):
        if max_us < 1:
            raise ValueError(f"max_us={max_us!r}: must be >= 1")
        self.max_us = max_us
        self.counts = [0] * (max_us + 1)
        self.n = 0
        self.max_ns = 0

    def add(self, late_ns: int) -> None:
        if late_ns < 0:
            late_ns = 0
        if late_ns > self.max_ns:
            self.max_ns = late_ns
        b = late_ns // 1000
        self.counts[b if b < self.max_us else self.max_us] += 1
        self.n += 1

    def percentile_us(self, q: float) -> float | None:
        """The q-th percentile (0 < q <= 100) [us], None before the first tick."""
        if not 0.0 < q <= 100.0:
            raise ValueError(f"q={q!r}: must be in (0, 100]")
        if self.n == 0:
            return None
        rank = max(1, math.ceil(q * self.n / 100.0))      # nearest rank
        seen = 0
        top = self.max_ns / 1000.0
        for b, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return top if b == self.max_us else min(float(b + 1), top)
        return top

    def summary(self) -> dict[str, float | int | None]:
        """{"ticks", "p50_us", "p99_us", "max_us"} (None before the first tick)."""
        return {"ticks": self.n, "p50_us": self.percentile_us(50.0), "p99_us": self.percentile_us(99.0),
                "max_us": self.max_ns / 1000.0 if self.n else None}

    def text(self) -> str:
        s = self.summary()
        if not s["ticks"]:
            return "no ticks"
        return f"woke p50 {s['p50_us']:.0f} us, p99 {s['p99_us']:.0f} us, max {s['max_us']:.0f} us after the deadline"


#: A :class:`PeriodicThread` with a backup (:func:`prepare_loop_process` turns it on for the
#: process): the backup runs a tick the main thread has not started this long after its
#: deadline [ns]. Above the wake-up lateness of a free CPU, below what
#: a tick may be late (a 500 Hz Modbus tick waits up to 0.5 ms for its reading after its
#: deadline).
BACKUP_AFTER_NS = 250_000
_backup_after_ns = 0            # the process's default for PeriodicThread (0: no backup)


def backup_cpus() -> tuple[int, ...] | None:
    """The CPUs this process may run on, if two or more (a thread and its backup are kept on
    two of them); None with fewer."""
    try:
        allowed = tuple(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return None
    return allowed if len(allowed) >= 2 else None


def pin_thread(tid: int, cpu: int) -> bool:
    """Bind the thread ``tid`` (its native id; 0: the calling thread) to ``cpu``; False if
    refused (the thread runs on as it was)."""
    try:
        os.sched_setaffinity(tid, {cpu})
        return True
    except (AttributeError, OSError):
        return False


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_CLOCK_MONOTONIC, _TFD_CLOEXEC, _TFD_TIMER_ABSTIME = 1, 0o2000000, 1
_libc: Any = None


def _c_library() -> Any:
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(None, use_errno=True)
    return _libc


def current_cpu() -> int | None:
    """The CPU the calling thread runs on now (``sched_getcpu``), None if unknown."""
    try:
        cpu = int(_c_library().sched_getcpu())
    except (OSError, AttributeError):
        return None
    return cpu if cpu >= 0 else None


#: How a backup thread waits: on a timer its main thread re-arms (True: it wakes only when
#: the main thread was late; each re-arm costs the main thread a timer system call's wall time)
#: or sleeping until the time armed (False: it wakes once per tick or read and looks).
BACKUP_TIMER = False
#: Where a backup thread and its main thread run: "pinned" (each bound to a CPU of its own) or
#: "follow" (the main thread free, the backup moved off the main thread's CPU after each tick).
BACKUP_PLACEMENT = "pinned"


class BackupWake:
    """The wake-up of a backup thread, kept on another CPU than its main thread.

    The backup waits (:meth:`wait`) for the time last given to :meth:`arm`; the main thread
    arms it for "my next deadline plus a margin" each time it has run one, so on Linux (a
    CLOCK_MONOTONIC ``timerfd``, re-armed after the work, never before it) the backup wakes
    only when the main thread did not start in time;
    elsewhere it sleeps until the armed time and looks.
    :meth:`follow` (the main thread, each time it runs): if the main thread now runs on the
    backup's CPU, the backup is bound to another one (the main thread itself stays free, so
    the kernel may still move it away from a CPU busy with a thread of equal priority).
    ``cpus``: the CPUs allowed (:func:`backup_cpus`); ``main_cpu``: the main thread's CPU
    when pinned (default the first), the backup on another. :data:`BACKUP_TIMER` and
    :data:`BACKUP_PLACEMENT` choose the variant."""

    def __init__(self, cpus: tuple[int, ...], main_cpu: int | None = None):
        self.cpus = cpus
        self.placement = BACKUP_PLACEMENT
        self.main_cpu = cpus[0] if main_cpu is None else main_cpu
        self.cpu: int | None = next(c for c in cpus if c != self.main_cpu)   # the backup's CPU
        self.tid: int | None = None
        self.moves = 0                         # times the backup was moved off the main thread's CPU
        self.wakeups = 0                       # times the backup woke (sleeping: each sleep's end)
        self._at = 0
        self._fd: int | None = None
        self._spec = _Itimerspec()
        try:
            fd = int(_c_library().timerfd_create(_CLOCK_MONOTONIC, _TFD_CLOEXEC)) if BACKUP_TIMER else -1
        except (OSError, AttributeError):
            fd = -1
        if fd >= 0:
            self._fd = fd
            self._settime = _c_library().timerfd_settime

    def bind(self) -> None:
        """In the backup thread, as it starts: bound to a CPU the main thread is not on."""
        self.tid = threading.get_native_id()
        if self.cpu is not None:
            pin_thread(0, self.cpu)

    def pin_main(self, tid: int = 0) -> None:
        """Placement "pinned": bind the main thread (``tid``; 0: the calling thread) to its CPU."""
        if self.placement == "pinned":
            pin_thread(tid, self.main_cpu)

    def follow(self) -> None:
        """In the main thread (placement "follow"): move the backup off the CPU the main
        thread runs on."""
        if self.placement != "follow" or self.tid is None or self.cpu is None:
            return
        cpu = current_cpu()
        if cpu is None or cpu != self.cpu:
            return
        other = next(c for c in self.cpus if c != cpu)
        if pin_thread(self.tid, other):
            self.cpu = other
            self.moves += 1

    def arm(self, at_ns: int) -> None:
        """Wake the backup at ``at_ns`` (CLOCK_MONOTONIC; a time past: at once) — replacing
        the time armed before."""
        self._at = at_ns
        if self._fd is not None:
            at = max(int(at_ns), 1)
            self._spec.it_value.tv_sec, self._spec.it_value.tv_nsec = divmod(at, 1_000_000_000)
            self._settime(self._fd, _TFD_TIMER_ABSTIME, ctypes.byref(self._spec), None)

    def wait(self) -> None:
        """Block until the armed time (or a later re-arm's time passed)."""
        self.wakeups += 1
        if self._fd is not None:
            try:
                os.read(self._fd, 8)
            except OSError:
                time.sleep(1e-3)
            return
        while True:
            remaining = self._at - time.monotonic_ns()
            if remaining <= 0:
                return
            time.sleep(remaining * 1e-9)
            self.wakeups += 1

    def serve(self, stopped: Callable[[], bool], turn: Callable[[], None]) -> None:
        """The backup thread's body: its timer slack at 1 ns, bound to its CPU (:meth:`bind`),
        then, until ``stopped()``: wait for the armed time (:meth:`wait`) and, unless stopped
        meanwhile, run ``turn()`` (which re-arms); closed (:meth:`close`) as it ends, however
        it ends (an exception of ``turn`` is raised on)."""
        reduce_timer_slack()
        self.bind()
        try:
            while not stopped():
                self.wait()
                if stopped():
                    break
                turn()
        finally:
            self.close()

    def close(self) -> None:
        """In the backup thread, as it ends."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)


class PeriodicThread(threading.Thread):
    """Call ``tick(deadline_ns)`` at ``first_deadline_ns + k*period_ns`` (CLOCK_MONOTONIC).

    A tick that ends after the next deadline makes the thread skip the deadlines already
    past (counted in ``overruns``) instead of bunching calls. ``tick`` exceptions stop the
    thread and are handed to ``on_error``. ``lateness`` (:class:`TickLateness`): how long
    after its deadline each tick began (the timer's jitter).

    ``backup_after_ns`` (None: the process's default, set by :func:`prepare_loop_process`;
    0: none): on two CPUs or more, a backup thread kept on another CPU than this one
    (:class:`BackupWake`) runs a tick this thread has not started ``backup_after_ns`` after
    its deadline (counted in ``backup_ticks``). Why: the kernel of this project's VM does not
    preempt a task running in the kernel (``PREEMPT_NONE``), and it wakes a SCHED_FIFO thread
    on the CPU the thread last ran on when a normal task runs there — even while that task
    stays in the kernel for milliseconds (the DAMON ``kdamond`` thread; a process exiting or
    mapping memory), and the other CPU idles. The backup on the
    other CPU then runs the tick; it wakes only then (this thread re-arms its timer after each
    tick). Ticks never run concurrently (one lock), and each deadline runs once at most.
    """

    def __init__(self, period_ns: int, tick: Callable[[int], None], first_deadline_ns: int,
                 on_error: Callable[[BaseException], None], spin_ns: int = DEFAULT_SPIN_NS,
                 name: str = "ehs-periodic", backup_after_ns: int | None = None):
        super().__init__(name=name, daemon=True)
        if period_ns <= 0:
            raise ValueError(f"period_ns={period_ns!r}: must be > 0")
        backup = _backup_after_ns if backup_after_ns is None else backup_after_ns
        if backup < 0:
            raise ValueError(f"backup_after_ns={backup_after_ns!r}: must be >= 0 (0: no backup)")
        self.period_ns = period_ns
        self.first_deadline_ns = first_deadline_ns
        self.spin_ns = max(0, min(spin_ns, period_ns // 2))
        self.overruns = 0
        self.ticks = 0
        self.backup_ticks = 0              # ... of them run by the backup thread
        self.lateness = TickLateness()
        self.backup_after_ns = min(backup, period_ns // 2)
        self.cpus = backup_cpus() if self.backup_after_ns else None
        self.backup_wake: BackupWake | None = None
        self._backup: threading.Thread | None = None
        self._tick = tick
        self._on_error = on_error
        self._stop_event = threading.Event()
        self._shift_lock = threading.Lock()
        self._shift_ns = 0
        self._run_lock = threading.Lock()  # held while a tick runs (and while the next deadline moves)
        self._deadline = first_deadline_ns  # the next deadline to run (under _run_lock)

    def start(self) -> None:
        """Start this thread and, with a backup, the backup first (both inherit the calling
        thread's scheduling policy; made here, not in the first period)."""
        if self.cpus is not None:
            self.backup_wake = BackupWake(self.cpus)
            self.backup_wake.arm(self._deadline + self.backup_after_ns)
            self._backup = threading.Thread(target=self._run_backup, name=f"{self.name}-backup", daemon=True)
            self._backup.start()
        super().start()

    def stop(self) -> None:
        self._stop_event.set()
        wake = self.backup_wake
        if wake is not None:
            wake.arm(1)                        # the backup sees the stop at once

    def join(self, timeout: float | None = None) -> None:
        """As Thread.join; from the backup thread (a tick it runs stops the loop) a no-op: this
        thread waits for the backup as it ends."""
        if self._backup is not None and threading.current_thread() is self._backup:
            return
        super().join(timeout)

    def shift(self, delta_ns: int) -> None:
        """Move all later deadlines by delta_ns (taken before the next sleep)."""
        with self._shift_lock:
            self._shift_ns += delta_ns

    def _run_tick(self, deadline: int, now: int) -> None:
        """Run the tick of ``deadline`` (under _run_lock), then move to the next deadline not
        yet past, counting the ones skipped, and arm the backup for it — after the tick: re-arming
        a timer costs wall time on a VM (the timer hardware is the host's), which
        the tick's start must not wait for (a backup woken meanwhile finds the tick running and
        waits again)."""
        self.lateness.add(now - deadline)
        self._tick(deadline)
        self.ticks += 1
        deadline += self.period_ns
        now = time.monotonic_ns()
        if now >= deadline:
            missed = (now - deadline) // self.period_ns + 1
            self.overruns += missed
            deadline += missed * self.period_ns
        self._deadline = deadline
        wake = self.backup_wake
        if wake is not None:
            wake.arm(deadline + self.backup_after_ns)
            wake.follow()

    def _wait_for(self, deadline: int) -> None:
        """Sleep until shortly before ``deadline``, then spin on the clock until it."""
        monotonic_ns = time.monotonic_ns
        remaining = deadline - monotonic_ns()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        while monotonic_ns() < deadline:
            pass

    def run(self) -> None:
        reduce_timer_slack()
        stopped = self._stop_event.is_set
        run_lock = self._run_lock
        try:
            if self.backup_wake is not None:
                self.backup_wake.pin_main()
            while not stopped():
                if self._shift_ns:
                    with self._shift_lock, run_lock:
                        self._deadline += self._shift_ns
                        self._shift_ns = 0
                        if self.backup_wake is not None:
                            self.backup_wake.arm(self._deadline + self.backup_after_ns)
                deadline = self._deadline
                self._wait_for(deadline)
                with run_lock:
                    if self._deadline != deadline or stopped():
                        continue                # the backup ran it (or the deadlines moved)
                    self._run_tick(deadline, time.monotonic_ns())
        except BaseException as exc:  # noqa: BLE001 - handed to the node, which goes neutral
            self._stop_event.set()
            self._on_error(exc)
        finally:
            self.stop()
            if self._backup is not None:
                self._backup.join(5.0)

    def _run_backup(self) -> None:
        """The backup thread (:meth:`BackupWake.serve`): wakes when the main thread has not
        started a tick ``backup_after_ns`` after its deadline (its CPU was taken) and runs it;
        never while a tick runs (a tick of the main thread that runs late is its own overrun)."""
        wake = self.backup_wake
        assert wake is not None
        try:
            wake.serve(self._stop_event.is_set, self._backup_turn)
        except BaseException as exc:  # noqa: BLE001 - as the main thread's
            self._stop_event.set()
            self._on_error(exc)

    def _backup_turn(self) -> None:
        """One wake-up of the backup thread: a tick running, wait for its end (it arms the next
        wake-up), then run the tick due if the main thread has not started it."""
        wake = self.backup_wake
        assert wake is not None
        if not self._run_lock.acquire(timeout=self.period_ns * 1e-9):
            return
        try:
            deadline = self._deadline
            now = time.monotonic_ns()
            if now < deadline + self.backup_after_ns:
                wake.arm(deadline + self.backup_after_ns)     # woke early: the main thread went on
            elif not self._stop_event.is_set():
                self.backup_ticks += 1
                self._run_tick(deadline, now)
        finally:
            self._run_lock.release()


def hold_wakeup_latency(request: CpuWakeupLatencyRequest, latency_us: int, log: Any) -> bool:
    """A node's activation: hold ``request`` at ``latency_us`` [us] (the node parameter
    ``cpu_wakeup_latency_us``; -1: no request), logged (a refusal as a warning: the node runs
    on). True if the request is held."""
    if latency_us < 0:
        request.release()
        return False
    ok, what = request.hold(int(latency_us))
    (log.info if ok else log.warning)(what)
    return ok

