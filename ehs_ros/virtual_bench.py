"""The virtual bench: a Modbus TCP server with the simulated cylinder behind it.

``ehs-ros virtual-bench`` serves the register map (``msgs_config/bench_modbus.yaml``) on
loopback, so that the whole hardware-in-the-loop path, fieldbus included, runs without
hardware. The cylinder is the core model (:func:`ehs_ros.model.plant_advance` /
:func:`~ehs_ros.model.plant_measure`) integrated in wall-clock time (CLOCK_MONOTONIC): at
every request and at ``tick_hz`` while none comes, the state is advanced from the last time to now
with the valve command held, RK4 substeps of at most ``max_substep_s``. The valve acts only
while the enable word holds ``enabled``; the bench's own watchdog puts it neutral when no
valve write came for ``watchdog_s`` (status bit ``watchdog``) until the next write.

Faults, injected on request (:meth:`VirtualBench.inject`, the JSON-lines control port, or
``--fault`` on the command line; each for ``duration_s``, or until cleared when omitted):

- ``drop``: close every client connection at once; for the duration new ones are closed too;
- ``silence``: stop answering (requests are read, no reply is sent until the fault ends);
- ``delay`` (value = seconds): every reply waits that long;
- ``freeze`` (signal): the signal's registers stop updating (a stuck sensor);
- ``spike`` (signal, value = SI offset): the value is added to the signal's reading, for
  ``reads`` readings (default 1) or for the duration;
- ``fault``: the bench's fault bit (a pump or amplifier fault): valve neutral while it lasts;
- ``estop``: the bench's e-stop bit (e-stop pressed): valve neutral while it lasts.

Control port: one JSON object per line, one JSON reply per line, e.g.
``{"inject": "freeze", "signal": "pressure_a", "duration_s": 2}``, ``{"clear": "freeze"}``,
``{"clear": "all"}``, ``{"status": true}``, ``{"timing_log": true}`` (each recent request's
arrival and reply times, :class:`ServerTiming`).

The server (:mod:`ehs_ros.modbus_server`) is this project's own, not pymodbus's: a thread per
client connection on a blocking socket (TCP_NODELAY) and a struct codec for the functions the
map uses (3, 4, 6, 16, 23; a Modbus exception reply for anything else): it costs a fraction of
pymodbus's asyncio server's CPU per request (docs/lab/2026-12-15-code-timings.md), and each
microsecond is exposure to the host's stalls at 500 Hz. The tests drive it with pymodbus's
client as well as with the backend's own.

ROS-free. :class:`BenchModel` is the I/O-free core (model, registers, faults), unit-testable
without sockets; :class:`VirtualBench` puts it, under a lock, behind the server's connection
threads, a control-port thread per client and an integration-tick thread (:meth:`VirtualBench.start`:
daemon threads of this process, all at the scheduling of the thread that starts them).
"""

from __future__ import annotations

import gc
import json
import math
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .backends.register_map import TYPES, Field, RegisterMap, load_register_map
from .config import ConfigError
from .model import M_P1, M_P2, M_V, M_Y, N_MEASUREMENTS, PlantParameters, new_cache, plant_advance, plant_measure
from .modbus_server import GATEWAY_TARGET_FAILED, Connection, ModbusTcpServer, exception_pdu, serve_pdu

FAULTS = ("drop", "silence", "delay", "freeze", "spike", "fault", "estop")
SIGNAL_INDEX = {"position": M_Y, "velocity": M_V, "pressure_a": M_P1, "pressure_b": M_P2}
#: While clients send requests, the integration tick only measures the event loop's lag, this often [s].
BUSY_TICK_S = 0.01
#: Longest span integrated in one go [s]: after a host stall, the model catches up at most this
#: much (the rest of the stall is skipped, as a real bench would not have stalled).
MAX_CATCH_UP_S = 0.5


