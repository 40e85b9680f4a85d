"""The virtual bench: the I/O-free BenchModel (fake clock), fault specs, the JSON control port
and the ``ehs-ros virtual-bench`` command (real TCP on loopback, no ROS)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from ehs_ros.backends.register_map import load_register_map
from ehs_ros.config import ConfigError
from ehs_ros.model import PlantParameters, new_cache, plant_advance
from ehs_ros.virtual_bench import BenchModel, VirtualBench, parse_fault_spec
from ehs_ros.validation import check_period

MAP = load_register_map()


class Clock:
    def __init__(self) -> None:
        self.t = 1_000_000_000

    def __call__(self) -> int:
        return self.t


def _model(**kw) -> tuple[BenchModel, Clock]:
    clock = Clock()
    return BenchModel(MAP, PlantParameters(), clock=clock, **kw), clock


def _write_valve(model: BenchModel, u: float) -> None:
    regs, _ = MAP.commands["valve"].encode(u)
    model.write(MAP.commands["valve"].address, regs)


def _enable(model: BenchModel, on: bool = True) -> None:
    f = MAP.commands["enable"]
    model.write(f.address, f.raw_to_registers(MAP.enable_on if on else MAP.enable_off))


def _signal(model: BenchModel, name: str) -> float:
    f = MAP.signals[name]
    regs = model.read(f.table, f.address, f.count)
    return f.decode(regs)[0]


def test_the_model_integrates_in_clock_time_with_the_command_held():
    model, clock = _model(watchdog_s=0.0)
    _enable(model)
    _write_valve(model, 20.0)
    u = model.command_V                       # 20 V as the int16 register holds it
    assert u == pytest.approx(20.0, abs=0.002)
    clock.t += 3_000_000                      # 3 ms later
    model.refresh()
    plant = PlantParameters()
    x = plant.initial_state()
    plant_advance(0.0, 3e-3, x, u, 300, plant.packed(), new_cache())
    assert np.array_equal(model.x, x)
    y = _signal(model, "position")
    assert abs(y - x[0]) <= 1e-6              # 1 um resolution


def test_the_valve_acts_only_while_enabled_and_the_watchdog_is_fed():
    model, clock = _model(watchdog_s=0.1)
    _write_valve(model, 50.0)                 # not enabled: no flow
    clock.t += 50_000_000
    assert model.valve_V == 0.0 and model.status_word(clock.t) & MAP.status_mask("ready") == 0
    _enable(model)
    _write_valve(model, 50.0)
    assert model.valve_V == pytest.approx(50.0, abs=0.002)
    assert model.status_word(clock.t) == MAP.status_mask("ready")
    clock.t += 150_000_000                    # no write for 0.15 s > 0.1 s
    assert model.valve_V == 0.0
    assert model.status_word(clock.t) == MAP.status_mask("watchdog")
    _write_valve(model, 50.0)                 # a write re-feeds it
    assert model.valve_V > 0
    model.inject("fault", duration_s=0.01)    # e-stop pressed
    assert model.valve_V == 0.0 and model.status_word(clock.t) & MAP.status_mask("fault")
    clock.t += 20_000_000
    assert model.valve_V > 0


def test_freeze_holds_the_registers_and_spike_offsets_one_reading():
    model, clock = _model(watchdog_s=0.0)
    _enable(model)
    _write_valve(model, 30.0)
    f = MAP.signals["pressure_a"]
    model.inject("freeze", signal="pressure_a", duration_s=0.05)
    frozen = model.read(f.table, f.address, 1)
    clock.t += 20_000_000
    assert model.read(f.table, f.address, 1) == frozen
    clock.t += 40_000_000                     # the freeze is over
    assert model.read(f.table, f.address, 1) != frozen
    y0 = _signal(model, "position")
    model.inject("spike", signal="position", value=0.02)
    assert _signal(model, "position") == pytest.approx(y0 + 0.02, abs=2e-6)
    assert _signal(model, "position") == pytest.approx(y0, abs=2e-6)
    assert model.status()["faults"] == []


@pytest.mark.parametrize("type_", ["int16", "uint16", "int32", "uint32", "float32"])
@pytest.mark.parametrize("byte_order,word_order", [("big", "big"), ("big", "little"), ("little", "big"),
                                                   ("little", "little")])
def test_the_fast_signal_encoder_gives_the_field_s_own_registers(type_, byte_order, word_order):
    from ehs_ros.backends.register_map import Field
    from ehs_ros.virtual_bench import signal_encoder

    f = Field("x", "input", 0, type=type_, scale=1e-3 if type_ != "float32" else 1.0, offset=-0.5,
              byte_order=byte_order, word_order=word_order, raw_min=0 if type_ != "float32" else None)
    encode, raw = signal_encoder(f), signal_encoder(f, raw=True)
    rng = np.random.default_rng(3)
    values = [0.0, -0.5, 0.4995, 1e12, -1e12, 3.0e38, 12.3456, -7.25, *rng.normal(0, 50, 200)]
    for value in values:
        assert encode(value) == f.encode(value, within_limits=False)[0], value
    for value in (0, 1, 7, 0x7FFF, 65535 if type_.startswith("u") else -3):
        assert raw(value) == f.raw_to_registers(value)
    with pytest.raises(ValueError, match="must be finite"):
        encode(float("nan"))


def test_noise_flickers_the_integer_signals():
    model, clock = _model(noise_counts=1.0, seed=1)
    f = MAP.signals["pressure_a"]
    seen = {tuple(model.read(f.table, f.address, 1)) for _ in range(50)}
    assert len(seen) > 1


@pytest.mark.parametrize("spec,at,request_", [
    ("drop@5+2", 5.0, {"inject": "drop", "duration_s": 2.0}),
    ("freeze:pressure_a@3+1", 3.0, {"inject": "freeze", "signal": "pressure_a", "duration_s": 1.0}),
    ("spike:position=0.01@4", 4.0, {"inject": "spike", "signal": "position", "value": 0.01}),
    ("delay=0.03@2+1", 2.0, {"inject": "delay", "value": 0.03, "duration_s": 1.0}),
    ("silence", 0.0, {"inject": "silence"}),
])
def test_fault_specs(spec, at, request_):
    assert parse_fault_spec(spec, MAP) == (at, request_)


@pytest.mark.parametrize("spec,message", [
    ("explode@1", r"fault 'explode' unknown; allowed: drop, silence, delay, freeze, spike, fault"),
    ("freeze:force@1", r"fault freeze: signal='force' unknown; allowed: position, velocity, pressure_a"),
    ("freeze@1", r"fault freeze: signal=None unknown"),
    ("spike:position@1", r"fault spike: value=None must be a finite number"),
    ("delay=-1@1", r"fault delay: value=-1.0 must be >= 0"),
    ("drop=3@1", r"fault drop: takes no value"),
    ("drop@x", r"start 'x' is not a number"),
    ("drop@1+nan", r"duration 'nan' must be finite"),
    ("@@", r"expected KIND\[:SIGNAL\]"),
])
def test_bad_fault_specs_are_refused_with_the_reason(spec, message):
    with pytest.raises(ConfigError, match=message):
        parse_fault_spec(spec, MAP)


def test_the_control_port_speaks_json_lines():
    with VirtualBench(port=0, noise_counts=0.0) as bench:  # noqa: SIM117 - one with would re-indent the whole test
        with socket.create_connection(("127.0.0.1", bench.control_port), timeout=10) as s:
            stream = s.makefile("rw")

            def ask(obj) -> dict:
                stream.write((obj if isinstance(obj, str) else json.dumps(obj)) + "\n")
                stream.flush()
                return json.loads(stream.readline())

            assert ask({"inject": "freeze", "signal": "pressure_b", "duration_s": 5}) == {"ok": True}
            faults = ask({"status": True})["status"]["faults"]
            assert [f["kind"] for f in faults] == ["freeze"] and faults[0]["signal"] == "pressure_b"
            assert ask({"clear": "all"}) == {"ok": True, "cleared": 1}
            bad = ask({"inject": "freeze", "signal": "nope"})
            assert bad["ok"] is False and "signal='nope' unknown" in bad["error"]
            assert ask("not json")["ok"] is False
            assert "expected a key inject" in ask({"hello": 1})["error"]


def test_stopping_with_a_control_client_connected_prints_no_traceback():
    from ehs_ros.virtual_bench import spawn

    proc, ready = spawn(stderr=subprocess.PIPE)
    try:
        client = socket.create_connection(("127.0.0.1", ready["control_port"]), timeout=10)
        client.sendall(b'{"status": true}\n')
        assert client.makefile("r").readline()          # served; the connection stays open
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    client.close()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "CancelledError" not in err, err


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ehs_ros.cli", "virtual-bench", *args], capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_the_command_serves_and_stops_after_its_duration():
    proc = _cli("--port", "0", "--duration", "1.0", "--fault", "freeze:pressure_a@0.2+0.3")
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert lines[0]["virtual_bench"] == "listening" and lines[0]["port"] > 0
    assert lines[0]["faults_scheduled"] == [{"inject": "freeze", "signal": "pressure_a", "duration_s": 0.3}]
    assert lines[-1]["virtual_bench"] == "stopped"


@pytest.mark.parametrize("args,message", [
    (("--fault", "boom"), "fault 'boom' unknown"),
    (("--port", "70000"), "--port=70000: must be 0..65535"),
    (("--map", "nope.yaml"), "config file 'nope.yaml' not found"),
    (("--watchdog", "nan"), "--watchdog=nan: must be a finite number in [0, 1e+09]"),
    (("--realtime-priority", "100"), "--realtime-priority=100: allowed 0 (off) or 1..99 (SCHED_FIFO)"),
])
def test_the_command_refuses_bad_input_in_one_line(args, message):
    proc = _cli(*args)
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_a_busy_port_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = _cli("--port", str(port), "--duration", "1")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert f"127.0.0.1:{port}" in proc.stderr and "Traceback" not in proc.stderr


def test_spawn_serves_the_map_in_its_own_process_and_stops_on_sigterm():
    from ehs_ros.backends import BackendConfig, create_backend
    from ehs_ros.virtual_bench import spawn

    proc, ready = spawn()
    try:
        assert ready["port"] > 0 and ready["control_port"] > 0
        b = create_backend("modbus", BackendConfig(PlantParameters(), check_period(2e-3),
                                                   options={"port": ready["port"], "connect_timeout_s": 20.0}))
        b.configure()
        assert b.status()["connected"]
        b.close()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert json.loads(out.splitlines()[-1])["virtual_bench"] == "stopped"


def _policy(pid: int) -> tuple[int, int]:
    """(scheduling policy, realtime priority) of a process (/proc/PID/stat fields 41, 40)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[38]), int(fields[37])


