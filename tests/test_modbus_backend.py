"""The Modbus TCP backend against the virtual bench, over real TCP on loopback (no ROS).

Waits are generous and conditional (``_until``); nothing asserts a duration.
"""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from ehs_ros.backends import ACTIVE, INACTIVE, BackendConfig, BackendError, create_backend
from ehs_ros.backends.modbus import ModbusBackend
from ehs_ros.config import ConfigError
from ehs_ros.control import Controller, ControllerSettings, Reference
from ehs_ros.model import M_FNET, M_P1, M_P2, M_V, M_Y, N_MEASUREMENTS, PlantParameters
from ehs_ros.virtual_bench import VirtualBench
from ehs_ros.validation import check_period

PLANT = PlantParameters()
WAIT_S = 20.0


def _until(predicate, timeout_s: float = WAIT_S, what: str = "condition", info=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if isinstance(value, np.ndarray) or value:
            return value
        time.sleep(0.005)
    raise AssertionError(f"{what} not reached within {timeout_s} s" + (f": {info()}" if info else ""))


def _backend(port: int, tau_s: float = 2e-3, **options) -> ModbusBackend:
    options.setdefault("connect_timeout_s", 10.0)
    # A host stall of this shared machine (the bench runs in this process) is not a bench
    # failure: a reply time-out of 0.5 s unless a test sets its own.
    options.setdefault("timeout_s", 0.5)
    return create_backend("modbus", BackendConfig(PLANT, check_period(tau_s),
                                                  options={"port": port, **options}))


@pytest.fixture
def bench():
    with VirtualBench(port=0) as vb:
        yield vb


@pytest.fixture
def backend(bench):
    b = _backend(bench.port)
    b.configure()
    yield b
    b.close()


def _sample(b) -> np.ndarray:
    out = np.empty(N_MEASUREMENTS)
    b.sample(0, out)
    return out


def test_reads_a_plausible_table1_state(backend):
    out = _until(lambda: (lambda o: o if np.isfinite(o[:4]).all() else None)(_sample(backend)), what="a reading")
    p1, p2 = PLANT.initial_pressures()                     # 4.7 / 9.3 MPa: x3 = 0, P1 + P2 = Ps
    assert abs(out[M_Y]) < 0.01
    assert out[M_P1] == pytest.approx(p1, abs=0.5e6) and out[M_P2] == pytest.approx(p2, abs=0.5e6)
    assert math.isnan(out[M_FNET])                         # a bench has no force sensor
    assert not backend.provides_net_force and backend.polls_in_thread and not backend.steppable
    latest = backend.latest()
    assert latest.seq >= 1 and time.monotonic_ns() - latest.t_mono_ns > 0
    status = backend.status()
    assert status["connected"] and status["state"] == INACTIVE and status["bench_ready"] is False
    assert backend.describe()["velocity"] == "measured"


def test_commands_need_activation_and_move_the_piston(backend, bench):
    with pytest.raises(BackendError, match=r"valve command refused: backend is inactive, not active"):
        backend.apply(0, 20.0)
    backend.activate()
    assert backend.lifecycle_state == ACTIVE and _until(lambda: backend.status()["bench_ready"])
    y0 = _sample(backend)[M_Y]
    backend.apply(0, 30.0)                                 # extend
    _until(lambda: _sample(backend)[M_Y] > y0 + 0.02, what="the piston extending 2 cm")
    assert _sample(backend)[M_V] > 0
    backend.apply(0, 1e6)                                  # beyond the +-100 V of the map: clamped
    assert backend.clamped_commands == 1
    _until(lambda: bench.status()["command_V"] == pytest.approx(100.0, abs=0.01), what="clamped command")
    with pytest.raises(ValueError, match="must be finite"):
        backend.apply(0, math.nan)
    backend.deactivate()                                   # neutral and amplifier off
    status = bench.status()
    assert status["command_V"] == 0.0 and status["enabled"] is False


def test_closed_loop_over_modbus_tracks_the_reference(bench):
    """The core Controller (derivative source model, no F_net) at 250 Hz from a plain loop."""
    tau = 4e-3
    # Host stalls of this shared VM are not bench failures: wider time-out and staleness.
    b = _backend(bench.port, tau, poll_rate_hz=1.0 / tau, timeout_s=0.5, stale_after_s=0.2)
    b.configure()
    b.activate()
    ref = Reference(0.05, 0.2 * math.pi, 0.0)
    settings = ControllerSettings(law="pid", period=check_period(tau), derivative_source="model", reference=ref)
    Controller(settings, PLANT).step(0.0, np.zeros(N_MEASUREMENTS))    # compile the law before the clock runs
    controller = Controller(settings, PLANT)
    out = np.empty(N_MEASUREMENTS)
    errors, invalid = [], 0
    t0 = time.monotonic_ns()
    k = 0
    try:
        while k * tau < 4.0:
            target = t0 + int(k * tau * 1e9)
            while time.monotonic_ns() < target:
                time.sleep(0.0002)
            t = (time.monotonic_ns() - t0) * 1e-9
            b.sample(0, out)
            k += 1
            if not np.isfinite(out[:4]).all():
                invalid += 1
                b.neutral()
                continue
            b.apply(0, controller.step(t, out))
            errors.append((t, controller.diag[0]))
    finally:
        b.close()
    e = np.array(errors)
    late = np.abs(e[e[:, 0] > 2.0, 1])
    assert len(late) > 50
    # The reference swings +-50 mm; an open loop would be ~32 mm off on average. The median:
    # a host stall (tens of ms, the valve held) gives a short excursion, as on a real bench.
    assert np.median(late) < 0.005, f"median |e| = {np.median(late):.4f} m ({invalid} invalid samples)"
    assert invalid < k // 2


def test_no_bench_is_a_backend_error_naming_the_address():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]                          # nobody listens there
    b = _backend(port, connect_timeout_s=0.3)
    with pytest.raises(BackendError, match=rf"modbus 127.0.0.1:{port}: no reading within connect_timeout_s = 0.3 s"):
        b.configure()
    assert b.lifecycle_state == "unconfigured"


