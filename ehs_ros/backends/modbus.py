"""Modbus TCP bench backend: a real test bench, or ``ehs-ros virtual-bench``.

The register map (``map_file``, default ``msgs_config/bench_modbus.yaml``) says where position,
P1, P2, the optional velocity and the status word are read, and where the valve command and
the amplifier enable word are written; :mod:`ehs_ros.backends.register_map` converts. The
client side of the wire is :mod:`ehs_ros.backends.modbus_link` (functions 3, 4, 16 and 23
framed with ``struct`` on a socket the backend owns, each reply checked against its request,
a read block's reply decoded straight from its bytes): pymodbus's ``ModbusTcpClient`` cost
~2x the CPU per transaction at 500 Hz, and it reopened a connection the backend had just
closed when a thread still held it. pymodbus remains the tests' reference for the frames.

Two threads, two TCP connections (``command_connection: own``, the default). The polling
thread makes and owns the connections; every ``1/poll_rate_hz`` it reads the signals (as few
requests as the map allows), decodes and checks them (:mod:`~ehs_ros.backends.plausibility`)
and stores the reading with its CLOCK_MONOTONIC time (:meth:`ModbusBackend.latest`). The
command thread writes the valve command on the second connection as soon as ``apply`` or
``neutral`` stores one (and again after a poll period without one: the bench's command
watchdog sees a live master), and the enable word when asked. So a read never queues behind
a valve write on the client's side (on one connection, a write whose reply came ~1-2 ms late
delayed the next tick's read: the top cause of late samples at 500 Hz, bench/bench_modbus.py).
``command_connection: shared`` (a device that takes a single client; implied by ``use_fc23``):
one connection, the polling thread writes the command when woken and as keep-alive after a
read. ``apply`` and ``neutral`` only store the command and wake a thread, ``sample`` only
copies the latest reading: the node's periodic thread never waits on the bus.

Phase lock. A loop on a tick grid calls ``sync(first_tick_ns, period_ns)`` (the plant node
does, in real time with ``timing: thread``): the thread then reads once per tick, starting
``poll_lead_s`` (default three quarters of a period) before it, so each tick finds a reading
of its own period, taken a fixed time before it. ``sample`` serves the reading of its tick
(also when the loop runs the tick late); if that is not in yet, it waits for it at most
``late_wait_s`` (default a quarter period) after the tick, then serves the latest reading
anyway and counts a *late sample* (``status()['late_samples']``: every tick served a reading
that is not its own, a reused one included). ``poll_log`` / ``write_log`` hold the timing of
every reading and valve write (``bench/bench_modbus.py`` tells from them why a sample was late). Without ``sync`` the
thread polls on its own grid at ``poll_rate_hz``. Phase-locked with an own command connection,
a backup reader kept on another CPU than the polling thread takes a read the polling thread
has not started ``BACKUP_READ_AFTER_NS`` after its scheduled start (``backup_reader``; see
:meth:`ModbusBackend._start_backup_reader`).

Faults. A request without a reply within ``timeout_s``, a device exception or a dropped
connection, on either connection, is a connection loss: the command is set to neutral (0 V),
both sockets are shut and closed (no late reply can be taken for a new one; a thread blocked
on one wakes), and the polling thread reconnects both with back-off
(``reconnect_min_s`` doubling to ``reconnect_max_s``); the first write after a reconnect is
neutral. ``sample`` serves NaN while there is no reading younger than ``stale_after_s``.
The status word's bits mean what the map declares (``status_bits``: fault, estop, not_ready,
ignore); :meth:`ModbusBackend.take_conditions` hands them to the plant's supervisor, a fault
or e-stop bit seen in any reading since the previous sample included.
``status()`` reports the state and counters (connected, connection_losses, last_error, ...);
the supervisor keeps the plant disarmed until re-armed. ``configure`` fails with BackendError
if no reading arrives within ``connect_timeout_s``; ``activate`` writes the enable word and
fails if that write is not confirmed in the same time.

F_net is not measured (NaN, ``provides_net_force = False``): derivative source ``model`` or
``differentiator``. Without a velocity signal in the map, y_dot is estimated from position
differences (first-order filter, ``velocity_filter_s``).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any
from collections.abc import Mapping

import numpy as np

from ..config import ConfigError
from ..model import M_FNET, M_P1, M_P2, M_V, M_Y, N_MEASUREMENTS
from . import ACTIVE, BackendConfig, BackendError, Option, PlantBackend, Sample, check_options
from .modbus_link import BlockDecoder, ModbusLink
from .plausibility import PlausibilityChecker
from .register_map import DEFAULT_MAP, RegisterMap, load_register_map

if TYPE_CHECKING:
    from ..nodes._realtime import BackupWake

#: Status conditions that latch the plant (ehs_ros.loop.supervisor): kept until taken.
LATCHING_CONDITIONS = ("fault", "estop")
SIGNAL_INDEX = {"position": M_Y, "velocity": M_V, "pressure_a": M_P1, "pressure_b": M_P2}

#: Options that may also be given in the map's ``connection`` section (node parameters win).
CONNECTION_OPTIONS: dict[str, Option] = {
    "host": Option(str, help="bench address"),
    "port": Option(int, minimum=1, maximum=65535, help="Modbus TCP port"),
    "device_id": Option(int, minimum=0, maximum=255, help="Modbus unit id"),
    "timeout_s": Option(float, minimum=0.0, strict=True, maximum=10.0, unit="s", help="reply time-out"),
    "poll_rate_hz": Option(float, minimum=0.0, strict=True, maximum=10000.0, unit="Hz", help="readings per second"),
    "stale_after_s": Option(float, minimum=0.0, strict=True, unit="s", help="older readings are NaN"),
    "reconnect_min_s": Option(float, minimum=0.0, strict=True, unit="s", help="first reconnect wait"),
    "reconnect_max_s": Option(float, minimum=0.0, strict=True, unit="s", help="longest reconnect wait"),
    "connect_timeout_s": Option(float, minimum=0.0, strict=True, unit="s", help="configure/activate wait"),
    "velocity_filter_s": Option(float, minimum=0.0, unit="s", help="y_dot estimate filter (no velocity signal)"),
    "poll_lead_s": Option(float, minimum=0.0, unit="s",
                          help="phase-locked: a read starts this long before each control tick (default: three "
                               "quarters of the control period)"),
    "command_connection": Option(str, choices=("own", "shared"),
                                 help="own (default): the valve command and the enable word go over a second TCP "
                                      "connection, written by a thread of their own, so a read never waits behind "
                                      "a write; shared: one connection for reads and writes (a device that takes "
                                      "a single client; implied by use_fc23)"),
    "use_fc23": Option(bool, help="one Modbus function 23 (read/write multiple registers) per poll: writes the "
                                  "valve command and reads the signals, which must then all lie in one block of "
                                  "holding registers (a PLC that mirrors its inputs there)"),
    "late_wait_s": Option(float, minimum=0.0, unit="s",
                          help="phase-locked: the longest sample() waits after its tick for that tick's reading "
                               "(default: a quarter of the control period)"),
    "backup_reader": Option(bool, help="phase-locked, own command connection, two CPUs or more (default false): a "
                                       "second thread on another CPU than the polling thread takes a read the "
                                       "polling thread has not started 0.2 ms after its scheduled start (its "
                                       "CPU was taken)"),
}
#: Used when neither the options nor the map give a value.
CONNECTION_DEFAULTS = {"host": "127.0.0.1", "port": 502, "device_id": 1, "timeout_s": 0.05, "poll_rate_hz": 500.0,
                       "stale_after_s": 0.02, "reconnect_min_s": 0.05, "reconnect_max_s": 2.0,
                       "connect_timeout_s": 1.0, "velocity_filter_s": 0.005, "poll_lead_s": None,
                       "late_wait_s": None, "use_fc23": False, "command_connection": None, "backup_reader": False}

READING_LOG = 120_000                  # 4 min at 500 Hz
#: Phase-locked defaults, as fractions of the control period: a read starts POLL_LEAD_FRACTION
#: before its tick; sample() waits for it at most LATE_WAIT_FRACTION after the tick. Together one
#: period: a read may be delayed by up to a period less its round trip and still serve its tick
#: (bench/bench_modbus.py: a lead of 0.75 instead of 0.5 cut the fieldbus path's late samples
#: several-fold; docs/bench.md); the reading is then a quarter period older at its tick.
POLL_LEAD_FRACTION = 0.75
LATE_WAIT_FRACTION = 0.25
#: Phase-locked: sample() called at most this fraction of a period before a tick counts as that
#: tick (a periodic thread is never early; this only absorbs clock read-out noise).
TICK_EARLY_FRACTION = 0.05
#: Phase-locked, with the backup reader: it takes a read the polling thread has not started
#: this long after its scheduled start [ns]: above the polling thread's wake-up lateness on a
#: free CPU, well below the ¾ period the lead leaves for the read.
BACKUP_READ_AFTER_NS = 200_000

DISCONNECTED, CONNECTING, CONNECTED = "disconnected", "connecting", "connected"


class Signal:
    """A wake-up for one waiting thread on one lock: :meth:`set` wakes the thread waiting in
    :meth:`wait` (or the next wait returns at once; sets before it coalesce), and a wait that
    returns True has taken the signal. ``threading.Event`` does the same with a Condition run
    in Python (its ``set`` and ``wait`` take and release three locks each, and allocate one),
    on the loop thread's path at every ``apply``: this is one C-level lock operation on each
    side."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()                    # held: not set

    def set(self) -> None:
        try:
            self._lock.release()
        except RuntimeError:                    # already set
            pass

    def wait(self, timeout_s: float) -> bool:
        """Wait until set, at most ``timeout_s``; True (and the signal taken) if it was set."""
        return self._lock.acquire(timeout=max(0.0, timeout_s))

    def clear(self) -> None:
        self._lock.acquire(blocking=False)