@dataclass
class Fault:
    kind: str
    until_ns: int | None            # None: until cleared
    signal: str | None = None
    value: float | None = None
    reads: int | None = None        # spike: readings left

    def active(self, now_ns: int) -> bool:
        return (self.until_ns is None or now_ns < self.until_ns) and (self.reads is None or self.reads > 0)

    def describe(self, now_ns: int) -> dict[str, Any]:
        left = None if self.until_ns is None else max(0.0, (self.until_ns - now_ns) * 1e-9)
        return {"kind": self.kind, "signal": self.signal, "value": self.value, "remaining_s": left,
                "reads": self.reads}


def check_fault(reg_map: RegisterMap, kind: str, signal: str | None = None, value: float | None = None,
                duration_s: float | None = None, reads: int | None = None) -> None:
    """Refuse an ill-formed fault request with the reason (ConfigError)."""
    if kind not in FAULTS:
        raise ConfigError(f"fault {kind!r} unknown; allowed: {', '.join(FAULTS)}")
    if duration_s is not None and not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s)
                                       and duration_s >= 0):
        raise ConfigError(f"fault {kind}: duration_s={duration_s!r} must be a number >= 0")
    if kind in ("freeze", "spike"):
        if signal not in reg_map.signals or signal == "status":
            allowed = ", ".join(s for s in reg_map.signals if s != "status")
            raise ConfigError(f"fault {kind}: signal={signal!r} unknown; allowed: {allowed}")
    elif signal is not None:
        raise ConfigError(f"fault {kind}: takes no signal (got {signal!r})")
    if kind in ("spike", "delay"):
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
            raise ConfigError(f"fault {kind}: value={value!r} must be a finite number"
                              + (" [s]" if kind == "delay" else " (SI offset added to the reading)"))
        if kind == "delay" and value < 0:
            raise ConfigError(f"fault delay: value={value!r} must be >= 0 [s]")
    elif value is not None:
        raise ConfigError(f"fault {kind}: takes no value (got {value!r})")
    if reads is not None and (kind != "spike" or isinstance(reads, bool) or not isinstance(reads, int) or reads < 1):
        raise ConfigError(f"fault {kind}: reads={reads!r}: only a spike takes reads, a whole number >= 1")


def signal_encoder(f: Field, raw: bool = False) -> Callable[[float], list[int]]:
    """``f.encode(value, within_limits=False)[0]`` (``raw``: ``f.raw_to_registers(value)``) as
    one closure over precomputed struct formats: the same registers at a quarter of the cost
    (the refresh of every request encodes every signal)."""
    code, count, lo, hi = TYPES[f.type]
    pack = struct.Struct(">" + code).pack
    unpack = struct.Struct(("<" if f.byte_order == "little" else ">") + "H" * count).unpack
    reverse = f.word_order == "little" and count > 1
    offset, scale, is_float = f.offset, f.scale, code == "f"

    def encode_raw(value: float) -> list[int]:
        words = list(unpack(pack(value if is_float else int(value))))
        if reverse:
            words.reverse()
        return words

    if raw:
        return encode_raw

    def encode(value: float) -> list[int]:
        if not math.isfinite(value):
            return f.encode(value, within_limits=False)[0]      # refuses it (ValueError)
        raw_value = (value - offset) / scale
        if not is_float:
            raw_value = float(round(raw_value))
        return encode_raw(min(max(raw_value, lo), hi))

    return encode