def test_options_are_checked_by_name(tmp_path):
    with pytest.raises(ConfigError, match=r"backend 'modbus' option port=0: must be in \[1, 65535\]"):
        _backend(0)
    with pytest.raises(ConfigError, match=r"backend 'modbus': unknown option 'hots'"):
        _backend(5020, hots="x")
    with pytest.raises(ConfigError, match=r"reconnect_max_s=0.01: must be >= reconnect_min_s=0.05"):
        _backend(5020, reconnect_max_s=0.01)
    bad = tmp_path / "map.yaml"
    bad.write_text(Path(_map_path()).read_text().replace("timeout_s: 0.05", "timeout_s: -1"))
    with pytest.raises(ConfigError, match=r"connection: backend 'modbus' option timeout_s=-1"):
        _backend(5020, map_file=str(bad))


def _map_path() -> str:
    from ehs_ros.config import config_path
    return str(config_path("bench_modbus.yaml"))


def test_dropped_connection_goes_neutral_and_reconnects(backend, bench):
    backend.activate()
    backend.apply(0, 20.0)
    _until(lambda: bench.status()["command_V"] > 19.0, what="the command on the bench")
    bench.inject("drop", duration_s=0.5)
    _until(lambda: backend.status()["connection_losses"] >= 1, what="the loss being seen")
    _until(lambda: backend.status()["connected"], what="the reconnect")
    # Neutral was requested on the loss and written first after the reconnect.
    _until(lambda: bench.status()["command_V"] == 0.0, what="neutral after the reconnect")
    status = backend.status()
    assert status["connection_losses"] == 1 and status["connects"] == 2
    assert "reset" in status["last_error"].lower() or "closed" in status["last_error"].lower()
    assert bench.status()["enabled"]                       # still active: re-enabled, valve neutral
    _until(lambda: np.isfinite(_sample(backend)[:4]).all(), what="fresh readings")


def test_samples_are_nan_while_the_connection_is_down(backend, bench):
    bench.inject("drop", duration_s=2.0)
    _until(lambda: math.isnan(_sample(backend)[M_P1]), what="NaN while down")
    assert not backend.status()["connected"]
    _until(lambda: backend.status()["connected"], what="the reconnect after 2 s")


@pytest.mark.parametrize("fault,value", [("delay", 1.5), ("silence", None)])
def test_late_or_missing_replies_are_timeouts_never_a_hang(backend, bench, fault, value):
    backend.activate()
    bench.inject(fault, value=value, duration_s=3.0)
    _until(lambda: backend.status()["connection_losses"] >= 1, what="a timeout")
    assert "No response" in backend.status()["last_error"] or "Timeout" in backend.status()["last_error"]
    started = time.monotonic()
    out = _sample(backend)                                 # never blocks on the bus
    backend.apply(0, 5.0)
    assert time.monotonic() - started < WAIT_S
    assert math.isnan(out[M_P1]) or backend.status()["connected"]
    bench.clear()
    _until(lambda: backend.status()["connected"], what="the reconnect")


def test_a_frozen_sensor_is_detected(backend, bench):
    backend.activate()
    backend.apply(0, 10.0)                                 # moving: the pressures change
    bench.inject("freeze", signal="pressure_a", duration_s=3.0)
    _until(lambda: "pressure_a frozen" in backend.latest().faults, what="the frozen sensor detected")
    assert backend.status()["sensor_faults"]["pressure_a frozen"] >= 1
    assert "pressure_b frozen" not in backend.status()["sensor_faults"]


def _spike_until_seen(bench, backend, signal: str, value: float) -> dict:
    """Inject one-reading spikes until the backend names one (a host stall around a spike hides
    it from the outlier test; the jump test still sees most)."""
    def seen() -> bool:
        faults = backend.status()["sensor_faults"]
        return faults.get(f"{signal} spike", 0) + faults.get(f"{signal} jump", 0) >= 1

    deadline = time.monotonic() + WAIT_S
    while not seen() and time.monotonic() < deadline:
        bench.inject("spike", signal=signal, value=value)
        _until(lambda: not bench.status()["faults"], what="the spike read")
        time.sleep(0.05)
    assert seen(), backend.status()["sensor_faults"]
    return backend.status()["sensor_faults"]


