"""The register-map codec (ehs_ros.backends.register_map): SI <-> registers both ways, for every
data type and every byte and word order, and the checks of the map file. No I/O."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from ehs_ros.backends.register_map import (TYPES, Block, Field, load_register_map)
from ehs_ros.config import ConfigError

ORDERS = [("big", "big"), ("big", "little"), ("little", "big"), ("little", "little")]   # (byte, word)


def _f(type_, byte="big", word="big", **kw) -> Field:
    return Field(name="x", table="input", address=0, type=type_, byte_order=byte, word_order=word, **kw)


# Known wire patterns: 0x12345678 as int32 / 1.0 as float32 (0x3F800000) / 0x1234 as uint16.
@pytest.mark.parametrize("byte,word,int32,float32,u16", [
    ("big", "big", [0x1234, 0x5678], [0x3F80, 0x0000], [0x1234]),           # ABCD
    ("big", "little", [0x5678, 0x1234], [0x0000, 0x3F80], [0x1234]),        # CDAB
    ("little", "big", [0x3412, 0x7856], [0x803F, 0x0000], [0x3412]),        # BADC
    ("little", "little", [0x7856, 0x3412], [0x0000, 0x803F], [0x3412]),     # DCBA
])
def test_wire_patterns_of_each_order(byte, word, int32, float32, u16):
    assert _f("int32", byte, word).raw_to_registers(0x12345678) == int32
    assert _f("uint32", byte, word).raw_to_registers(0x12345678) == int32
    assert _f("float32", byte, word).raw_to_registers(1.0) == float32
    assert _f("uint16", byte, word).raw_to_registers(0x1234) == u16
    assert _f("int16", byte, word).raw_to_registers(0x1234) == u16
    assert _f("int32", byte, word).registers_to_raw(int32) == 0x12345678
    assert _f("float32", byte, word).registers_to_raw(float32) == 1.0
    assert _f("uint16", byte, word).registers_to_raw(u16) == 0x1234


def test_signed_types_on_the_wire():
    assert _f("int16").raw_to_registers(-1) == [0xFFFF]
    assert _f("int16").registers_to_raw([0x8000]) == -32768
    assert _f("uint16").registers_to_raw([0x8000]) == 32768
    assert _f("int32").raw_to_registers(-2) == [0xFFFF, 0xFFFE]
    assert _f("int32", word="little").registers_to_raw([0xFFFE, 0xFFFF]) == -2
    assert _f("uint32").registers_to_raw([0xFFFF, 0xFFFE]) == 0xFFFFFFFE


_RAW = {
    "int16": st.integers(-(2 ** 15), 2 ** 15 - 1),
    "uint16": st.integers(0, 2 ** 16 - 1),
    "int32": st.integers(-(2 ** 31), 2 ** 31 - 1),
    "uint32": st.integers(0, 2 ** 32 - 1),
    "float32": st.floats(width=32, allow_nan=False, allow_infinity=False),
}


@pytest.mark.parametrize("type_", sorted(TYPES))
@pytest.mark.parametrize("byte,word", ORDERS)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_raw_round_trip_every_type_and_order(type_, byte, word, data):
    f = _f(type_, byte, word)
    raw = data.draw(_RAW[type_])
    regs = f.raw_to_registers(raw)
    assert len(regs) == f.count == TYPES[type_][1]
    assert all(0 <= r <= 0xFFFF for r in regs)
    assert f.registers_to_raw(regs) == raw


@pytest.mark.parametrize("type_", sorted(TYPES))
@pytest.mark.parametrize("byte,word", ORDERS)
def test_si_round_trip_with_scale_and_offset(type_, byte, word):
    f = _f(type_, byte, word, scale=0.5, offset=-3.0)       # SI = raw/2 - 3
    for si in (-3.0, 0.0, 7.5, 100.0):
        if type_.startswith("u") and si < -3.0:
            continue
        regs, clamped = f.encode(si)
        assert not clamped
        value, valid = f.decode(regs)
        assert valid and value == si
    # Integer types round to the nearest count; float32 keeps the fraction (to float32).
    regs, _ = f.encode(0.3)                                 # raw 6.6
    expected = 0.5 * 7 - 3.0 if type_ != "float32" else struct.unpack("f", struct.pack("f", 6.6))[0] * 0.5 - 3.0
    assert f.decode(regs)[0] == pytest.approx(expected, rel=0, abs=1e-12)


def test_encode_clamps_to_raw_limits_and_type_range_and_refuses_nan():
    valve = _f("int16", scale=100 / 27648, raw_min=-27648, raw_max=27648)
    assert valve.encode(100.0) == ([27648], False)
    assert valve.encode(250.0) == ([27648], True)
    regs, clamped = valve.encode(-1e9)
    assert clamped and valve.registers_to_raw(regs) == -27648
    assert valve.si_limits() == pytest.approx((-100.0, 100.0))
    assert _f("uint16").encode(-5.0) == ([0], True)
    assert valve.encode(110.0, within_limits=False) == ([30413], False)     # over the limits, within int16
    assert valve.encode(1e9, within_limits=False) == ([0x7FFF], True)
    assert _f("int16").encode(1e6) == ([0x7FFF], True)
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="must be finite"):
            valve.encode(bad)


def test_decode_outside_the_valid_range_is_invalid():
    p = _f("int16", scale=25e6 / 27648, raw_min=-346, raw_max=28512)
    assert p.decode([15483]) == pytest.approx((15483 * 25e6 / 27648, True))
    for wire in ([(-347) & 0xFFFF], [28513], [0x8000]):      # wire break, over range, -32768
        value, valid = p.decode(wire)
        assert not valid and math.isnan(value)
    nan = _f("float32").raw_to_registers(math.nan)
    assert _f("float32").decode(nan)[1] is False


# ---------------------------------------------------------------------- the map file
def test_the_default_map_is_a_4_20_mA_and_10_V_bench():
    m = load_register_map()
    p1 = m.signals["pressure_a"]
    assert p1.encode(14e6)[0] == [15483]                    # 14 MPa of a 0..25 MPa transducer
    lo, hi = p1.si_limits()
    assert lo == pytest.approx(-346 * 25e6 / 27648) and hi == pytest.approx(25.78125e6)
    y = m.signals["position"]
    assert y.encode(0.0)[0] == [0x0003, 0xD090]             # 250000 um = mid-stroke
    assert y.decode([0, 0]) == (-0.25, True)
    assert m.commands["valve"].si_limits() == pytest.approx((-100.0, 100.0))
    assert m.read_blocks() == [Block("input", 0, 7)]        # one request per poll
    assert m.status_mask("ready") == 1 and m.status_mask("watchdog") == 4
    assert m.connection["port"] == 5020


def _write(tmp_path, text: str) -> str:
    path = tmp_path / "map.yaml"
    path.write_text(text)
    return str(path)


BASE = """
signals:
  position: {table: input, address: 0, type: int32}
  pressure_a: {table: input, address: 2}
  pressure_b: {table: input, address: 3}