def resolve_settings(options: Mapping[str, Any]) -> tuple[RegisterMap, dict[str, Any]]:
    """(register map, connection settings): options over the map's connection section over
    CONNECTION_DEFAULTS, all checked."""
    reg_map = load_register_map(options.get("map_file") or DEFAULT_MAP)
    try:
        from_map = check_options("modbus", CONNECTION_OPTIONS, reg_map.connection)
    except ConfigError as exc:
        raise ConfigError(f"{reg_map.source}: connection: {exc}") from None
    settings: dict[str, Any] = dict(CONNECTION_DEFAULTS)
    settings.update({k: v for k, v in from_map.items() if v is not None})
    settings.update({k: v for k, v in options.items() if k in CONNECTION_OPTIONS and v is not None})
    if settings["reconnect_max_s"] < settings["reconnect_min_s"]:
        raise ConfigError(f"backend 'modbus' option reconnect_max_s={settings['reconnect_max_s']!r}: must be >= "
                          f"reconnect_min_s={settings['reconnect_min_s']!r}")
    return reg_map.with_connection(**settings), settings


class ModbusBackend(PlantBackend):
    """A bench on Modbus TCP; see the module docstring."""

    name = "modbus"
    steppable = False
    provides_net_force = False
    polls_in_thread = True
    OPTIONS = {"map_file": Option(str, DEFAULT_MAP, help="register map YAML (path or name in msgs_config/)"),
               **CONNECTION_OPTIONS}

    @classmethod
    def effective_options(cls, options: Mapping[str, Any], period_s: float) -> dict[str, Any]:
        """The options with the map's connection section and CONNECTION_DEFAULTS filled in,
        and poll_lead_s / late_wait_s from the period (as the backend computes them)."""
        _reg_map, settings = resolve_settings(options)
        out = {"map_file": options.get("map_file") or DEFAULT_MAP, **{key: settings[key] for key in CONNECTION_OPTIONS}}
        if out["poll_lead_s"] is None:
            out["poll_lead_s"] = POLL_LEAD_FRACTION * period_s
        if out["late_wait_s"] is None:
            out["late_wait_s"] = LATE_WAIT_FRACTION * period_s
        return out

    def __init__(self, config: BackendConfig):
        self.config = config
        self.options = self.validate_options(config.options)
        self.map, self.settings = resolve_settings(self.options)
        s = self.settings
        self.where = f"modbus {s['host']}:{s['port']}"
        self._valve = self.map.commands["valve"]
        self._u_min, self._u_max = self._valve.si_limits()
        self._blocks = self.map.read_blocks()
        self._decoders = [BlockDecoder(block, self.map.signals) for block in self._blocks]
        self._fc23 = bool(s["use_fc23"])
        if self._fc23 and [b.table for b in self._blocks] != ["holding"]:
            where = ", ".join(f"{b.table} {b.start}..{b.start + b.count - 1}" for b in self._blocks)
            raise ConfigError(f"backend 'modbus' option use_fc23=true: function 23 reads holding registers, so every "
                              f"signal of {self.map.source} must lie in one block of the holding table (found: "
                              f"{where})")
        connection = s["command_connection"]
        if self._fc23 and connection == "own":
            raise ConfigError("backend 'modbus' option command_connection='own': with use_fc23=true the valve "
                              "command goes with each read (one transaction); allowed with it: shared")
        #: The valve command and enable word have a connection (and a thread) of their own.
        self._own_writer = connection != "shared" and not self._fc23
        self.poll_transactions = 0         # Modbus requests sent by the polling thread (a function 23 counts once)
        self.command_transactions = 0      # ... by the command thread (own command connection)
        self._checker = PlausibilityChecker(self.map.plausibility, period_s=1.0 / s["poll_rate_hz"])
        # Phase lock (sync): reads at tick - lead; sample() waits up to late_wait after its tick.
        period = config.period.tau_s
        lead = POLL_LEAD_FRACTION * period if s["poll_lead_s"] is None else s["poll_lead_s"]
        if not lead < period:
            raise ConfigError(f"backend 'modbus' option poll_lead_s={lead!r}: must be below the control period "
                              f"{period:g} s")
        wait = LATE_WAIT_FRACTION * period if s["late_wait_s"] is None else s["late_wait_s"]
        self._lead_ns, self._late_wait_ns = int(round(lead * 1e9)), int(round(wait * 1e9))
        self._sync: tuple[int, int] | None = None
        self._resync = False
        self._cycle = -1                   # the tick the latest reading was taken for (-1: none, free running)
        self._recent: deque[tuple[int, Sample]] = deque(maxlen=4)   # (tick, reading) of the last phase-locked reads
        self._served_cycle = -1            # the tick of the reading sample() served last
        self._reading = threading.Condition(threading.Lock())   # notified at every new reading
        self.synced_ticks = 0              # sample() calls on the tick grid
        self.late_samples = 0              # ... served an older reading than their tick's (reused)
        self.waited_samples = 0            # ... that waited (at most late_wait) for their tick's reading
        #: The reading the last sample() served (None: it served NaN).
        self.served: Sample | None = None
        self._pending_faults: list[str] = []   # named in the readings since the last take_faults()
        # The status word's conditions (register_map.StatusBit meanings) in the latest reading, and
        # the latching ones (fault, estop) seen in any reading since the last take_conditions().
        self._conditions: dict[str, str] = {}
        self._pending_conditions: dict[str, str] = {}
        self._lock = threading.Lock()
        self._wake = Signal()              # a new command (or enable) to write
        self._poll_wake = Signal()         # own command connection: wakes the polling thread (sync, loss, stop)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: threading.Thread | None = None
        self._client: ModbusLink | None = None      # reads (and, shared, writes)
        self._wclient: ModbusLink | None = None     # own command connection: valve and enable writes
        self._epoch = 0                    # connections made so far (under _lock; a loss of an older one is moot)
        # Shared with the polling thread (under _lock):
        self._latest: Sample | None = None
        self._served_fresh = False
        self._u = 0.0                      # command to write [V]
        self._want_enabled = False
        self._enabled_written: bool | None = None
        self._connection = DISCONNECTED
        self.connection_losses = 0
        self.connects = 0
        self.readings = 0
        self.writes = 0
        self.clamped_commands = 0
        self.invalid_readings = 0
        self.last_error: str | None = None
        self.reconnect_wait_s = 0.0        # the current reconnect back-off (0 while connected)
        self.last_status_word: int | None = None
        self._conditions_word: int | None = None      # the word self._conditions was made from
        self._v_est = 0.0
        self._last_write_ns = 0
        #: (reading time, read round trip) [ns] of the latest readings, for diagnostics and bench/.
        self.reading_log: deque[tuple[int, int]] = deque(maxlen=READING_LOG)
        #: Per reading: (its seq, the tick it was taken for (-1: free running), the start the
        #: schedule asked for, the thread taking it woke for it, request sent, reply decoded [ns],
        #: which thread took it: 0 the polling thread, 1 the backup reader);
        #: per valve write apart from a reading: (request sent, reply) [ns]. For bench/ (where a
        #: reading came late, and why).
        self.poll_log: deque[tuple[int, int, int, int, int, int, int]] = deque(maxlen=READING_LOG)
        self.write_log: deque[tuple[int, int]] = deque(maxlen=READING_LOG)
        self._scheduled_ns = self._woke_ns = 0
        # The backup reader (phase-locked): reads on the read connection, by either thread,
        # under _io, each tick's at most once (_claimed: the last tick whose read was started).
        self._io = threading.Lock()
        self._claimed = -1
        self._backup: threading.Thread | None = None
        self._backup_wake: BackupWake | None = None
        self.backup_reads = 0              # readings taken by the backup reader
        self._prev_y: tuple[int, float] | None = None

    # ================================================================== interface
    def sample(self, t_ns: int, out: np.ndarray) -> None:
        sync = self._sync
        if sync is not None and self._connection == CONNECTED:
            latest = self._reading_for_tick(*sync)
        else:
            latest = self._latest                  # one reference read: atomic
        if (latest is None or self._connection != CONNECTED
                or time.monotonic_ns() - latest.t_mono_ns > self.settings["stale_after_s"] * 1e9):
            out[:] = math.nan
            self._served_fresh = False
            self.served = None
            return
        out[:] = latest.values
        self._served_fresh = True
        self.served = latest

    def latest(self) -> Sample | None:
        return self._latest

    def take_faults(self) -> tuple[str, ...]:
        with self._reading:
            faults, self._pending_faults = tuple(self._pending_faults), []
        return faults

    def take_conditions(self) -> dict[str, str]:
        """The status word's conditions of the latest reading, with a fault or e-stop bit seen
        in any reading since the previous call (a pulse between two samples is not lost)."""
        with self._reading:
            pending, self._pending_conditions = self._pending_conditions, {}
            conditions = self._conditions
        return {**pending, **conditions} if pending else conditions

    def sync(self, first_tick_ns: int, period_ns: int) -> None:
        """Phase-lock the reads to the loop's ticks ``first_tick_ns + k*period_ns``: one read
        per tick, started ``poll_lead_s`` before it; the polling thread reschedules at once."""
        if period_ns <= self._lead_ns:
            raise ConfigError(f"backend 'modbus' option poll_lead_s={self._lead_ns * 1e-9!r}: must be below the "
                              f"control period {period_ns * 1e-9:g} s")
        self._checker.period_ns = int(period_ns)
        first, period = int(first_tick_ns), int(period_ns)
        with self._reading:
            self._sync = (first, period)
            self._resync = True
            self._cycle = self._served_cycle = -1
            self._recent.clear()
            latest = self._latest
            if latest is not None and first - period < latest.t_mono_ns <= first:
                # taken in the period before the first tick (after the tick before it would be):
                # the first tick's own reading (else the first tick, often right after sync,
                # always waited for a read of its own and was late)
                self._cycle = 0
                self._recent.append((0, latest))
        self._start_backup_reader()
        self._wake_poller()

    def _start_backup_reader(self) -> None:
        """Phase-locked with an own command connection on two CPUs or more (``backup_reader``):
        the backup reader, started here (it inherits the caller's scheduling policy: the
        loop's), kept on another CPU than the polling thread and woken only when the polling
        thread has not started a read in time (:class:`~ehs_ros.nodes._realtime.BackupWake`,
        :meth:`_backup_loop`). Why: this project's VM runs a
        kernel without preemption (``PREEMPT_NONE``) that wakes a SCHED_FIFO thread on the CPU
        it last ran on when a normal task runs there, even while that task stays in the kernel
        for milliseconds (the DAMON ``kdamond`` thread), and the other CPU idles: the polling
        thread then wakes late (``bench/bench_modbus.py``, cause ``poll_late``; docs/bench.md)."""
        from ..nodes._realtime import BackupWake, backup_cpus

        cpus = backup_cpus()
        if (not self._own_writer or not self.settings["backup_reader"] or cpus is None
                or (self._backup is not None and self._backup.is_alive())):
            return
        # (the polling thread on the last CPU, the loop's PeriodicThread on the first)
        self._backup_wake = BackupWake(cpus, main_cpu=cpus[-1])
        thread = self._thread
        if thread is not None and thread.native_id is not None:
            self._backup_wake.pin_main(thread.native_id)
        self._backup_wake.arm(1)                        # at once: it looks for the first read due
        self._backup = threading.Thread(target=self._backup_loop, name="ehs-modbus-backup-read", daemon=True)
        self._backup.start()

    def _wake_poller(self) -> None:
        (self._poll_wake if self._own_writer else self._wake).set()

    def _reading_for_tick(self, first_ns: int, period_ns: int) -> Sample | None:
        """The reading taken for the tick being served, waiting for it until late_wait after
        the tick (at most late_wait from now); else the latest one (a late sample, counted).
        The tick served is the last grid tick at or before now (a periodic thread calls at its
        deadline or after it, never before; TICK_EARLY_FRACTION of a period of tolerance), and
        at least the one after the tick of the reading served last (so a reading is never
        served twice without being counted). A tick run late, after the next tick's reading
        came in, is still served its own reading (kept for the last few ticks), so that the
        next tick has its own too: each tick, the sample of its period."""
        now = time.monotonic_ns()
        k = max((now - first_ns + int(period_ns * TICK_EARLY_FRACTION)) // period_ns, self._served_cycle + 1)
        self.synced_ticks += 1
        if self._cycle < k:
            deadline = min(first_ns + k * period_ns, now) + self._late_wait_ns
            with self._reading:
                while self._cycle < k and self._connection == CONNECTED:
                    remaining = deadline - time.monotonic_ns()
                    if remaining <= 0:
                        break
                    self._reading.wait(remaining * 1e-9)
            if self._cycle >= k:
                self.waited_samples += 1
        with self._reading:
            latest, cycle = self._latest, self._cycle
            if cycle > k:                               # a later tick's reading is in: serve this tick's own
                own = next((r for c, r in self._recent if c == k), None)
                if own is not None:
                    latest, cycle = own, k
        if cycle < k:
            self.late_samples += 1
        self._served_cycle = max(self._served_cycle, cycle)
        return latest

    @property
    def connected(self) -> bool:
        return self._connection == CONNECTED

    @property
    def fresh(self) -> bool:
        return self._served_fresh

    def apply(self, t_ns: int, u_V: float) -> None:
        u = float(u_V)
        if not math.isfinite(u):
            raise ValueError(f"valve command u={u_V!r} V at t={t_ns} ns: must be finite")
        if self._lifecycle != ACTIVE:
            raise BackendError(f"{self.where}: valve command refused: backend is {self._lifecycle}, not active")
        if not self._u_min <= u <= self._u_max:
            self.clamped_commands += 1
            u = min(max(u, self._u_min), self._u_max)
        with self._lock:
            self._u = u
        self._wake.set()

    def neutral(self, t_ns: int | None = None) -> None:
        try:
            with self._lock:
                self._u = 0.0
            self._wake.set()
        except Exception:  # noqa: BLE001 - never raises
            pass

    # ================================================================== life cycle
    def _start_writer(self) -> None:
        self._writer = threading.Thread(target=self._write_loop, name="ehs-modbus-command", daemon=True)
        self._writer.start()

    def on_configure(self) -> None:
        self._stop.clear()
        if self._own_writer:
            self._start_writer()
        self._thread = threading.Thread(target=self._poll_loop, name="ehs-modbus-poll", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.settings["connect_timeout_s"]
        while self._connection != CONNECTED:
            if time.monotonic() > deadline or not self._thread.is_alive():
                why = self.last_error or "no reply"
                self._stop_thread()
                raise BackendError(f"{self.where}: no reading within connect_timeout_s = "
                                   f"{self.settings['connect_timeout_s']:g} s ({why})")
            time.sleep(0.002)

    def on_activate(self) -> None:
        self._set_enable(True)

    def on_deactivate(self) -> None:
        self._set_enable(False)

    def on_cleanup(self) -> None:
        self._stop_thread()

    def on_error(self, exc: BaseException) -> None:
        self._stop_thread()

    def _set_enable(self, enabled: bool) -> None:
        if "enable" not in self.map.commands:
            return
        with self._lock:
            self._want_enabled = enabled
            self._enabled_written = None
        self._wake.set()
        deadline = time.monotonic() + self.settings["connect_timeout_s"]
        while self._enabled_written is not enabled:
            if time.monotonic() > deadline:
                raise BackendError(f"{self.where}: enable word {'on' if enabled else 'off'} not confirmed within "
                                   f"{self.settings['connect_timeout_s']:g} s ({self.last_error or 'no reply'})")
            time.sleep(0.002)

    def _stop_thread(self) -> None:
        self._stop.set()
        self._wake.set()
        self._poll_wake.set()
        backup, self._backup = self._backup, None
        if self._backup_wake is not None:
            self._backup_wake.arm(1)            # it sees the stop at once
        if backup is not None and backup is not threading.current_thread():
            backup.join(timeout=5.0)            # before the connections close: it reads on one
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)      # it joins the command thread, then leaves the valve neutral
        self._thread = None
        self._stop_writer()

    def _stop_writer(self) -> None:
        writer = self._writer
        if writer is not None and writer is not threading.current_thread():
            writer.join(timeout=5.0)
            self._writer = None

    # ================================================================== reporting
    @classmethod
    def pressure_tolerance_Pa(cls, options: Mapping[str, Any]) -> float:
        """The larger of the two pressure transducers' tolerance in the register map (the
        map's ``accuracy`` plus one count)."""
        reg_map, _ = resolve_settings(cls.validate_options(options))
        return max(reg_map.signals[name].tolerance() for name in ("pressure_a", "pressure_b"))

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "map_file": self.map.source, "provides_net_force": False,
                "velocity": "measured" if "velocity" in self.map.signals else "estimated",
                "valve_limits_V": [self._u_min, self._u_max],
                "poll_lead_s": self._lead_ns * 1e-9, "late_wait_s": self._late_wait_ns * 1e-9,
                "use_fc23": self._fc23, "command_connection": "own" if self._own_writer else "shared",
                **{k: self.settings[k] for k in ("host", "port", "device_id", "timeout_s", "poll_rate_hz",
                                                 "stale_after_s", "reconnect_min_s", "reconnect_max_s")}}

    def status(self) -> dict[str, Any]:
        latest = self._latest
        age = None if latest is None else (time.monotonic_ns() - latest.t_mono_ns) * 1e-9
        return {"backend": self.name, "state": self._lifecycle, "connection": self._connection,
                "connected": self._connection == CONNECTED, "connection_losses": self.connection_losses,
                "connects": self.connects, "reconnect_wait_s": self.reconnect_wait_s, "readings": self.readings,
                "writes": self.writes, "transactions": self.transactions,
                "poll_transactions": self.poll_transactions, "command_transactions": self.command_transactions,
                "phase_locked": self._sync is not None,
                "synced_ticks": self.synced_ticks,
                "late_samples": self.late_samples, "waited_samples": self.waited_samples,
                "backup_reads": self.backup_reads,
                "reading_age_s": age, "last_error": self.last_error, "status_word": self.last_status_word,
                "bench_ready": self._bit("ready"), "bench_fault": self._bit("fault"),
                "bench_watchdog": self._bit("watchdog"), "bench_conditions": dict(self._conditions),
                "clamped_commands": self.clamped_commands,
                "invalid_readings": self.invalid_readings, "sensor_faults": dict(self._checker.counts),
                "last_faults": list(latest.faults) if latest is not None else []}

    def _bit(self, name: str) -> bool | None:
        mask = self.map.status_mask(name)
        if not mask or self.last_status_word is None:
            return None
        return bool(self.last_status_word & mask)

    # ================================================================== polling thread
    def _open(self) -> ModbusLink:
        """A new connection to the device (TCP_NODELAY: request and reply are one segment
        each, sent at once, never batched)."""
        s = self.settings
        return ModbusLink(s["host"], s["port"], s["timeout_s"], s["device_id"])

    def _connect(self) -> int:
        """Open the connection(s): reads, and with an own command connection the second one
        (both or neither). Returns the new connection epoch."""
        client = self._open()
        wclient = None
        if self._own_writer:
            try:
                wclient = self._open()
            except Exception as exc:  # noqa: BLE001 - re-raised with the reason
                client.close()
                raise ConnectionError(f"the second connection (valve commands) failed, the first was taken: {exc}; "
                                      f"a device that takes a single client needs command_connection: shared") \
                    from None
        with self._lock:
            self._epoch += 1
            self._client, self._wclient = client, wclient
            return self._epoch

    def _drop(self, exc: BaseException, epoch: int | None = None) -> None:
        """A connection loss (of either connection): neutral requested, both connections shut
        (a thread blocked on one wakes with an error), the polling thread reconnects. A failure
        seen on an older connection (``epoch``) than the current one is moot."""
        with self._lock:
            if epoch is not None and epoch != self._epoch:
                return
            self._epoch += 1
            # Order for status() readers: the error, then the state, then the counter.
            self.last_error = f"{type(exc).__name__}: {exc}"
            self._u = 0.0                               # neutral requested
            was = self._connection
            self._connection = DISCONNECTED
            self._enabled_written = None
            clients, self._client, self._wclient = (self._client, self._wclient), None, None
        if was == CONNECTED:
            self.connection_losses += 1
        for client in clients:
            if client is None:
                continue
            client.shutdown()
            try:
                client.close()
            except OSError:
                pass
        self._poll_wake.set()

    def _poll_loop(self) -> None:
        s = self.settings
        free_period_ns = int(1e9 / s["poll_rate_hz"])
        period_ns = free_period_ns
        backoff = s["reconnect_min_s"]
        next_ns = time.monotonic_ns()
        cycle = -1                                      # the tick the next read is for (phase-locked)
        epoch = 0
        wake = self._poll_wake if self._own_writer else self._wake
        while not self._stop.is_set():
            if self._own_writer and not (self._writer is not None and self._writer.is_alive()):
                if self._stop.is_set():                 # it ended because we stop (set before it ends)
                    break
                # The command thread ended (it never should): no command reaches the bench, so
                # this is a connection loss like any other, and a new command thread takes over.
                if self._client is not None:
                    self._drop(BackendError(f"{self.where}: the command thread ended"), epoch)
                self._start_writer()
            if self._client is None:
                try:
                    epoch = self._connect()
                except Exception as exc:  # noqa: BLE001
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    self.reconnect_wait_s = backoff
                    self._stop.wait(backoff)
                    backoff = min(2 * backoff, s["reconnect_max_s"])
                    continue
                self._checker.reset()
                self._prev_y = None
                with self._reading:
                    self._pending_faults.clear()        # of the old connection: it was lost anyway
                    self._conditions = {}               # unknown until a reading of the new one
                with self._lock:
                    self._u = 0.0                       # the first write after a (re)connect is neutral
                    self._connection = CONNECTING
                next_ns = self._scheduled_ns = self._woke_ns = time.monotonic_ns()
                cycle = self._tick_ahead(next_ns)
                with self._io:
                    self._claimed = -1                  # ticks of the new connection
            # This connection's state (DISCONNECTED: lost meanwhile, by the command thread).
            with self._lock:
                state = self._connection if epoch == self._epoch else DISCONNECTED
            try:
                if not self._read_claimed(cycle):       # the backup reader took this tick's read
                    cycle = max(cycle, self._claimed)
                if state == CONNECTING:                 # the first write (neutral), from this thread
                    self._write_once(self._wclient if self._own_writer else self._client, epoch)
                elif not self._own_writer and time.monotonic_ns() - self._last_write_ns > period_ns:
                    self._write_once(self._client, epoch)   # the bench watchdog's keep-alive
            except Exception as exc:  # noqa: BLE001 - any bus failure is a connection loss
                self._drop(exc, epoch)
                if state == CONNECTING:                 # accepted, then nothing: back off as for a refusal
                    self.reconnect_wait_s = backoff
                    self._stop.wait(backoff)
                    backoff = min(2 * backoff, s["reconnect_max_s"])
                continue
            if state == CONNECTING:
                # Connected only if this connection was not lost meanwhile (the command thread
                # saw a failure on its connection): a connection lost before it was up is no
                # connect (it used to be counted, and the reconnect counted again). Counters
                # first: status() readers that see "connected" see them.
                with self._lock:
                    made = epoch == self._epoch
                    if made:
                        self.connects += 1
                        self.reconnect_wait_s = 0.0
                        self._connection = CONNECTED
                if not made:
                    continue                            # reconnect
                backoff = s["reconnect_min_s"]
                self._wake.set()                        # the command thread: write the latest command now
            elif state != CONNECTED:
                continue                                # lost meanwhile: reconnect
            now = time.monotonic_ns()
            sync = self._sync
            if sync is not None:                        # the next tick not yet passed, after this one
                period_ns = sync[1]
                cycle = max(cycle + 1, self._tick_ahead(now))
                next_ns = sync[0] + cycle * period_ns - self._lead_ns
            else:
                period_ns = free_period_ns
                next_ns += period_ns
                if next_ns < now - period_ns:           # fell behind (host stall): restart the grid
                    next_ns = now
            # Wait for the next poll; shared, a new command wakes the thread to write it at once.
            while not self._stop.is_set():
                if self._resync:                        # sync() was called: read for the next tick
                    with self._reading:
                        self._resync = False
                        assert self._sync is not None           # sync() sets it with _resync
                        first, period_ns = self._sync
                    cycle = self._tick_ahead(time.monotonic_ns())
                    next_ns = first + cycle * period_ns - self._lead_ns
                now = time.monotonic_ns()
                remaining = (next_ns - now) * 1e-9
                if remaining <= 0:
                    self._scheduled_ns, self._woke_ns = next_ns, now
                    break
                if wake.wait(remaining):                # (the wake-up taken)
                    if self._own_writer:                # sync, stop, or a loss seen by the command thread
                        if self._client is None:
                            break
                        continue
                    if self._fc23 and self._enabled_written is self._want_enabled:
                        continue                        # the command goes with the next read (function 23)
                    try:
                        self._write_once(self._client, epoch)
                    except Exception as exc:  # noqa: BLE001
                        self._drop(exc, epoch)
                        break
        self._stop_writer()
        self._close_client()

    def _write_loop(self) -> None:
        """The command thread (own command connection): writes the valve command at once when
        a new one comes (``apply``/``neutral`` wake it), the enable word when asked, and the
        command again when none came for a poll period (the bench watchdog's keep-alive).
        Writes only while connected: the polling thread writes the first command (neutral)
        after a (re)connect itself; a failed write is a connection loss (:meth:`_drop`)."""
        while not self._stop.is_set():
            sync = self._sync
            keep_alive_s = (sync[1] if sync is not None else 1e9 / self.settings["poll_rate_hz"]) * 1e-9
            self._wake.wait(keep_alive_s)               # (taken: a newer command wakes it again)
            if self._stop.is_set():
                break
            with self._lock:
                epoch, client = self._epoch, self._wclient
                live = self._connection == CONNECTED
            if not live or client is None:
                continue
            try:
                self._write_once(client, epoch)
            except Exception as exc:  # noqa: BLE001 - any bus failure is a connection loss
                self._drop(exc, epoch)

    def _tick_ahead(self, now_ns: int) -> int:
        """Phase-locked: the index of the first tick at or after now_ns; -1 when free running."""
        sync = self._sync
        if sync is None:
            return -1
        first, period = sync
        return max(0, -(-(now_ns - first) // period))

    def _close_client(self) -> None:
        with self._lock:
            clients, self._client, self._wclient = [c for c in (self._wclient, self._client) if c is not None], \
                None, None
            self._epoch += 1
        neutral_left = False
        for client in clients:
            if not neutral_left:
                try:                                    # leave the valve neutral and disabled
                    regs, _ = self._valve.encode(0.0)
                    client.write_registers(self._valve.address, regs)
                    if "enable" in self.map.commands:
                        f = self.map.commands["enable"]
                        client.write_registers(f.address, f.raw_to_registers(self.map.enable_off))
                    neutral_left = True
                except Exception:  # noqa: BLE001 - the other connection, if any, tries
                    pass
            client.close()
        with self._lock:
            self._connection = DISCONNECTED

    @property
    def transactions(self) -> int:
        """Modbus requests sent on both connections (a function 23 counts once)."""
        return self.poll_transactions + self.command_transactions

    def _write_request(self, client: ModbusLink, address: int, registers: list[int]) -> None:
        """A register write (function 16) on ``client``, counted for its connection."""
        if self._own_writer:
            self.command_transactions += 1
        else:
            self.poll_transactions += 1
        client.write_registers(address, registers)

    def _read_claimed(self, cycle: int) -> bool:
        """The polling thread's read for ``cycle`` (the tick it is for; -1 free running),
        unless the backup reader took it (then False). Claiming a tick arms the backup reader
        for the next one; after the read, the backup is moved off this thread's CPU if it is on
        it (:meth:`~ehs_ros.nodes._realtime.BackupWake.follow`)."""
        wake = self._backup_wake
        with self._io:
            if cycle >= 0:
                if cycle <= self._claimed:
                    return False
                self._claimed = cycle
                sync = self._sync
                if wake is not None and sync is not None:
                    # before the read (which takes longer than the backup's margin, so after it
                    # would be too late: the backup would wake at every read); a timer system
                    # call, small against the ¾ period a read has
                    wake.arm(sync[0] + (cycle + 1) * sync[1] - self._lead_ns + BACKUP_READ_AFTER_NS)
            self._read_once(cycle, self._scheduled_ns, self._woke_ns)
        if wake is not None:
            wake.follow()
        return True

    def _backup_loop(self) -> None:
        """The backup reader (:meth:`~ehs_ros.nodes._realtime.BackupWake.serve`): woken (its
        timer, which the polling thread re-arms as it claims each tick's read) when the
        polling thread has not started the next read BACKUP_READ_AFTER_NS after its scheduled
        start; it takes the read if none is in flight and it can still serve its tick. A
        failure is a connection loss like the polling thread's."""
        wake = self._backup_wake
        assert wake is not None
        wake.serve(self._stop.is_set, self._backup_turn)

    def _backup_turn(self) -> None:
        """One wake-up of the backup reader: take the read due, or re-arm for it."""
        wake = self._backup_wake
        assert wake is not None
        sync = self._sync
        now = time.monotonic_ns()
        if sync is None or self._connection != CONNECTED:
            wake.arm(now + 10_000_000)                  # look again in 10 ms
            return
        first, period = sync
        cycle = max(self._claimed + 1, self._tick_ahead(now - self._late_wait_ns))
        due = first + cycle * period - self._lead_ns + BACKUP_READ_AFTER_NS
        if now < due:
            wake.arm(due)
            return
        if not self._io.acquire(blocking=False):
            wake.arm(now + BACKUP_READ_AFTER_NS)        # a read in flight (late): look again soon
            return
        try:
            with self._lock:
                epoch, live = self._epoch, self._connection == CONNECTED and self._client is not None
            if self._claimed >= cycle or not live or self._sync != sync or self._stop.is_set():
                wake.arm(now)                           # moved on meanwhile: look again
                return
            self._claimed = cycle
            wake.arm(due + period)
            try:
                self._read_once(cycle, due - BACKUP_READ_AFTER_NS, now, by=1)
                self.backup_reads += 1
            except Exception as exc:  # noqa: BLE001 - any bus failure is a connection loss
                self._drop(exc, epoch)
        finally:
            self._io.release()

    def _read_once(self, cycle: int = -1, scheduled_ns: int = 0, woke_ns: int = 0, by: int = 0) -> None:
        client = self._client
        if client is None:
            raise BackendError(f"{self.where}: not connected")
        fc23 = self._fc23 and self._enabled_written is self._want_enabled    # an enable change: written apart
        if fc23:
            with self._lock:
                u = self._u
            written, _ = self._valve.encode(u)
        replies: list[bytes] = []
        t0 = time.monotonic_ns()
        for block in self._blocks:
            self.poll_transactions += 1
            if fc23:                                    # write the command, then read, in one transaction
                replies.append(client.read_write_registers(block.start, block.count, self._valve.address, written))
            else:
                replies.append(client.read_registers(block.table, block.start, block.count))
        t1 = time.monotonic_ns()
        if fc23:
            self._last_write_ns = t1
            self.writes += 1
        t_ns = (t0 + t1) // 2
        si: dict[str, float] = {}
        raw: dict[str, bytes] = {}
        invalid: list[str] = []
        for decoder, data in zip(self._decoders, replies):
            decoder.decode(data, si, raw, invalid)
        status = si.pop("status", None)
        conditions = self._conditions
        if status is not None:
            word = self.last_status_word = int(status)
            if word != self._conditions_word:
                self._conditions_word = word
                conditions = self.map.status_conditions(word)
        faults = [f"{name} out of range" for name in invalid]
        self.invalid_readings += len(invalid)
        values = np.full(N_MEASUREMENTS, math.nan)
        for name, value in si.items():
            values[SIGNAL_INDEX[name]] = value
        if "velocity" not in self.map.signals:
            values[M_V] = self._estimate_velocity(t_ns, values[M_Y])
        faults.extend(self._checker.check(t_ns, si, raw, (t0, t1)))
        values[M_FNET] = math.nan
        sync = self._sync
        if cycle < 0 and sync is not None:              # free running when sync() came
            k = max(0, -(-(t_ns - sync[0]) // sync[1]))  # the tick at or after the reading
            if t_ns > sync[0] + (k - 1) * sync[1] and k > self._claimed:
                cycle = self._claimed = k               # taken in that tick's period: its own (under _io)
        self.readings += 1
        self.reading_log.append((t_ns, t1 - t0))
        self.poll_log.append((self.readings, cycle, scheduled_ns or t0, woke_ns or t0, t0, t1, by))
        with self._reading:
            self._latest = Sample(t_mono_ns=t_ns, values=values, seq=self.readings, faults=tuple(faults))
            if cycle >= 0 or self._sync is None:        # (an older free-running one does not undo a tick's)
                self._cycle = cycle
            if cycle >= 0:
                self._recent.append((cycle, self._latest))
            for fault in faults:
                if fault not in self._pending_faults:
                    self._pending_faults.append(fault)
            self._conditions = conditions
            for meaning in LATCHING_CONDITIONS:
                if meaning in conditions:
                    self._pending_conditions[meaning] = conditions[meaning]
            self._reading.notify_all()

    def _estimate_velocity(self, t_ns: int, y: float) -> float:
        if not math.isfinite(y):
            self._prev_y = None
            return math.nan
        prev, self._prev_y = self._prev_y, (t_ns, y)
        if prev is None:
            return self._v_est if math.isfinite(self._v_est) else 0.0
        dt = (t_ns - prev[0]) * 1e-9
        if dt <= 0:
            return self._v_est
        tf = self.settings["velocity_filter_s"]
        self._v_est += dt / (tf + dt) * ((y - prev[1]) / dt - self._v_est)
        return self._v_est

    def _write_once(self, client: ModbusLink | None, epoch: int) -> None:
        """Write the command (after the enable word, if that is to change) on ``client``, the
        connection of ``epoch``."""
        if client is None:
            return
        with self._lock:
            u = self._u
            want = self._want_enabled
            enabled_written = self._enabled_written
        if "enable" in self.map.commands and enabled_written is not want:
            f = self.map.commands["enable"]
            # Valve neutral before the amplifier goes on or off; confirmed only after both.
            self._write_request(client, self._valve.address, self._valve.encode(0.0)[0])
            raw = self.map.enable_on if want else self.map.enable_off
            self._write_request(client, f.address, f.raw_to_registers(raw))
            if not want:
                u = 0.0
            with self._lock:
                if epoch == self._epoch:                # not for a connection lost meanwhile
                    self._enabled_written = want
        regs, _ = self._valve.encode(u)
        t0 = time.monotonic_ns()
        self._write_request(client, self._valve.address, regs)
        self._last_write_ns = t1 = time.monotonic_ns()
        self.write_log.append((t0, t1))
        self.writes += 1