def test_a_spiked_reading_is_detected(backend, bench):
    _until(lambda: backend.status()["readings"] > 5)
    # 14 MPa for one reading (P2 ~ 9.3 MPa -> 23.3 MPa, inside the 25 MPa range): beyond what the
    # hydraulics can do in a poll period. 5 cm of position likewise.
    _spike_until_seen(bench, backend, "pressure_b", 14e6)
    _spike_until_seen(bench, backend, "position", 0.05)
    faults = backend.status()["sensor_faults"]
    assert not any(k.startswith("pressure_a") for k in faults), faults


def test_an_out_of_range_transducer_is_nan(backend, bench):
    bench.inject("spike", signal="pressure_a", value=-20e6, duration_s=5.0)   # below 3.8 mA: wire break
    _until(lambda: "pressure_a out of range" in backend.latest().faults, what="wire break detected")
    assert math.isnan(backend.latest().values[M_P1]) and math.isnan(_sample(backend)[M_P1])
    # P2 is still read (a host stall longer than stale_after_s would make this one sample NaN)
    _until(lambda: np.isfinite(_sample(backend)[M_P2]) and math.isnan(_sample(backend)[M_P1]),
           what="P2 read while P1 is out of range")


def test_without_a_velocity_signal_y_dot_is_estimated(tmp_path):
    text = Path(_map_path()).read_text()
    start = text.index("  velocity:")
    end = text.index("  pressure_a:")
    path = tmp_path / "novel.yaml"
    path.write_text(text[:start] + "  velocity: null\n" + text[end:])
    with VirtualBench(str(path), port=0) as vb:
        # stale_after_s: a host stall of this busy machine (> 20 ms, the default) must not turn
        # the two samples around the bench's status into NaN.
        b = _backend(vb.port, map_file=str(path), stale_after_s=0.5)
        b.configure()
        try:
            assert b.describe()["velocity"] == "estimated"
            b.activate()
            b.apply(0, 5.0)                                # about 0.05 m/s: 5 s to the end stop
            _until(lambda: _sample(b)[M_V] > 0.02, what="an estimated velocity")
            time.sleep(0.3)                                # past the acceleration: a steady velocity
            # The estimate bracketing the true velocity in time (a host stall between the two
            # reads of this busy machine must not compare different moments).
            before, true_v, after = _sample(b)[M_V], vb.status()["v_m_per_s"], _sample(b)[M_V]
            assert 0.01 < true_v < 0.3 and 0.3 * true_v < 0.5 * (before + after) < 3 * true_v, (before, true_v, after)
        finally:
            b.close()


def test_close_leaves_the_valve_neutral_and_disabled(bench):
    b = _backend(bench.port)
    b.configure()
    b.activate()
    b.apply(0, 25.0)
    _until(lambda: bench.status()["command_V"] > 24)
    b.close()
    status = bench.status()
    assert status["command_V"] == 0.0 and status["enabled"] is False and b.lifecycle_state == "finalized"


def test_a_killed_bench_is_reconnected_with_back_off_once_it_is_back():
    """SIGKILL of the bench process: neutral requested, reconnect attempts back off up to
    reconnect_max_s, and a new bench on the same port is picked up with the valve neutral."""
    import signal as _signal

    from ehs_ros.virtual_bench import spawn

    proc, ready = spawn()
    port = ready["port"]
    b = _backend(port, reconnect_min_s=0.01, reconnect_max_s=0.08)
    try:
        b.configure()
        b.activate()
        b.apply(0, 15.0)
        proc.send_signal(_signal.SIGKILL)
        proc.wait(30)
        _until(lambda: b.status()["connection_losses"] == 1, what="the loss", info=b.status)
        _until(lambda: b.status()["reconnect_wait_s"] == 0.08, what="the back-off at its maximum", info=b.status)
        assert math.isnan(_sample(b)[M_P1])
        assert b.lifecycle_state == ACTIVE and not b.status()["connected"]
        assert "refused" in b.status()["last_error"] or "reset" in b.status()["last_error"].lower()
        proc, ready = spawn(["--port", str(port)])
        _until(lambda: b.status()["connected"], what="the reconnect to the new bench", info=b.status)
        assert b.status()["connects"] == 2 and b.status()["reconnect_wait_s"] == 0.0
        with VirtualBenchClient(ready["control_port"]) as control:
            _until(lambda: control.status()["enabled"] and control.status()["writes"] > 0, what="writes")
            assert control.status()["command_V"] == 0.0    # neutral after the reconnect
    finally:
        b.close()
        proc.kill()
        proc.wait(30)