def test_the_command_serves_at_the_realtime_priority_asked_for():
    """--realtime-priority N: every thread of the server at SCHED_FIFO N (it has to wake up to
    answer each poll), the connections' and the control client's threads started later too,
    and the CPU wake-up latency request held; where SCHED_FIFO is refused,
    a warning and normal scheduling (the bench still serves)."""
    from ehs_ros.virtual_bench import spawn

    from pymodbus.client import ModbusTcpClient

    proc, ready = spawn(["--realtime-priority", "7", "--duration", "60"], stderr=subprocess.PIPE)
    clients = [ModbusTcpClient("127.0.0.1", port=ready["port"], timeout=10.0, retries=0) for _ in range(2)]
    try:
        for client in clients:          # each connection's serving thread, started after the priority
            assert client.connect()
            assert not client.read_input_registers(0, count=2, device_id=1).isError()
        control = socket.create_connection(("127.0.0.1", ready["control_port"]), timeout=10)
        control.sendall(b'{"status": true}\n')
        assert json.loads(control.makefile().readline())["ok"]
        tasks = os.listdir(f"/proc/{proc.pid}/task")
        assert len(tasks) >= 7          # main, tick, accept, control accept, control client, two connections
        granted = ready["scheduling"].startswith("SCHED_FIFO 7")
        if granted:
            assert "CPU wake-up latency" in ready["scheduling"]
            for tid in tasks:
                policy, priority = _policy(int(tid))
                assert policy == os.SCHED_FIFO and priority == 7, (tid, policy, priority)
        else:
            assert "refused" in ready["scheduling"], ready
        control.close()
    finally:
        for client in clients:
            client.close()
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert ("warning: SCHED_FIFO 7 refused" in err) is not granted