commands:
  valve: {table: holding, address: 0}
"""


def test_a_minimal_map_and_block_planning(tmp_path):
    m = load_register_map(_write(tmp_path, BASE + "  enable: {table: holding, address: 40}\n"))
    assert "velocity" not in m.signals and m.enable_on == 1
    assert m.read_blocks() == [Block("input", 0, 4)]
    far = BASE.replace("address: 3}", "address: 300}")
    assert load_register_map(_write(tmp_path, far)).read_blocks() == [Block("input", 0, 3), Block("input", 300, 1)]
    mixed = BASE.replace("pressure_b: {table: input", "pressure_b: {table: holding")
    assert load_register_map(_write(tmp_path, mixed)).read_blocks() == [Block("holding", 3, 1), Block("input", 0, 3)]


@pytest.mark.parametrize("change,message", [
    (("type: int32}", "type: int8}"),
     r"signals.position.type='int8': must be one of int16, uint16, int32, uint32, float32"),
    (("address: 2}", "address: 1}"), r"signals.pressure_a overlaps signals.position at input register 1"),
    (("table: input, address: 0,", "table: coil, address: 0,"),
     r"signals.position.table='coil': must be one of holding, input"),
    (("valve: {table: holding", "valve: {table: input"), r"commands.valve.table='input': must be one of holding"),
    (("  pressure_b: {table: input, address: 3}\n", ""), r"signals.pressure_b is required"),
    (("address: 3}", "address: 3, scale: 0}"), r"signals.pressure_b.scale=0: must be non-zero"),
    (("address: 3}", "address: 3, gain: 2}"), r"signals.pressure_b: unknown key 'gain'; allowed: table, address"),
    (("address: 3}", "address: -3}"), r"signals.pressure_b.address=-3: must be >= 0"),
    (("address: 3}", "address: 3, raw_min: 10, raw_max: 5}"), r"raw_min=10.0 must not exceed raw_max=5.0"),
    (("address: 3}", "address: 3, byte_order: middle}"), r"byte_order='middle': must be one of big, little"),
    (("pressure_b:", "pressure_c:"), r"signals entry='pressure_c': must be one of position, velocity"),
    (("commands:", "comands:"), r"unknown key 'comands'"),
])
def test_bad_maps_are_refused_naming_the_key(tmp_path, change, message):
    with pytest.raises(ConfigError, match=message):
        load_register_map(_write(tmp_path, BASE.replace(*change)))


def test_map_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_register_map("no_such_map.yaml")
    with pytest.raises(ConfigError, match="missing section 'commands'"):
        load_register_map(_write(tmp_path, "signals: {}\n"))
    status = BASE.replace("commands:", "  status: {table: input, address: 4}\ncommands:")
    with pytest.raises(ConfigError, match=r"status_bits.fault.bit=16: must be a bit number"):
        load_register_map(_write(tmp_path, status + "status_bits: {fault: {bit: 16, meaning: fault}}\n"))


@pytest.mark.parametrize("bits,message", [
    ("{fault: 1}", r"status_bits.fault=1: must be a mapping \{bit: 0..15, meaning: fault \| estop \| not_ready \| "
                   r"ignore\}"),                                    # the old form: a bit with no meaning
    ("{fault: {bit: 1, meaning: broken}}", r"status_bits.fault.meaning='broken': must be one of fault, estop, "
                                           r"not_ready, ignore"),
    ("{fault: {bit: 1}}", r"status_bits.fault: missing key 'meaning'"),
    ("{fault: {bit: 1, meaning: fault, when: low}}", r"status_bits.fault.when='low': must be one of set, clear"),
    ("{fault: {bit: 1, meaning: fault, polarity: set}}", r"status_bits.fault: unknown key 'polarity'"),
    ("{fault: {bit: 1, meaning: fault}, pump: {bit: 1, meaning: ignore}}",
     r"status_bits.pump: bit 1 is status_bits.fault already"),
])
def test_every_status_bit_declares_a_known_meaning(tmp_path, bits, message):
    status = BASE.replace("commands:", "  status: {table: input, address: 4}\ncommands:")
    with pytest.raises(ConfigError, match=message) as refused:
        load_register_map(_write(tmp_path, status + f"status_bits: {bits}\n"))
    assert "\n" not in str(refused.value)
    with pytest.raises(ConfigError, match=r"status_bits: the map reads no status word"):
        load_register_map(_write(tmp_path, BASE + "status_bits: {fault: {bit: 1, meaning: fault}}\n"))


def test_the_default_map_s_bits_and_their_conditions():
    m = load_register_map()
    assert {name: (b.bit, b.meaning, b.when) for name, b in m.status_bits.items()} == {
        "ready": (0, "not_ready", "clear"), "fault": (1, "fault", "set"), "watchdog": (2, "not_ready", "set"),
        "estop": (3, "estop", "set")}
    assert m.status_conditions(0b0001) == {}                            # ready, nothing else
    assert m.status_conditions(0b0000) == {"not_ready": "status bit 0 'ready' clear"}
    assert m.status_conditions(0b1110) == {"fault": "status bit 1 'fault' set", "estop": "status bit 3 'estop' set",
                                           "not_ready": "status bit 0 'ready' clear, status bit 2 'watchdog' set"}


# ------------------------------------------------------------------ the function-23 map file
def test_the_shipped_function_23_map_equals_its_generator_and_is_one_holding_block():
    """msgs_config/bench_modbus_fc23.yaml is fc23_variant() of the default map, as written by
    `python -m ehs_ros.backends.register_map --write`: the default map's signals mirrored into
    holding registers from 16 on, use_fc23 on, everything else the same."""
    from dataclasses import replace

    from ehs_ros.backends.register_map import FC23_MAP, fc23_map_text, main
    from ehs_ros.config import config_dir

    assert (config_dir() / FC23_MAP).read_text(encoding="utf-8") == fc23_map_text()
    assert main(["--check"]) == 0
    fc23, default = load_register_map(FC23_MAP), load_register_map()
    assert fc23.connection == {**default.connection, "use_fc23": True}
    assert fc23.signals == {name: replace(f, table="holding", address=f.address + 16)
                            for name, f in default.signals.items()}
    assert (fc23.commands, fc23.status_bits, fc23.plausibility, fc23.virtual_bench) == (
        default.commands, default.status_bits, default.plausibility, default.virtual_bench)
    assert [b.table for b in fc23.read_blocks()] == ["holding"]        # what use_fc23 requires


def test_the_function_23_map_file_header_gives_the_venvs_commands_that_work_from_a_clone():
    """The shipped file equals its generator's output, and its header's commands are the venv's
    (what scripts/setup creates in a clone), not a bare ``python -m`` that needs the package on
    some Python's path; the regenerate command, with --check for --write, finds the file current
    when run from the clone's root."""
    import subprocess
    import sys

    from ehs_ros.backends.register_map import FC23_MAP, fc23_map_text
    from ehs_ros.config import config_dir

    root = Path(__file__).resolve().parents[1]
    text = (root / "msgs_config" / FC23_MAP).read_text(encoding="utf-8")
    assert text == fc23_map_text() == (config_dir() / FC23_MAP).read_text(encoding="utf-8")
    header = [line for line in text.splitlines() if line.startswith("#")]
    variant = next(line for line in header if line.startswith("# Generated, do not edit: "))
    assert variant == ("# Generated, do not edit: .venv/bin/python -m ehs_ros.backends.register_map --fc23 "
                       "--map bench_modbus.yaml"), header
    regenerate = next(line for line in header if FC23_MAP in line and "--write" in line)
    regenerate = regenerate.partition(": ")[2].removesuffix(").")
    assert regenerate == ".venv/bin/python -m ehs_ros.backends.register_map --write", header
    assert not any(" python -m" in line for line in header), header
    module = regenerate.split()[2]
    check = subprocess.run([sys.executable, "-m", module, "--check"], cwd=root, capture_output=True, text=True,
                           timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr


def test_the_function_23_map_of_any_map_from_the_command_line(tmp_path, monkeypatch, capsys):
    import shutil

    import ehs_ros.config
    from ehs_ros.backends.register_map import FC23_MAP, fc23_map_text, main

    out = tmp_path / "my_bench_fc23.yaml"
    assert main(["--fc23", "--map", "bench_modbus.yaml", "--offset", "100", "--output", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == fc23_map_text("bench_modbus.yaml", 100)
    assert load_register_map(str(out)).signals["position"].address == 100 + load_register_map().signals[
        "position"].address
    capsys.readouterr()
    assert main(["--fc23"]) == 0 and capsys.readouterr().out == fc23_map_text()
    assert main(["--fc23", "--map", "no_such_map.yaml"]) == 2
    assert "config file 'no_such_map.yaml' not found" in capsys.readouterr().err
    assert main(["--fc23", "--offset", "-1"]) == 2
    assert "--offset=-1: must be >= 0" in capsys.readouterr().err
    assert main(["--fc23", "--offset", "0"]) == 2 and capsys.readouterr().err == (
        "register_map: error: the function-23 variant of bench_modbus.yaml (--offset 0): commands.valve overlaps "
        "signals.position at holding register 0\n")
    # a stale shipped file: --check says so (exit 1), --write regenerates it
    monkeypatch.setattr(ehs_ros.config, "config_dir", lambda: tmp_path)
    shutil.copy(Path(__file__).resolve().parents[1] / "msgs_config" / "bench_modbus.yaml", tmp_path)
    (tmp_path / FC23_MAP).write_text("# edited by hand\n", encoding="utf-8")
    assert main(["--check"]) == 1
    assert main(["--write"]) == 0 and main(["--check"]) == 0


# ------------------------------------------------------------------ the backend's reply decoder
def _block_bytes(regs: list[int]) -> bytes:
    return b"".join(int(r).to_bytes(2, "big") for r in regs)      # registers as on the wire


@pytest.mark.parametrize("type_", sorted(TYPES))
@pytest.mark.parametrize("byte,word", ORDERS)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_the_block_decoder_agrees_with_field_decode(type_, byte, word, data):
    """ehs_ros.backends.modbus_link.BlockDecoder (the backend's decode of a reply's bytes) gives
    what Field.decode gives, for every type and order, at any place in a block, with scale,
    offset and raw limits: the same SI value, the same validity (NaN when invalid)."""
    from ehs_ros.backends.modbus_link import BlockDecoder

    raw = data.draw(_RAW[type_])
    lo, hi = sorted(data.draw(_RAW[type_]) for _ in range(2))
    limited = data.draw(st.booleans())
    f = Field(name="pressure_a", table="input", address=data.draw(st.integers(3, 9)), type=type_, byte_order=byte,
              word_order=word, scale=data.draw(st.sampled_from([1.0, -0.5, 904.2245370370371, 1e-6])),
              offset=data.draw(st.sampled_from([0.0, -0.25, 3.0])),
              raw_min=lo if limited else None, raw_max=hi if limited else None)
    block = Block("input", 2, f.address - 2 + f.count + data.draw(st.integers(0, 3)))
    regs = [data.draw(st.integers(0, 0xFFFF)) for _ in range(block.count)]
    regs[f.address - block.start:f.address - block.start + f.count] = f.raw_to_registers(raw)
    si: dict[str, float] = {}
    got_raw: dict[str, bytes] = {}
    invalid: list[str] = []
    BlockDecoder(block, {f.name: f}).decode(_block_bytes(regs), si, got_raw, invalid)
    value, valid = f.decode(regs[f.address - block.start:f.address - block.start + f.count])
    assert (f.name not in invalid) is valid
    assert (math.isnan(si[f.name]) and math.isnan(value)) if not valid else si[f.name] == value
    assert got_raw[f.name] == _block_bytes(f.raw_to_registers(raw))


@pytest.mark.parametrize("byte,word", ORDERS)
def test_the_block_decoder_on_a_whole_map_and_nan_floats(byte, word):
    from ehs_ros.backends.modbus_link import BlockDecoder

    m = load_register_map()
    fields = {name: Field(name=name, table=f.table, address=f.address, type=f.type, scale=f.scale, offset=f.offset,
                          byte_order=byte, word_order=word, raw_min=f.raw_min, raw_max=f.raw_max)
              for name, f in m.signals.items()}
    values = {"position": 0.01, "velocity": -0.125, "pressure_a": 4.7e6, "pressure_b": 30e6, "status": 5}
    regs = [0] * 7
    for name, f in fields.items():
        regs[f.address:f.address + f.count] = f.encode(values[name], within_limits=False)[0]
    si: dict[str, float] = {}
    invalid: list[str] = []
    (decoder,) = [BlockDecoder(b, fields) for b in m.read_blocks()]
    decoder.decode(_block_bytes(regs), si, {}, invalid)
    assert si["position"] == pytest.approx(0.01, abs=1e-6) and si["velocity"] == -0.125
    assert si["pressure_a"] == pytest.approx(4.7e6, abs=1e3) and si["status"] == 5
    assert math.isnan(si["pressure_b"]) and invalid == ["pressure_b"]          # 30 MPa: over 20.5 mA
    regs[2:4] = fields["velocity"].raw_to_registers(math.nan)
    invalid.clear()
    decoder.decode(_block_bytes(regs), si, {}, invalid)
    assert math.isnan(si["velocity"]) and "velocity" in invalid