class VirtualBenchClient:
    """The JSON-lines control port of a bench in another process."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)
        self.stream = self.sock.makefile("rw")

    def status(self) -> dict:
        import json
        self.stream.write('{"status": true}\n')
        self.stream.flush()
        return json.loads(self.stream.readline())["status"]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stream.close()
        self.sock.close()


def test_fresh_tells_whether_the_last_sample_was_current(backend, bench):
    _until(lambda: np.isfinite(_sample(backend)[M_P1]))
    assert backend.fresh
    bench.inject("silence", duration_s=1.0)
    _until(lambda: math.isnan(_sample(backend)[M_P1]), what="a stale sample")
    assert not backend.fresh
    _until(lambda: np.isfinite(_sample(backend)[M_P1]), what="current samples again")
    assert backend.fresh


def test_phase_locked_reads_land_before_their_tick_and_late_ones_are_counted():
    """sync() to a 250 Hz grid (the bench in its own process, as on a real bench): the polling
    thread reads once per tick, just before it. Whatever the machine does, every tick was
    served a reading taken after the previous tick (its own), or is counted in late_samples;
    a tick served the reading its predecessor had (reused) is always counted."""
    from ehs_ros.nodes._realtime import PeriodicThread
    from ehs_ros.virtual_bench import spawn

    tau_ns = 4_000_000
    process, ready = spawn()
    try:
        b = _backend(ready["port"], tau_ns * 1e-9, poll_rate_hz=250.0, timeout_s=0.5, stale_after_s=0.2)
        b.configure()
        n = 500
        ticks, seqs, times = (np.zeros(n, dtype=np.int64) for _ in range(3))
        out = np.empty(N_MEASUREMENTS)
        state = {"k": 0}

        def tick(deadline_ns: int) -> None:
            k = state["k"]
            if k >= n:
                return
            ticks[k] = deadline_ns
            b.sample(0, out)
            served = b.served
            seqs[k], times[k] = (served.seq, served.t_mono_ns) if served is not None else (-k, 0)
            state["k"] = k + 1

        first = time.monotonic_ns() + 10 * tau_ns
        try:
            b.sync(first, tau_ns)
            thread = PeriodicThread(tau_ns, tick, first, on_error=lambda exc: None, name="test-sync")
            thread.start()
            _until(lambda: state["k"] >= n, 60.0, "500 ticks")
            thread.stop()
            thread.join(5)
            status = b.status()
        finally:
            b.close()
    finally:
        process.terminate()
        process.wait(10)
    assert status["phase_locked"] and status["synced_ticks"] >= n
    assert b.describe()["poll_lead_s"] == pytest.approx(3e-3)            # 3/4 of the period by default
    reused = np.diff(seqs) == 0                                            # the predecessor's reading
    not_own = times[1:] <= ticks[:-1]                                      # taken before the previous tick
    assert int(np.sum(reused | not_own)) <= status["late_samples"], (reused.sum(), not_own.sum(), status)
    assert np.sum(~not_own) > 0
    # The per-reading log (bench_modbus.py's why-late analysis): phase-locked reads for
    # increasing ticks, each woken at or after its scheduled start, sent, then answered.
    log = np.array(b.poll_log, dtype=np.int64)
    locked = log[log[:, 1] >= 0]
    assert len(locked) >= n // 2
    assert np.all(np.diff(locked[:, 1]) > 0) and np.all(np.diff(locked[:, 0]) > 0)
    assert np.all(locked[:, 2] <= locked[:, 3]) and np.all(locked[:, 3] <= locked[:, 4])
    assert np.all(locked[:, 4] < locked[:, 5])
    # ... each scheduled poll_lead_s before its tick
    assert np.all(locked[:, 2] == first + locked[:, 1] * tau_ns - 3_000_000)
    seq_served = set(seqs[seqs > 0].tolist())
    assert seq_served <= set(log[:, 0].tolist())


def test_the_client_sends_each_request_at_once(backend, bench):
    """TCP_NODELAY on the backend's socket (a request never waits for the previous segment's
    acknowledgement) and on the virtual bench's side of the connection (its server sets it)."""
    _until(lambda: backend.latest() is not None, what="a reading")
    assert backend._client.socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
    server_side = [c.sock for c in bench.connections()]
    assert server_side and all(s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) for s in server_side)


def test_valve_writes_are_logged_with_their_round_trip(backend, bench):
    backend.activate()
    before = len(backend.write_log)
    for _ in range(20):
        backend.apply(0, 1.0)
        time.sleep(0.005)
    _until(lambda: len(backend.write_log) >= before + 5, what="logged writes")
    log = np.array(backend.write_log, dtype=np.int64)
    assert np.all(log[:, 0] < log[:, 1]) and np.all(np.diff(log[:, 0]) > 0)


def test_a_tick_run_late_still_gets_its_own_reading_and_so_does_the_next(bench):
    """Phase-locked on a coarse 200 ms grid (reads 150 ms before each tick): the loop runs
    tick 2 late, after tick 3's reading came in; tick 2 is served tick 2's reading (not 3's,
    which tick 3 then would lack) and tick 3 its own: no late sample. Both are no timing
    claims: if this machine stalls so long that the call for tick 2 comes at tick 3, the
    case is not what this test is about and it is skipped."""
    tau_ns = 200_000_000
    b = _backend(bench.port, tau_ns * 1e-9, stale_after_s=5.0, timeout_s=0.5)
    b.configure()
    try:
        first = time.monotonic_ns() + 3 * tau_ns // 2
        b.sync(first, tau_ns)
        _until(lambda: b._cycle >= 3, what="the reading for tick 3")
        out = np.empty(N_MEASUREMENTS)
        called = time.monotonic_ns()
        b.sample(0, out)
        if called >= first + 3 * tau_ns - tau_ns // 20:
            pytest.skip("the machine stalled past tick 3")
        cycle_of = {seq: cycle for seq, cycle, *_ in b.poll_log}
        assert cycle_of[b.served.seq] == 2 and np.isfinite(out[:4]).all()
        time.sleep(max(0.0, (first + 3 * tau_ns - time.monotonic_ns()) * 1e-9))
        b.sample(0, out)
        cycle_of = {seq: cycle for seq, cycle, *_ in b.poll_log}
        assert cycle_of[b.served.seq] == 3
        assert b.late_samples == 0, b.status()
    finally:
        b.close()