def test_the_command_schedules_normally_by_default():
    from ehs_ros.virtual_bench import spawn

    proc, ready = spawn(preexec_fn=lambda: os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)))
    try:
        assert ready["scheduling"] == "normal scheduling"
        assert _policy(proc.pid)[0] == os.SCHED_OTHER
    finally:
        proc.terminate()            # at once after the 'listening' line: its SIGTERM handler is already there
        proc.wait(60)
    assert proc.returncode == 0


def test_each_connection_has_a_thread_of_its_own_and_a_held_request_holds_only_it():
    """A thread per connection: a read held by a delay fault on one connection's thread does
    not hold the other connection's requests (the silence fault below holds both: it is the
    bench's); TCP_NODELAY on the server's side; a connection closed by its client ends its
    thread."""
    import threading
    import time

    from pymodbus.client import ModbusTcpClient

    with VirtualBench(port=0, seed=1) as vb:
        a = ModbusTcpClient("127.0.0.1", port=vb.port, timeout=10.0, retries=0)
        b = ModbusTcpClient("127.0.0.1", port=vb.port, timeout=10.0, retries=0)
        assert a.connect() and b.connect()
        try:
            assert not a.read_input_registers(0, count=2, device_id=1).isError()
            assert not b.read_input_registers(0, count=2, device_id=1).isError()
            conns = vb.connections()
            assert len(conns) == 2 and len({c.thread.name for c in conns}) == 2
            assert all(c.thread.name.startswith("virtual-bench-conn-") and c.thread.is_alive() for c in conns)
            assert all(c.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) for c in conns)
            vb.inject("delay", value=3.0, duration_s=0.2)     # a's next read waits 3 s
            held = threading.Thread(target=lambda: a.read_input_registers(0, count=2, device_id=1))
            held.start()
            time.sleep(0.3)                                    # the delay fault is over; a's read still held
            assert held.is_alive()
            valve = MAP.commands["valve"]
            assert not b.write_registers(valve.address, valve.encode(1.0)[0], device_id=1).isError()
            assert held.is_alive()                             # b was answered meanwhile
            held.join(30)
        finally:
            a.close()
            b.close()
        deadline = time.monotonic() + 30
        while vb.connections() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert vb.connections() == []
        for conn in conns:
            conn.thread.join(30)
            assert not conn.thread.is_alive()