class BenchModel:
    """The simulated bench behind the registers: plant state in wall-clock time, the register
    images, the enable word, the watchdog and the faults. Not thread-safe (VirtualBench locks it)."""

    def __init__(self, reg_map: RegisterMap, plant: PlantParameters, *, max_substep_s: float = 1e-5,
                 watchdog_s: float = 0.1, noise_counts: float = 0.0, seed: int | None = None,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.map = reg_map
        self.plant = plant
        self._p = plant.packed()
        self.x = plant.initial_state()
        self._cache = new_cache()
        self.meas = np.zeros(N_MEASUREMENTS)
        self.max_substep_s = float(max_substep_s)
        self.watchdog_ns = int(watchdog_s * 1e9)
        self.clock = clock
        self.noise_counts = float(noise_counts)
        self._rng = np.random.default_rng(seed)
        self.t0_ns = clock()
        self._t_ns = self.t0_ns
        self.command_V = 0.0                 # decoded valve register
        self.enabled = "enable" not in reg_map.commands   # no enable word: always enabled
        self.last_write_ns: int | None = None
        self.faults: list[Fault] = []
        self.requests = 0
        self.writes = 0
        self.size = {t: 1 + max([f.address + f.count - 1 for f in (*reg_map.signals.values(),
                                                                    *reg_map.commands.values())
                                 if f.table == t] or [0]) for t in ("holding", "input")}
        self.images = {t: [0] * n for t, n in self.size.items()}
        for f in reg_map.commands.values():
            value = reg_map.enable_off if f.name == "enable" else 0.0
            regs, _ = f.encode(value)
            self._put(f, regs)
        self._frozen: dict[str, list[int]] = {}
        # (name, field, measurement index or -1 for the status word, encoder, image, first, end)
        self._signal_slots = [(name, f, SIGNAL_INDEX.get(name, -1), signal_encoder(f, raw=name == "status"),
                               self.images[f.table], f.address, f.address + f.count)
                              for name, f in reg_map.signals.items()]
        self._ready_mask, self._fault_mask, self._watchdog_mask, self._estop_mask = (
            reg_map.status_mask(bit) for bit in ("ready", "fault", "watchdog", "estop"))
        # Compile (or load) the integrator now, on a copy: else the first request after the
        # start waits for it (0.3-3 s, a connect time-out on a loaded machine).
        plant_advance(0.0, 1e-6, self.x.copy(), 0.0, 1, self._p, new_cache())
        self.refresh()

    # ------------------------------------------------------------------ model
    @property
    def valve_V(self) -> float:
        """The voltage acting on the valve: the command while enabled, not tripped, no fault."""
        return self.command_V if self.valve_live() else 0.0

    def valve_live(self, now_ns: int | None = None) -> bool:
        now = self.clock() if now_ns is None else now_ns
        return (self.enabled and not self.watchdog_tripped(now) and not self.fault_active("fault", now)
                and not self.fault_active("estop", now))

    def watchdog_tripped(self, now_ns: int) -> bool:
        if not self.watchdog_ns:
            return False
        since = self.last_write_ns if self.last_write_ns is not None else self.t0_ns
        return self.enabled and now_ns - since > self.watchdog_ns

    def advance(self, now_ns: int | None = None) -> None:
        """Integrate from the last time to now with the valve voltage then acting."""
        now = self.clock() if now_ns is None else now_ns
        span = now - self._t_ns
        if span <= 0:
            return
        u = self.command_V if self.valve_live(self._t_ns) else 0.0
        span_s = min(span * 1e-9, MAX_CATCH_UP_S)
        t0 = (self._t_ns - self.t0_ns) * 1e-9
        n = max(1, int(math.ceil(span_s / self.max_substep_s - 1e-9)))
        plant_advance(t0, t0 + span_s, self.x, u, n, self._p, self._cache)
        self._t_ns = now

    def refresh(self, now_ns: int | None = None) -> None:
        """Advance to now and write the signals (with their faults) into the register images."""
        now = self.clock() if now_ns is None else now_ns
        self.advance(now)
        plant_measure((self._t_ns - self.t0_ns) * 1e-9, self.x, self._p, self.meas, self._cache)
        faults = self._live(now)
        meas, noise = self.meas, self.noise_counts
        for name, f, index, encode, image, lo, hi in self._signal_slots:
            if index < 0:                                  # the status word
                image[lo:hi] = encode(self._status_word(now, faults))
                continue
            value = float(meas[index])
            if noise and f.type != "float32":
                value += noise * f.scale * float(self._rng.standard_normal())
            if faults:
                for spike in faults:
                    if spike.kind == "spike" and spike.signal == name:
                        value += spike.value or 0.0
                if any(x.kind == "freeze" and x.signal == name for x in faults):
                    image[lo:hi] = self._frozen.setdefault(name, image[lo:hi])
                    continue
            if self._frozen:
                self._frozen.pop(name, None)
            image[lo:hi] = encode(value)                   # a failed sensor reads out of range

    def status_word(self, now_ns: int) -> int:
        return self._status_word(now_ns, self._live(now_ns))

    def _status_word(self, now_ns: int, faults: list[Fault]) -> int:
        word = 0
        fault = any(f.kind == "fault" for f in faults)
        estop = any(f.kind == "estop" for f in faults)
        watchdog = self.watchdog_tripped(now_ns)
        if self.enabled and not watchdog and not fault and not estop:    # valve_live
            word |= self._ready_mask
        if fault:
            word |= self._fault_mask
        if estop:
            word |= self._estop_mask
        if watchdog:
            word |= self._watchdog_mask
        return word

    # ------------------------------------------------------------------ registers
    def _put(self, f: Field, regs: list[int]) -> None:
        self.images[f.table][f.address:f.address + f.count] = regs

    def _get(self, f: Field) -> list[int]:
        return list(self.images[f.table][f.address:f.address + f.count])

    def read(self, table: str, address: int, count: int) -> list[int]:
        """A client read: fresh values (spikes counted down)."""
        now = self.clock()
        self.requests += 1
        self.refresh(now)
        for spike in self._active("spike", now):
            if spike.reads is not None and spike.signal is not None:
                field_ = self.map.signals[spike.signal]
                if (field_.table == table and address < field_.address + field_.count
                        and field_.address < address + count):
                    spike.reads -= 1
        return self.images[table][address:address + count]

    def write(self, address: int, values: list[int]) -> None:
        """A client write to the holding table: the valve and enable words take effect now."""
        now = self.clock()
        self.requests += 1
        self.advance(now)                                  # the old command acts up to now
        image = self.images["holding"]
        image[address:address + len(values)] = [int(v) & 0xFFFF for v in values]
        for f in self.map.commands.values():
            if address < f.address + f.count and f.address < address + len(values):
                raw = f.registers_to_raw(self._get(f))
                if f.name == "enable":
                    self.enabled = int(raw) == self.map.enable_on
                else:
                    value, valid = f.decode(self._get(f))
                    self.command_V = value if valid else 0.0
                    self.last_write_ns = now
                    self.writes += 1

    # ------------------------------------------------------------------ faults
    def inject(self, kind: str, signal: str | None = None, value: float | None = None,
               duration_s: float | None = None, reads: int | None = None) -> Fault:
        check_fault(self.map, kind, signal, value, duration_s, reads)
        now = self.clock()
        if kind == "spike" and duration_s is None and reads is None:
            reads = 1
        fault = Fault(kind, None if duration_s is None else now + int(duration_s * 1e9), signal,
                      None if value is None else float(value), reads)
        self.faults = [f for f in self.faults if not (f.kind == kind and f.signal == signal)] + [fault]
        return fault

    def clear(self, kind: str = "all") -> int:
        if kind != "all" and kind not in FAULTS:
            raise ConfigError(f"clear {kind!r}: allowed: all, {', '.join(FAULTS)}")
        before = len(self.faults)
        self.faults = [f for f in self.faults if kind != "all" and f.kind != kind]
        return before - len(self.faults)

    def _live(self, now_ns: int) -> list[Fault]:
        """The faults active at ``now_ns`` (the ended ones dropped)."""
        if self.faults and not all(f.active(now_ns) for f in self.faults):
            self.faults = [f for f in self.faults if f.active(now_ns)]
        return self.faults

    def _active(self, kind: str, now_ns: int) -> list[Fault]:
        return [f for f in self._live(now_ns) if f.kind == kind] if self.faults else []

    def fault_active(self, kind: str, now_ns: int | None = None, signal: str | None = None) -> bool:
        now = self.clock() if now_ns is None else now_ns
        return any(signal is None or f.signal == signal for f in self._active(kind, now))

    def delay_s(self, now_ns: int | None = None) -> float:
        now = self.clock() if now_ns is None else now_ns
        return sum(f.value or 0.0 for f in self._active("delay", now))

    def status(self) -> dict[str, Any]:
        now = self.clock()
        self.refresh(now)
        return {"t_s": (now - self.t0_ns) * 1e-9, "y_m": float(self.x[0]), "v_m_per_s": float(self.x[1]),
                "P1_Pa": float(self.x[2]), "P2_Pa": float(self.x[3]), "command_V": self.command_V,
                "valve_V": self.valve_V, "enabled": self.enabled, "status_word": self.status_word(now),
                "requests": self.requests, "writes": self.writes,
                "faults": [f.describe(now) for f in self.faults if f.active(now)]}


# ====================================================================== the server
class ServerTiming:
    """How promptly the server answered (``status`` on the control port: ``server``), counted
    from the first request on: each request's service time (its first bytes handed over by
    ``recv`` until its reply is handed to ``sendall``, in its connection's thread), the integration tick
    thread's wake-up coming more than 2 ms late (the process, or that thread, did not run) and
    this process's garbage-collector pauses (which hold every request). ``log``: (bytes handed
    to the server, reply handed to ``sendall`` [CLOCK_MONOTONIC ns], reply function code) of
    the latest requests (the control port's ``timing_log``; in the order the replies were
    made: two connections' rows may interleave out of order by microseconds): ``bench/bench_modbus.py`` tells from it
    whether a slow reply was the server's (it woke late for the request, or took long) or the
    client's (it took the reply late). Thread-safe."""

    LATE_LAG_NS = 2_000_000

    def __init__(self) -> None:
        self.requests = 0
        self.service_ns: deque[int] = deque(maxlen=120_000)
        self.log: deque[tuple[int, int, int]] = deque(maxlen=120_000)
        self.lags = 0
        self.lag_max_ns = 0
        self.lags_late = 0
        self.gc_collections = 0
        self.gc_max_ns = 0
        self.gc_total_ns = 0
        self.gc_started_ns = 0
        self._lock = threading.Lock()

    def served(self, arrived_ns: int, answered_ns: int, function_code: int = 0) -> None:
        """One reply: its request's first bytes handed over at ``arrived_ns``, the reply
        written at ``answered_ns``."""
        with self._lock:
            self.requests += 1
            self.service_ns.append(answered_ns - arrived_ns)
            self.log.append((arrived_ns, answered_ns, function_code))

    def rows(self) -> list[tuple[int, int, int]]:
        """A copy of the log."""
        with self._lock:
            return list(self.log)

    def loop_lag(self, lag_ns: int) -> None:
        if self.requests:
            self.lags += 1
            self.lag_max_ns = max(self.lag_max_ns, lag_ns)
            self.lags_late += lag_ns > self.LATE_LAG_NS

    def gc_pause(self, pause_ns: int) -> None:
        if self.requests:
            self.gc_collections += 1
            self.gc_max_ns = max(self.gc_max_ns, pause_ns)
            self.gc_total_ns += pause_ns

    def report(self) -> dict[str, Any]:
        with self._lock:
            service = np.array(self.service_ns, dtype=np.int64) * 1e-3
        return {"requests": self.requests,
                "service_us": {"p50": float(np.percentile(service, 50)), "p99": float(np.percentile(service, 99)),
                               "max": float(service.max()), "over_1ms": int(np.sum(service > 1000))}
                if service.size else None,
                "refreshes": self.lags, "loop_lag_max_ms": self.lag_max_ns * 1e-6,
                "loop_lags_over_2ms": self.lags_late, "gc_collections": self.gc_collections,
                "gc_pause_max_ms": self.gc_max_ns * 1e-6, "gc_pause_total_ms": self.gc_total_ns * 1e-6}


class VirtualBench:
    """The BenchModel behind a Modbus TCP server (:class:`ehs_ros.modbus_server.ModbusTcpServer`:
    a thread per connection) and a JSON-lines control port (a thread per control client), the
    model under one lock; the integration tick in a thread of its own. Threads started by a
    SCHED_FIFO thread inherit its policy: set the priority before :meth:`start`."""

    def __init__(self, reg_map: RegisterMap | str = "bench_modbus.yaml", *, host: str = "127.0.0.1",
                 port: int | None = None, control_port: int | None = None, plant: PlantParameters | None = None,
                 watchdog_s: float | None = None, tick_hz: float | None = None,
                 noise_counts: float | None = None, seed: int | None = None,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.map = load_register_map(reg_map) if isinstance(reg_map, str) else reg_map
        vb = self.map.virtual_bench
        self.host = host
        self.port = int(self.map.connection.get("port", 5020) if port is None else port)
        self._ephemeral = self.port == 0
        self.control_port = int(control_port if control_port is not None else vb.get("control_port", 0))
        plant = plant or PlantParameters.from_yaml(vb.get("plant_file", "plant_table1.yaml"))
        self.model = BenchModel(self.map, plant, max_substep_s=float(vb.get("max_substep_s", 1e-5)),
                                watchdog_s=float(vb.get("watchdog_s", 0.1) if watchdog_s is None else watchdog_s),
                                noise_counts=float(vb.get("sensor_noise_counts", 0.0) if noise_counts is None
                                                   else noise_counts), seed=seed, clock=clock)
        self.tick_s = 1.0 / float(vb.get("tick_hz", 1000) if tick_hz is None else tick_hz)
        self.device_id = int(self.map.connection.get("device_id", 1))
        self._lock = threading.RLock()          # the model, its faults, the connections' drop
        self._server: ModbusTcpServer | None = None
        self._control: socket.socket | None = None
        self._control_clients: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self.connections_dropped = 0
        self.timing = ServerTiming()

    # ------------------------------------------------------------------ Modbus requests
    def _handle(self, conn: Connection, unit: int, pdu: bytes) -> bytes | None:
        """One request (in its connection's thread): the faults silence and delay, then the
        register function on the model, under the lock."""
        if unit != self.device_id:
            return exception_pdu(pdu[0], GATEWAY_TARGET_FAILED)
        model = self.model
        with self._lock:
            if not model.faults:                        # the usual case: one pass under the lock
                return serve_pdu(model, pdu)
        while self._fault_active("silence"):
            if conn.closed or self._stopping.is_set():
                return None
            time.sleep(0.005)
        with self._lock:
            delay = model.delay_s()
        if delay > 0 and self._stopping.wait(delay):     # a stop does not wait for a long delay
            return None
        with self._lock:
            return serve_pdu(model, pdu)

    def _fault_active(self, kind: str) -> bool:
        with self._lock:
            return self.model.fault_active(kind)

    def _on_connect(self, conn: Connection) -> bool:
        with self._lock:
            if self.model.fault_active("drop"):
                self.connections_dropped += 1
                return False
        return True

    def connections(self) -> list[Connection]:
        """The Modbus clients' open connections (:meth:`Connection.abort` closes one)."""
        return self._server.connections() if self._server is not None else []

    # ------------------------------------------------------------------ integration tick
    def _tick(self) -> None:
        """Integrate at tick_hz while no request comes (every request advances the model to
        its own time); while requests come, only wake every BUSY_TICK_S to measure this
        thread's wake-up lag (a 1 kHz refresh beside a client polling at 500 Hz costs a
        thousand wake-ups a second for nothing)."""
        clock = time.monotonic_ns
        seen = -1
        while not self._stopping.is_set():
            busy = self.model.requests != seen
            seen = self.model.requests
            if not busy:
                with self._lock:
                    self.model.refresh()
            delay_s = BUSY_TICK_S if busy else self.tick_s
            before = clock()
            time.sleep(delay_s)
            self.timing.loop_lag(clock() - before - int(delay_s * 1e9))

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self.timing.gc_started_ns = time.monotonic_ns()
        elif self.timing.gc_started_ns:
            self.timing.gc_pause(time.monotonic_ns() - self.timing.gc_started_ns)

    # ------------------------------------------------------------------ control port
    def _accept_control(self) -> None:
        listener = self._control
        assert listener is not None  # set by start()
        while not self._stopping.is_set():
            try:
                sock, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stopping.is_set():
                    break
                time.sleep(0.05)
                continue
            sock.settimeout(None)
            with self._lock:
                self._control_clients.append(sock)
            threading.Thread(target=self._serve_control, args=(sock,), name="virtual-bench-control",
                             daemon=True).start()

    def _serve_control(self, sock: socket.socket) -> None:
        try:
            stream = sock.makefile("rwb")
            while line := stream.readline():
                try:
                    reply = self.control(json.loads(line))
                except (ConfigError, ValueError, TypeError) as exc:
                    reply = {"ok": False, "error": str(exc)}
                stream.write((json.dumps(reply) + "\n").encode())
                stream.flush()
        except OSError:
            pass
        finally:
            with self._lock:
                if sock in self._control_clients:
                    self._control_clients.remove(sock)
            sock.close()

    def control(self, request: Any) -> dict[str, Any]:
        """One control request (the JSON-lines port's handler; thread-safe)."""
        if not isinstance(request, dict):
            raise ConfigError(f"control request {request!r}: must be a JSON object")
        if "inject" in request:
            allowed = {"inject", "signal", "value", "duration_s", "reads"}
            extra = set(request) - allowed
            if extra:
                raise ConfigError(f"inject: unknown key(s) {', '.join(sorted(extra))}; allowed: "
                                  f"{', '.join(sorted(allowed))}")
            self._inject_now(request["inject"], request.get("signal"), request.get("value"),
                             request.get("duration_s"), request.get("reads"))
            return {"ok": True}
        if "clear" in request:
            return {"ok": True, "cleared": self.call(lambda: self.model.clear(request["clear"]))}
        if "status" in request:
            server = self.timing.report()
            if self._server is not None:
                server.update(handler_errors=self._server.handler_errors, last_handler_error=self._server.last_error)
            return {"ok": True, "status": self.call(self.model.status), "server": server}
        if "timing_log" in request:
            return {"ok": True, "log": [list(row) for row in self.timing.rows()]}
        raise ConfigError(f"control request {request!r}: expected a key inject, clear, status or timing_log")

    def _inject_now(self, kind, signal=None, value=None, duration_s=None, reads=None) -> None:
        with self._lock:
            self.model.inject(kind, signal, value, duration_s, reads)
            if kind == "drop":
                for conn in self.connections():
                    self.connections_dropped += 1
                    conn.abort()

    # ------------------------------------------------------------------ life cycle
    def start(self) -> VirtualBench:
        """Listen (Modbus port, control port) and serve in daemon threads of this process;
        returns once listening. ConfigError if a port cannot be had."""
        try:
            self._server = ModbusTcpServer(self._handle, self.host, self.port, name="virtual-bench",
                                           on_connect=self._on_connect, on_served=self.timing.served)
        except OSError as exc:
            raise ConfigError(f"virtual bench on {self.host}:{self.port}: {exc.strerror or exc}") from None
        self.port = self._server.port
        # control port 0: the Modbus port + 1, or any free port if the Modbus port was.
        cport = self.control_port or (0 if self._ephemeral else self.port + 1)
        try:
            self._control = socket.create_server((self.host, cport))
        except OSError as exc:
            self._server.stop()
            raise ConfigError(f"virtual bench control port on {self.host}:{cport}: {exc.strerror or exc}") from None
        self._control.settimeout(1.0)
        self.control_port = self._control.getsockname()[1]
        gc.callbacks.append(self._on_gc)
        self._server.start()
        for target, name in ((self._accept_control, "virtual-bench-control-accept"),
                             (self._tick, "virtual-bench-tick")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def serve(self, schedule: Sequence[tuple[float, dict[str, Any]]] = (), duration_s: float = 0.0,
              should_stop: Callable[[], bool] = lambda: False) -> None:
        """In the calling thread, after :meth:`start`: apply ``schedule`` = [(t_s, inject
        request)] relative to now, until :meth:`stop`, ``duration_s`` (0: no end) or
        ``should_stop()`` (checked at least every 0.1 s: e.g. a flag a signal handler sets)."""
        t0 = time.monotonic()
        pending = sorted(schedule, key=lambda item: item[0])
        while not (self._stopping.is_set() or should_stop()):
            now = time.monotonic() - t0
            while pending and pending[0][0] <= now:
                self._scheduled(pending.pop(0)[1])
            if duration_s and now >= duration_s:
                break
            until = min(([pending[0][0]] if pending else []) + [duration_s or math.inf, now + 0.1])
            time.sleep(max(0.0, min(0.1, until - now)))

    def _scheduled(self, request: dict[str, Any]) -> None:
        try:
            self.control(request)
        except ConfigError:
            pass                       # checked when the schedule was parsed

    def call(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` under the bench's lock (thread-safe) and return its result."""
        with self._lock:
            return fn()

    def inject(self, kind: str, signal: str | None = None, value: float | None = None,
               duration_s: float | None = None, reads: int | None = None) -> None:
        """Inject a fault (thread-safe)."""
        self._inject_now(kind, signal, value, duration_s, reads)

    def clear(self, kind: str = "all") -> int:
        return self.call(lambda: self.model.clear(kind))

    def status(self) -> dict[str, Any]:
        return self.call(self.model.status)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop serving: the connections closed, the threads joined (the model stays readable)."""
        self._stopping.set()
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
        if self._control is not None:
            try:
                self._control.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._control.close()
        with self._lock:
            clients = list(self._control_clients)
        for sock in clients:
            try:
                sock.shutdown(socket.SHUT_RDWR)     # wakes its thread's readline
            except OSError:
                pass
        if self._server is not None:
            self._server.stop(timeout_s)
        for thread in self._threads:
            thread.join(timeout_s)

    def __enter__(self) -> VirtualBench:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# ====================================================================== --fault specs
_SPEC = re.compile(r"^(?P<kind>[a-z]+)(?::(?P<signal>[a-z_]+))?(?:=(?P<value>[^@]+))?"
                   r"(?:@(?P<at>[^+]+))?(?:\+(?P<duration>.+))?$")


def parse_fault_spec(spec: str, reg_map: RegisterMap) -> tuple[float, dict[str, Any]]:
    """``KIND[:SIGNAL][=VALUE][@START_S][+DURATION_S]`` -> (start [s], inject request).

    Examples: ``drop@5+2`` (drop at 5 s, refuse connections for 2 s), ``freeze:pressure_a@3+1``,
    ``spike:position=0.01@4``, ``delay=0.03@2+1``, ``silence@6+0.5``, ``fault@8+1``.
    """
    m = _SPEC.match(spec.strip())
    bad = f"--fault {spec!r}: expected KIND[:SIGNAL][=VALUE][@START_S][+DURATION_S], e.g. freeze:pressure_a@3+1"
    if not m:
        raise ConfigError(bad)

    def number(text: str | None, what: str) -> float | None:
        if text is None:
            return None
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"--fault {spec!r}: {what} {text!r} is not a number") from None
        if not math.isfinite(value):
            raise ConfigError(f"--fault {spec!r}: {what} {text!r} must be finite")
        return value

    at = number(m["at"], "start") or 0.0
    if at < 0:
        raise ConfigError(f"--fault {spec!r}: start {at:g} s must be >= 0")
    request: dict[str, Any] = {"inject": m["kind"], "signal": m["signal"], "value": number(m["value"], "value"),
               "duration_s": number(m["duration"], "duration")}
    check_fault(reg_map, request["inject"], request["signal"], request["value"], request["duration_s"])
    return at, {k: v for k, v in request.items() if v is not None}


# ====================================================================== as a process
def spawn(args: Sequence[str] = (), *, stderr: Any = None, timeout_s: float = 60.0,
          **popen: Any) -> tuple[subprocess.Popen, dict]:
    """Start ``ehs-ros virtual-bench --port 0 ARGS`` in its own process; returns (process, the
    'listening' line as a dict: host, port, control_port, ...) once it serves. Stop it with
    ``process.terminate()`` (it exits 0 on SIGTERM). ConfigError if it does not come up.
    ``popen``: more subprocess.Popen arguments (e.g. preexec_fn)."""
    command = [sys.executable, "-m", "ehs_ros.cli", "virtual-bench", "--port", "0", *args]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=stderr, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, **popen)
    ready: dict[str, Any] = {}
    stdout = proc.stdout
    assert stdout is not None  # stdout=PIPE

    def read() -> None:
        line = stdout.readline()
        if line:
            try:
                ready.update(json.loads(line))
            except ValueError:
                pass

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout_s)
    if ready.get("virtual_bench") != "listening":
        proc.kill()
        proc.wait()
        raise ConfigError(f"virtual bench did not start within {timeout_s:g} s (exit code {proc.returncode})")
    return proc, ready