class _StuckPoller(ModbusBackend):
    """The polling thread "kept off its CPU" for the ticks in ``stuck``: it waits there until
    the backup reader took that tick's read, or the tick and its wait are long past."""

    stuck: set[int] = set()

    def _read_claimed(self, cycle: int) -> bool:
        if cycle in self.stuck and self._sync is not None:
            first, period = self._sync
            give_up = first + (cycle + 5) * period
            while self._claimed < cycle and time.monotonic_ns() < give_up and not self._stop.is_set():
                time.sleep(0.0005)
        return super()._read_claimed(cycle)


def test_the_backup_reader_takes_the_reads_the_polling_thread_cannot_start(bench, monkeypatch):
    """Phase-locked at 100 Hz, the polling thread and the backup reader bound to a CPU each
    (placement "pinned", the default): the reads of the ticks whose polling
    thread is kept from running are taken by the backup reader (logged as its, counted in
    status), once per tick, in tick order, and the polling thread goes on with the next tick."""
    from ehs_ros.nodes import _realtime

    monkeypatch.setattr(_realtime, "backup_cpus", lambda: (0, 1))
    pinned: list[tuple[int, int]] = []
    monkeypatch.setattr(_realtime, "pin_thread", lambda tid, cpu: pinned.append((tid, cpu)) or True)
    monkeypatch.setattr(_realtime, "BACKUP_PLACEMENT", "pinned")
    tau_ns = 10_000_000
    b = _StuckPoller(BackendConfig(PLANT, check_period(tau_ns * 1e-9), options={
        "port": bench.port, "connect_timeout_s": 10.0, "timeout_s": 0.5, "poll_rate_hz": 100.0,
        "stale_after_s": 1.0, "backup_reader": True}))
    first = time.monotonic_ns() + 20 * tau_ns
    b.stuck = set(range(10, 200, 7))
    b.configure()
    try:
        b.sync(first, tau_ns)
        assert b._backup is not None and b._backup.is_alive()
        _until(lambda: (0, 0) in pinned and (b._thread.native_id, 1) in pinned,
               what="the polling thread bound to the last CPU, the backup reader to the other")
        _until(lambda: b._claimed >= 200, 60.0, "200 ticks read")
        log = np.array(b.poll_log, dtype=np.int64)
        status = b.status()
    finally:
        b.close()
    assert b._backup is None                                            # joined by close()
    locked = log[log[:, 1] >= 0]
    assert np.all(np.diff(locked[:, 1]) > 0) and np.all(np.diff(locked[:, 0]) > 0)   # each tick once, in order
    by_backup = set(locked[locked[:, 6] == 1, 1].tolist())
    assert status["backup_reads"] == len(by_backup), status
    # (on a busy machine it also takes reads the polling thread was merely late for)
    assert by_backup & b.stuck, (by_backup, b.stuck)
    assert np.all(locked[:, 2] == first + locked[:, 1] * tau_ns - 7_500_000)       # on the poll schedule
    assert np.all(locked[:, 2] <= locked[:, 3]) and np.all(locked[:, 4] < locked[:, 5])
    assert status["connection_losses"] == 0


def test_no_backup_reader_when_asked_for_none_or_sharing_one_connection(bench, monkeypatch):
    from ehs_ros.nodes import _realtime

    monkeypatch.setattr(_realtime, "backup_cpus", lambda: (0, 1))
    monkeypatch.setattr(_realtime, "pin_thread", lambda tid, cpu: True)
    for options in ({}, {"backup_reader": False}, {"command_connection": "shared", "backup_reader": True}):
        b = _backend(bench.port, 10e-3, poll_rate_hz=100.0, **options)
        b.configure()
        try:
            b.sync(time.monotonic_ns() + 50_000_000, 10_000_000)
            assert b._backup is None, options
            assert b.status()["backup_reads"] == 0
        finally:
            b.close()