def test_the_timing_log_holds_each_request_with_its_function_code():
    """The control port's timing_log (bench/bench_modbus.py tells a slow reply's part from it):
    one row per request, handed over before answered, one after the other, on two connections
    at once."""
    import time

    from pymodbus.client import ModbusTcpClient

    with VirtualBench(port=0, seed=1) as vb:
        reader = ModbusTcpClient("127.0.0.1", port=vb.port, timeout=5.0, retries=0)
        writer = ModbusTcpClient("127.0.0.1", port=vb.port, timeout=5.0, retries=0)
        assert reader.connect() and writer.connect()
        before = time.monotonic_ns()
        try:
            valve = MAP.commands["valve"]
            for _ in range(10):
                assert not reader.read_input_registers(0, count=2, device_id=1).isError()
                assert not writer.write_registers(valve.address, valve.encode(0.0)[0], device_id=1).isError()
        finally:
            reader.close()
            writer.close()
        with socket.create_connection(("127.0.0.1", vb.control_port), timeout=10) as s:
            s.sendall(b'{"timing_log": true}\n')
            reply = json.loads(s.makefile().readline())
    assert reply["ok"] is True
    log = sorted(reply["log"])            # two connections' threads: the rows in arrival order
    assert [fc for _, _, fc in log] == [4, 16] * 10
    assert all(before <= arrived <= answered for arrived, answered, _ in log)
    assert all(a[1] <= b[0] for a, b in zip(log, log[1:]))        # one request after the other