def test_the_first_tick_is_served_a_reading_of_its_period_taken_before_sync(bench):
    """The loop's first tick comes right after sync(): a reading taken within the period
    before it (after the tick before it would have been) is its own, also when the polling
    thread's read for it is held up (here: every reply delayed 1 s)."""
    tau_ns = 1_000_000_000
    b = _backend(bench.port, tau_ns * 1e-9, poll_rate_hz=100.0, timeout_s=5.0, stale_after_s=10.0)
    b.configure()
    try:
        _until(lambda: b.latest() is not None, what="a reading")
        bench.inject("delay", value=1.0, duration_s=30.0)
        latest = b.latest()
        first = latest.t_mono_ns + tau_ns // 2
        if time.monotonic_ns() > first - tau_ns // 10:
            pytest.skip("the machine stalled past the first tick")
        b.sync(first, tau_ns)
        time.sleep(max(0.0, (first - time.monotonic_ns()) * 1e-9))
        out = np.empty(N_MEASUREMENTS)
        b.sample(0, out)
        assert b.served is not None and b.served.seq >= latest.seq and np.isfinite(out[:4]).all()
        assert b.late_samples == 0 and b.waited_samples == 0, b.status()
    finally:
        bench.clear()
        b.close()


def test_a_poll_lead_not_below_the_period_is_refused_by_name(bench):
    with pytest.raises(ConfigError, match=r"option poll_lead_s=0\.004: must be below the control period 0\.004 s"):
        _backend(bench.port, 4e-3, poll_lead_s=0.004)


def _fc23_map(tmp_path) -> str:
    import yaml

    from ehs_ros.backends.register_map import fc23_variant

    path = tmp_path / "bench_fc23.yaml"
    path.write_text(yaml.safe_dump(fc23_variant()))
    return str(path)


def test_function_23_writes_the_command_and_reads_the_signals_in_one_transaction(tmp_path):
    path = _fc23_map(tmp_path)
    with VirtualBench(path, port=0) as vb:
        b = _backend(vb.port, map_file=path, timeout_s=0.5, stale_after_s=0.2)
        b.configure()
        try:
            assert b.describe()["use_fc23"] is True
            out = _until(lambda: (lambda o: o if np.isfinite(o[:4]).all() else None)(_sample(b)), what="a reading")
            assert abs(out[M_Y]) < 0.01 and 0 < out[M_P1] < PLANT.Ps_Pa
            b.activate()
            before = b.status()
            for _ in range(200):                           # a command every 5 ms, as a loop would
                b.apply(0, 10.0)
                time.sleep(0.005)
            _until(lambda: vb.status()["command_V"] > 9.0, what="the command on the bench")
            _until(lambda: _sample(b)[M_Y] > out[M_Y] + 1e-3, what="the piston moving")
            after = b.status()
        finally:
            b.close()
    readings = after["readings"] - before["readings"]
    transactions = after["transactions"] - before["transactions"]
    assert readings > 50
    # One transaction per reading carries the command too (keep-alive and enable writes aside:
    # without function 23 it would be a read and a write per command, ~2x).
    assert transactions <= readings + 5, (transactions, readings)
    assert after["writes"] - before["writes"] >= readings


def test_function_23_needs_the_signals_in_the_holding_table(bench):
    with pytest.raises(ConfigError, match=r"use_fc23=true: function 23 reads holding registers, so every signal"):
        _backend(bench.port, use_fc23=True)


def test_a_fault_in_a_reading_no_sample_served_is_still_taken(backend, bench):
    """A one-reading spike the loop never sampled (nobody called sample() meanwhile) is still
    handed over by take_faults(), once."""
    _until(lambda: np.isfinite(_sample(backend)[M_Y]), what="a reading")
    backend.take_faults()
    seq = backend.latest().seq
    bench.inject("spike", "position", value=0.05)
    _until(lambda: backend.latest().seq > seq + 5, what="readings after the spike")
    faults = backend.take_faults()
    assert "position jump" in faults or "position spike" in faults, faults
    assert len(faults) == len(set(faults))
    _until(lambda: backend.latest().seq > seq + 10, what="more readings")
    assert not any(f.startswith("position") for f in backend.take_faults())


def _bench_script():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / "bench_modbus.py"
    spec = importlib.util.spec_from_file_location("bench_modbus", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_benchmark_names_why_each_late_sample_was_late():
    """bench_modbus.classify_late on a made-up 2 ms grid (lead 1 ms, wait 0.5 ms) with one late
    tick of each kind; ticks not counted late are not classified."""
    classify_late = _bench_script().classify_late
    ms, tau, first = 1_000_000, 2_000_000, 10_000_000
    n = 13
    grid = np.arange(n)
    deadline = first + grid * tau
    wake = deadline + 5_000
    wake[0] += 500_000                                   # the loop thread stalled on tick 0
    end = wake + 100_000
    late = np.zeros(n, dtype=bool)
    wake[10] += 2_500_000                                # ... and ran tick 10 more than a period late
    late[1:] = True
    rows = {g: [g, g, deadline[g] - ms, deadline[g] - ms + 10_000, deadline[g] - ms + 20_000,
                deadline[g] - 600_000] for g in range(n) if g not in (2, 12)}
    rows[11][5] = deadline[12] + 100_000                                  # still in flight at tick 12
    rows[3][3:5] = [deadline[3] + 400_000, deadline[3] + 500_000]         # behind a write, started 1.5 ms late
    rows[3][5] = deadline[3] + 800_000
    rows[4][3:6] = [deadline[4] - 100_000, deadline[4] - 90_000, deadline[4] + 600_000]   # woke 0.9 ms late
    rows[5][5] = deadline[5] + 800_000                                    # in time, slow reply
    end[5] = deadline[5] + 1_500_000                                      # tick 5 ran on, served reading 6
    rows[7][5] = deadline[7] + 1_100_000                                  # reply after read 8's start
    rows[8][5] = deadline[8] + 700_000
    end[8] = deadline[8] + 1_200_000                                      # the loop busy at read 9's start
    rows[9][3:6] = [deadline[9] - 300_000, deadline[9] - 290_000, deadline[9] + 600_000]
    poll = np.array([rows[g] for g in sorted(rows)], dtype=np.int64)
    writes = np.array([[deadline[3] - 900_000, deadline[3] + 400_000]], dtype=np.int64)
    why = classify_late(grid, wake, end, late, poll, writes, first, tau, 500_000)
    causes = {e["tick"]: e["cause"] for e in why["events"]}
    assert causes == {1: "loop_missed_it", 2: "read_skipped", 3: "behind_write", 4: "poll_late",
                      5: "slow_reply", 6: "taken_by_late_tick", 7: "slow_reply", 8: "after_late_read",
                      9: "poll_late_loop_busy", 10: "loop_stalled", 11: "slow_reply", 12: "slow_reply"}, causes
    assert why["late"] == 12 and sum(why["causes"].values()) == 12
    assert [e["tick"] for e in why["events"] if e["loop_stall"]] == [1, 9, 10, 11] == \
        [1, 9, 10, 11][:why["with_loop_stall"]]
    assert why["events"][-1]["in_flight_tick"] == 11


# ====================================================================== the command connection
def _server_side(bench, client) -> object:
    """The virtual bench's side of the backend's connection ``client``."""
    local = client.socket.getsockname()
    for conn in bench.connections():
        if conn.peername == local:
            return conn
    raise AssertionError(f"no server-side connection from {local}")


def test_the_command_has_a_connection_and_a_thread_of_its_own(backend, bench):
    """Default: reads on one TCP connection (the polling thread), valve and enable writes on a
    second (the command thread), so that a read never queues behind a write."""
    assert backend.describe()["command_connection"] == "own"
    backend.activate()
    _until(lambda: bench.status()["enabled"], what="the enable word, written on the command connection")
    assert backend._wclient is not None and backend._wclient is not backend._client
    assert backend._wclient.socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
    assert len(bench.connections()) == 2
    backend.apply(0, 12.0)
    _until(lambda: bench.status()["command_V"] > 11.0, what="the command on the bench")
    status = backend.status()
    assert status["command_transactions"] > 0 and status["poll_transactions"] >= status["readings"]
    assert status["transactions"] == status["command_transactions"] + status["poll_transactions"]


def test_reads_go_on_while_a_valve_write_hangs(backend, bench):
    """The point of the own command connection: a write that takes long (here held on purpose
    in the client) delays no reading; the reading counter keeps going meanwhile."""
    import threading

    backend.activate()
    _until(lambda: bench.status()["enabled"], what="enabled")
    client = backend._wclient
    held, release = threading.Event(), threading.Event()
    write = client.write_registers

    def slow_write(*args, **kwargs):
        held.set()
        release.wait(10.0)
        return write(*args, **kwargs)

    client.write_registers = slow_write
    try:
        backend.apply(0, 3.0)
        assert held.wait(WAIT_S), "the command thread did not write"
        readings = backend.status()["readings"]
        _until(lambda: backend.status()["readings"] >= readings + 20, what="readings while the write hangs")
        assert backend.status()["connected"]
    finally:
        release.set()
        client.write_registers = write
    _until(lambda: bench.status()["command_V"] > 2.5, what="the held command on the bench")


@pytest.mark.parametrize("which", ["command", "read"])
def test_losing_either_connection_goes_neutral_and_reconnects_both(backend, bench, which):
    """One connection reset by the bench (the other left open): a connection loss like any
    other: neutral requested, both connections closed and made again, neutral written first,
    the enable word restored, readings fresh again."""
    backend.activate()
    backend.apply(0, 20.0)
    _until(lambda: bench.status()["command_V"] > 19.0, what="the command on the bench")
    old = backend._wclient if which == "command" else backend._client
    _server_side(bench, old).abort()
    _until(lambda: backend.status()["connection_losses"] >= 1, what="the loss being seen", info=backend.status)
    _until(lambda: backend.status()["connected"], what="the reconnect", info=backend.status)
    _until(lambda: bench.status()["command_V"] == 0.0, what="neutral after the reconnect")
    status = backend.status()
    assert status["connection_losses"] == 1 and status["connects"] == 2, status
    assert backend._client is not old and backend._wclient is not old
    _until(lambda: len(bench.connections()) == 2, what="two connections again")
    assert bench.status()["enabled"]
    _until(lambda: np.isfinite(_sample(backend)[:4]).all(), what="fresh readings")
    backend.apply(0, 5.0)                                  # the new command connection writes
    _until(lambda: bench.status()["command_V"] > 4.5, what="a command after the reconnect")


class _LostRightAfterARead(ModbusBackend):
    """The command thread's connection loss lands right after a read of the polling thread
    (between the reply and the polling thread's next look at the connection state): what a
    reset of the command connection does when the polling thread is preempted there (the
    flaky ``[command]`` case above under FIFO benchmarks)."""

    lose_after: int = 0                 # the reading after which the loss comes (0: none)

    def _read_once(self, *args, **kwargs) -> None:
        super()._read_once(*args, **kwargs)
        if self.readings == self.lose_after:
            self._drop(ConnectionResetError("reset (the command connection, in the test)"), self._epoch)


@pytest.mark.parametrize("when", ["connected", "connecting"])
def test_a_loss_right_after_a_read_is_one_loss_and_one_reconnect(bench, when):
    """Connected: the loss is counted once and the reconnect once (connects 2; it used to
    count a connect for the lost connection too, then the reconnect: 3). Connecting (the loss
    after the first read of a new connection, before it was up): no loss (it never was up),
    no connect for it; the next connection is the one counted."""
    b = _LostRightAfterARead(BackendConfig(PLANT, check_period(2e-3), options={
        "port": bench.port, "connect_timeout_s": 10.0, "timeout_s": 0.5, "reconnect_min_s": 0.01}))
    b.lose_after = 1 if when == "connecting" else 20
    try:
        b.configure()
        _until(lambda: b.readings > b.lose_after + 5 and b.status()["connected"], what="readings after the loss",
               info=b.status)
        status = b.status()
        expected = (0, 1) if when == "connecting" else (1, 2)
        assert (status["connection_losses"], status["connects"]) == expected, status
        assert "reset (the command connection, in the test)" in status["last_error"]
        _until(lambda: len(bench.connections()) == 2, what="two connections")
    finally:
        b.close()


def test_a_shared_connection_reads_and_writes_on_one(bench):
    b = _backend(bench.port, command_connection="shared")
    b.configure()
    try:
        assert b.describe()["command_connection"] == "shared" and b._wclient is None
        b.activate()
        b.apply(0, 8.0)
        _until(lambda: bench.status()["command_V"] > 7.5, what="the command on the bench")
        assert len(bench.connections()) == 1
        assert b.status()["command_transactions"] == 0
        bench.inject("drop", duration_s=0.3)
        _until(lambda: b.status()["connection_losses"] >= 1, what="the loss")
        _until(lambda: b.status()["connected"], what="the reconnect")
        _until(lambda: bench.status()["command_V"] == 0.0, what="neutral after the reconnect")
    finally:
        b.close()
    status = bench.status()
    assert status["command_V"] == 0.0 and status["enabled"] is False


def test_the_command_connection_option_is_checked(bench, tmp_path):
    with pytest.raises(ConfigError, match=r"command_connection.*'both'.*own, shared"):
        _backend(bench.port, command_connection="both")
    path = _fc23_map(tmp_path)
    with pytest.raises(ConfigError, match=r"command_connection='own': with use_fc23=true .* allowed with it: shared"):
        _backend(bench.port, map_file=path, command_connection="own")
    assert _backend(bench.port, map_file=path).describe()["command_connection"] == "shared"


def test_a_refused_command_connection_names_the_shared_option(bench, monkeypatch):
    """A device that takes a single client: the first connection is taken, the second refused;
    configure fails with a BackendError saying what to set (and nothing is left open)."""
    opened, calls = [], []
    real_open = ModbusBackend._open

    def one_client_only(self):
        calls.append(1)
        if len(calls) % 2 == 0:                            # each second connection of an attempt
            raise ConnectionError("connection refused or no answer")
        opened.append(real_open(self))
        return opened[-1]

    monkeypatch.setattr(ModbusBackend, "_open", one_client_only)
    b = _backend(bench.port, connect_timeout_s=0.5, reconnect_min_s=0.01)
    with pytest.raises(BackendError, match=r"second connection \(valve commands\) failed.*command_connection: shared"):
        b.configure()
    assert opened and all(c.socket is None for c in opened)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")    # the thread ending
def test_a_command_thread_that_ends_is_a_connection_loss_and_is_replaced(backend, bench, monkeypatch):
    """Should the command thread ever end (here: an error no handler catches), no command would
    reach the bench while readings still came: the polling thread sees it, counts a connection
    loss (neutral, reconnect, disarmed above), and a new command thread writes again."""
    backend.activate()
    _until(lambda: bench.status()["enabled"], what="enabled")
    import threading

    original = ModbusBackend._write_once
    ended = []

    def end_once(self, client, epoch):
        if not ended:
            ended.append(threading.current_thread())
            raise SystemExit("the command thread ends")
        return original(self, client, epoch)

    monkeypatch.setattr(ModbusBackend, "_write_once", end_once)
    backend.apply(0, 6.0)
    _until(lambda: backend.status()["connection_losses"] >= 1, what="the loss", info=backend.status)
    _until(lambda: backend.status()["connected"], what="the reconnect", info=backend.status)
    assert ended and not ended[0].is_alive() and backend._writer is not ended[0] and backend._writer.is_alive()
    assert "command thread ended" in backend.status()["last_error"]
    backend.apply(0, 6.0)
    _until(lambda: bench.status()["command_V"] > 5.5, what="a command from the new command thread")
