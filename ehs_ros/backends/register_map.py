"""The bench's Modbus register map and the codec between SI values and 16-bit registers.

ROS-free and I/O-free: what the Modbus backend (:mod:`ehs_ros.backends.modbus`) and the
virtual bench (:mod:`ehs_ros.virtual_bench`) share, so both sides of the wire use one
implementation. The map is a YAML file (default ``msgs_config/bench_modbus.yaml``, which
documents every key).

A *field* is one value in one or two consecutive registers of a table (``holding`` or
``input``), of type int16, uint16, int32, uint32 or float32, with

    SI = raw * scale + offset            (reading)
    raw = round((SI - offset) / scale)   (writing; clamped to [raw_min, raw_max])

``byte_order`` is the order of the two bytes inside each register (Modbus itself is ``big``:
high byte first); ``word_order`` the order of the two registers of a 32-bit value (``big``:
high word first). The four combinations are the usual ABCD (big/big), CDAB (big bytes,
little words), BADC (little bytes, big words) and DCBA (little/little). A raw reading outside
[raw_min, raw_max] is invalid (e.g. a 4-20 mA loop below 3.8 mA: wire break, NAMUR NE 43).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, replace
from typing import Any
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from ..config import ConfigError, config_path, load_mapping
from .plausibility import parse_limits
from ..validation import check_choice, check_number, refusal

DEFAULT_MAP = "bench_modbus.yaml"
#: The generator's command as a generated file's header gives it: the venv's Python (what
#: ``bash scripts/setup`` creates in a clone), as ehs_ros.nodes.parameters' headers do.
GENERATOR_COMMAND = ".venv/bin/python -m ehs_ros.backends.register_map"
#: The function-23 variant of DEFAULT_MAP, generated (``GENERATOR_COMMAND --write``).
FC23_MAP = "bench_modbus_fc23.yaml"
TABLES = ("holding", "input")
ORDERS = ("big", "little")
#: type -> (struct code, registers, lowest raw, highest raw)
TYPES: dict[str, tuple[str, int, float, float]] = {
    "int16": ("h", 1, -(2 ** 15), 2 ** 15 - 1),
    "uint16": ("H", 1, 0, 2 ** 16 - 1),
    "int32": ("i", 2, -(2 ** 31), 2 ** 31 - 1),
    "uint32": ("I", 2, 0, 2 ** 32 - 1),
    "float32": ("f", 2, -3.4028234663852886e38, 3.4028234663852886e38),
}
#: The measured signals the backend reads (velocity and status are optional).
SIGNALS = ("position", "velocity", "pressure_a", "pressure_b", "status")
REQUIRED_SIGNALS = ("position", "pressure_a", "pressure_b")
#: What the backend writes (enable is optional).
COMMANDS = ("valve", "enable")
REQUIRED_COMMANDS = ("valve",)
#: What a status bit means to the stack (each bit of the map declares one; ``when`` says
#: whether the bit *set* or *clear* is that condition):
#: ``fault`` and ``estop`` latch the plant neutral and disarmed until a reset after the bit
#: cleared; ``not_ready`` while armed disarms it (neutral, re-arm once ready; no reset);
#: ``ignore`` is read and reported only (ehs_ros.loop.supervisor, "Bench status").
STATUS_MEANINGS = ("fault", "estop", "not_ready", "ignore")
STATUS_WHEN = ("set", "clear")
STATUS_BIT_KEYS = ("bit", "meaning", "when")
#: Modbus allows at most 125 registers in one read request.
MAX_READ = 125


@dataclass(frozen=True)
class Field:
    """One value on the bus; see the module docstring for the conversion."""

    name: str
    table: str
    address: int
    type: str = "int16"
    scale: float = 1.0
    offset: float = 0.0
    byte_order: str = "big"
    word_order: str = "big"
    raw_min: float | None = None
    raw_max: float | None = None
    unit: str = ""
    #: The sensor's total error band, +- SI (linearity, hysteresis, noise, temperature drift),
    #: as its data sheet gives it; 0 = not declared.
    accuracy: float = 0.0

    @property
    def count(self) -> int:
        """Registers the field occupies."""
        return TYPES[self.type][1]

    @property
    def raw_limits(self) -> tuple[float, float]:
        """[lowest, highest] raw value: the map's raw_min/raw_max within the type's range."""
        _, _, lo, hi = TYPES[self.type]
        return (lo if self.raw_min is None else max(lo, self.raw_min),
                hi if self.raw_max is None else min(hi, self.raw_max))

    # ------------------------------------------------------------------ raw <-> registers
    def raw_to_registers(self, raw: float) -> list[int]:
        code = TYPES[self.type][0]
        data = struct.pack(">" + code, raw if code == "f" else int(raw))
        words = [data[i:i + 2] for i in range(0, len(data), 2)]
        if self.word_order == "little":
            words.reverse()
        if self.byte_order == "little":
            words = [w[::-1] for w in words]
        return [int.from_bytes(w, "big") for w in words]

    def registers_to_raw(self, registers: Iterable[int]) -> float:
        regs = list(registers)
        if len(regs) != self.count:
            raise ValueError(f"field {self.name}: needs {self.count} register(s), got {len(regs)}")
        words = [int(r).to_bytes(2, "big") for r in regs]
        if self.byte_order == "little":
            words = [w[::-1] for w in words]
        if self.word_order == "little":
            words.reverse()
        return struct.unpack(">" + TYPES[self.type][0], b"".join(words))[0]

    # ------------------------------------------------------------------ SI <-> registers
    def decode(self, registers: Iterable[int]) -> tuple[float, bool]:
        """(SI value, valid): invalid (NaN) when the raw value is outside [raw_min, raw_max]
        or not finite (float32)."""
        raw = self.registers_to_raw(registers)
        lo, hi = self.raw_limits
        if not (math.isfinite(raw) and lo <= raw <= hi):
            return math.nan, False
        return raw * self.scale + self.offset, True

    def encode(self, value: float, within_limits: bool = True) -> tuple[list[int], bool]:
        """(registers, clamped): the SI value as raw (rounded for integer types), clamped to
        the raw limits (within_limits=False: only to the type's range, as a sensor that has
        failed can read). A non-finite value is refused (ValueError)."""
        if not math.isfinite(value):
            raise ValueError(f"field {self.name}: value {value!r} must be finite")
        raw = (value - self.offset) / self.scale
        lo, hi = self.raw_limits if within_limits else TYPES[self.type][2:]
        if self.type != "float32":
            raw = float(round(raw))
        clamped = not lo <= raw <= hi
        raw = min(max(raw, lo), hi)
        return self.raw_to_registers(raw), clamped

    def tolerance(self) -> float:
        """How far a reading may lie from the true value [SI]: the declared accuracy plus one
        count (the quantization of the integer types; none for float32)."""
        return self.accuracy + (0.0 if self.type == "float32" else abs(self.scale))

    def si_limits(self) -> tuple[float, float]:
        """The SI values of the raw limits, ordered."""
        lo, hi = self.raw_limits
        a, b = lo * self.scale + self.offset, hi * self.scale + self.offset
        return (min(a, b), max(a, b))


@dataclass(frozen=True)
class StatusBit:
    """One bit of the status word: its ``name`` in the map, its number ``bit`` (0..15), its
    ``meaning`` (:data:`STATUS_MEANINGS`) and ``when`` the condition holds (``set``: the bit
    is 1; ``clear``: the bit is 0, e.g. a ready bit that means not ready when clear)."""

    name: str
    bit: int
    meaning: str
    when: str = "set"

    @property
    def mask(self) -> int:
        return 1 << self.bit

    def holds(self, word: int) -> bool:
        """The bit's condition holds in status ``word``."""
        return bool(word & self.mask) == (self.when == "set")

    def describe(self) -> str:
        return f"status bit {self.bit} {self.name!r} {'set' if self.when == 'set' else 'clear'}"


@dataclass(frozen=True)
class Block:
    """One read request: ``count`` registers of ``table`` from ``start``."""

    table: str
    start: int
    count: int


@dataclass(frozen=True)
class RegisterMap:
    """The map file, checked: connection settings, signals read, commands written."""

    source: str
    connection: Mapping[str, Any]
    signals: Mapping[str, Field]
    commands: Mapping[str, Field]
    enable_on: int = 1
    enable_off: int = 0
    status_bits: Mapping[str, StatusBit] = field(default_factory=dict)
    virtual_bench: Mapping[str, Any] = field(default_factory=dict)
    plausibility: Mapping[str, Any] = field(default_factory=dict)

    def read_blocks(self) -> list[Block]:
        """The signals grouped into as few read requests as possible (per table, contiguous
        runs, gaps of up to 8 unused registers bridged, at most MAX_READ registers each)."""
        blocks: list[Block] = []
        for table in TABLES:
            spans = sorted((f.address, f.address + f.count) for f in self.signals.values() if f.table == table)
            start: int | None = None
            end = 0
            for a, b in spans:
                if start is not None and a - end <= 8 and b - start <= MAX_READ:
                    end = max(end, b)
                    continue
                if start is not None:
                    blocks.append(Block(table, start, end - start))
                start, end = a, b
            if start is not None:
                blocks.append(Block(table, start, end - start))
        return blocks

    @staticmethod
    def slice(field_: Field, block: Block, registers: list[int]) -> list[int]:
        i = field_.address - block.start
        return registers[i:i + field_.count]

    def status_mask(self, bit: str) -> int:
        return self.status_bits[bit].mask if bit in self.status_bits else 0

    def status_conditions(self, word: int) -> dict[str, str]:
        """The conditions (meaning -> the bits that say so, one line) that status ``word``
        holds; ``ignore`` bits are left out."""
        found: dict[str, list[str]] = {}
        for b in self.status_bits.values():
            if b.meaning != "ignore" and b.holds(word):
                found.setdefault(b.meaning, []).append(b.describe())
        return {meaning: ", ".join(bits) for meaning, bits in found.items()}

    def with_connection(self, **changes: Any) -> RegisterMap:
        return replace(self, connection={**self.connection, **changes})


# ====================================================================== loading
def _number(where: str, value: Any, *, integer: bool = False, positive: bool = False,
            nonzero: bool = False) -> float:
    number = check_number(where, value, minimum=0.0 if positive else None)
    if integer and not number.is_integer():
        raise refusal(where, value, "a whole number")
    if nonzero and number == 0:
        raise refusal(where, value, "non-zero")
    return int(number) if integer else number


def _whole(where: str, value: Any) -> int:
    """A whole number >= 0 (a register address, a bit number, a register value)."""
    return int(_number(where, value, integer=True, positive=True))


def _choice(where: str, value: Any, allowed: Iterable[str]) -> str:
    return check_choice(where, value, allowed)


FIELD_KEYS = ("table", "address", "type", "scale", "offset", "byte_order", "word_order", "raw_min", "raw_max",
              "unit", "accuracy")


def parse_field(where: str, name: str, data: Any, defaults: Mapping[str, Any], tables: Iterable[str]) -> Field:
    """A Field from its map entry; errors name ``where`` (e.g. 'bench_modbus.yaml: signals.position')."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: must be a mapping with keys {', '.join(FIELD_KEYS)}")
    for key in data:
        if key not in FIELD_KEYS:
            raise ConfigError(f"{where}: unknown key {key!r}; allowed: {', '.join(FIELD_KEYS)}")
    for key in ("table", "address"):
        if key not in data:
            raise ConfigError(f"{where}: missing key {key!r}")
    merged = {**{k: v for k, v in defaults.items() if k in ("byte_order", "word_order")}, **data}
    f = Field(
        name=name,
        table=_choice(f"{where}.table", merged["table"], tables),
        address=_whole(f"{where}.address", merged["address"]),
        type=_choice(f"{where}.type", merged.get("type", "int16"), TYPES),
        scale=_number(f"{where}.scale", merged.get("scale", 1.0), nonzero=True),
        offset=_number(f"{where}.offset", merged.get("offset", 0.0)),
        byte_order=_choice(f"{where}.byte_order", merged.get("byte_order", "big"), ORDERS),
        word_order=_choice(f"{where}.word_order", merged.get("word_order", "big"), ORDERS),
        raw_min=None if merged.get("raw_min") is None else _number(f"{where}.raw_min", merged["raw_min"]),
        raw_max=None if merged.get("raw_max") is None else _number(f"{where}.raw_max", merged["raw_max"]),
        unit=str(merged.get("unit", "")),
        accuracy=_number(f"{where}.accuracy", merged.get("accuracy", 0.0), positive=True),
    )
    if f.address + f.count > 65536:
        raise ConfigError(f"{where}.address={f.address}: a {f.type} needs {f.count} registers below 65536")
    lo, hi = f.raw_limits
    if lo > hi:
        raise ConfigError(f"{where}: raw_min={f.raw_min!r} must not exceed raw_max={f.raw_max!r} "
                          f"(and both within the {f.type} range)")
    return f


def parse_status_bit(where: str, name: Any, data: Any) -> StatusBit:
    """A StatusBit from its map entry ``{bit: 0..15, meaning: ..., when: set|clear}``; errors
    name ``where`` (e.g. 'bench_modbus.yaml: status_bits.fault')."""
    form = (f"a mapping {{bit: 0..15, meaning: {' | '.join(STATUS_MEANINGS)}}}, and optionally "
            f"when: {' | '.join(STATUS_WHEN)} (default set)")
    if not isinstance(name, str) or not name.isidentifier():
        raise ConfigError(f"{where}: the name {name!r} must be a word (letters, digits, _)")
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}={data!r}: must be {form}")
    for key in data:
        if key not in STATUS_BIT_KEYS:
            raise ConfigError(f"{where}: unknown key {key!r}; allowed: {', '.join(STATUS_BIT_KEYS)}")
    for key in ("bit", "meaning"):
        if key not in data:
            raise ConfigError(f"{where}: missing key {key!r} (each status bit is {form})")
    bit = _whole(f"{where}.bit", data["bit"])
    if bit > 15:
        raise ConfigError(f"{where}.bit={data['bit']!r}: must be a bit number 0..15")
    return StatusBit(name=name, bit=bit, meaning=_choice(f"{where}.meaning", data["meaning"], STATUS_MEANINGS),
                     when=_choice(f"{where}.when", data.get("when", "set"), STATUS_WHEN))


TOP_KEYS = ("connection", "defaults", "signals", "commands", "enable_values", "status_bits", "plausibility",
            "virtual_bench")


def load_register_map(name: str = DEFAULT_MAP) -> RegisterMap:
    """Load and check a register map (a path, or a file name in msgs_config/)."""
    where = str(name)
    data = load_mapping(config_path(name))
    for key in data:
        if key not in TOP_KEYS:
            raise ConfigError(f"{where}: unknown key {key!r}; allowed: {', '.join(TOP_KEYS)}")

    def section(key: str, required: bool = False) -> Mapping[str, Any]:
        value = data.get(key)
        if value is None:
            if required:
                raise ConfigError(f"{where}: missing section {key!r}")
            return {}
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: {key} must be a mapping")
        return value

    defaults = section("defaults")
    for key in defaults:
        if key not in ("byte_order", "word_order"):
            raise ConfigError(f"{where}: defaults: unknown key {key!r}; allowed: byte_order, word_order")
    signals, commands = section("signals", True), section("commands", True)
    parsed: dict[str, dict[str, Field]] = {}
    for kind, entries, allowed, required, tables in (
            ("signals", signals, SIGNALS, REQUIRED_SIGNALS, TABLES),
            ("commands", commands, COMMANDS, REQUIRED_COMMANDS, ("holding",))):
        out: dict[str, Field] = {}
        for key, entry in entries.items():
            _choice(f"{where}: {kind} entry", key, allowed)
            if entry is None:                     # an optional signal switched off
                continue
            out[key] = parse_field(f"{where}: {kind}.{key}", key, entry, defaults, tables)
        for key in required:
            if key not in out:
                raise ConfigError(f"{where}: {kind}.{key} is required")
        parsed[kind] = out
    # No two fields of one table may share a register.
    used: dict[tuple[str, int], str] = {}
    for kind in ("signals", "commands"):
        for f in parsed[kind].values():
            for a in range(f.address, f.address + f.count):
                other = used.get((f.table, a))
                if other is not None:
                    raise ConfigError(f"{where}: {kind}.{f.name} overlaps {other} at {f.table} register {a}")
                used[(f.table, a)] = f"{kind}.{f.name}"
    if "status" in parsed["signals"] and parsed["signals"]["status"].type not in ("uint16", "int16"):
        raise ConfigError(f"{where}: signals.status.type must be uint16 or int16 (a bit word)")
    enable = section("enable_values")
    for key in enable:
        _choice(f"{where}: enable_values entry", key, ("enabled", "disabled"))
    enable_on = _whole(f"{where}: enable_values.enabled", enable.get("enabled", 1))
    enable_off = _whole(f"{where}: enable_values.disabled", enable.get("disabled", 0))
    bits = {}
    used_bits: dict[int, str] = {}
    for key, entry in section("status_bits").items():
        bits[key] = parse_status_bit(f"{where}: status_bits.{key}", key, entry)
        other = used_bits.setdefault(bits[key].bit, key)
        if other != key:
            raise ConfigError(f"{where}: status_bits.{key}: bit {bits[key].bit} is status_bits.{other} already")
    if bits and "status" not in parsed["signals"]:
        raise ConfigError(f"{where}: status_bits: the map reads no status word (signals.status)")
    return RegisterMap(source=str(config_path(name)), connection=dict(section("connection")),
                       signals=parsed["signals"], commands=parsed["commands"], enable_on=enable_on,
                       enable_off=enable_off, status_bits=bits, virtual_bench=dict(section("virtual_bench")),
                       plausibility=parse_limits(where, section("plausibility")))


def fc23_variant(name: str = DEFAULT_MAP, offset: int = 16) -> dict[str, Any]:
    """The map file ``name`` as data, with its signals mirrored into holding registers from
    ``offset`` on and ``connection.use_fc23: true``: the layout of a PLC that copies its inputs
    into holding registers, so one function 23 writes the valve and reads the signals (the
    virtual bench serves it too; ``bench/bench_modbus.py --fc23`` and the tests use it).
    :func:`fc23_map_text` is it as a map file (``msgs_config/bench_modbus_fc23.yaml``)."""
    data = dict(load_mapping(config_path(name)))
    signals = {}
    for key, entry in (data.get("signals") or {}).items():
        signals[key] = None if entry is None else {**entry, "table": "holding", "address": offset + entry["address"]}
    data["signals"] = signals
    data["connection"] = {**(data.get("connection") or {}), "use_fc23": True}
    return data


def fc23_map_text(name: str = DEFAULT_MAP, offset: int = 16) -> str:
    """:func:`fc23_variant` of the map ``name`` as the text of a map file, headed by where it
    comes from and how it is made again."""
    import yaml

    source = Path(name).name
    header = (f"# Register map for function 23 (connection.use_fc23: true): {source} with its signals mirrored\n"
              f"# into holding registers from {offset} on (a PLC that copies its inputs there), so one\n"
              "# read/write-multiple-registers transaction per poll writes the valve and reads the signals.\n"
              f"# Generated, do not edit: {GENERATOR_COMMAND} --fc23 --map {source}"
              f"{'' if offset == 16 else f' --offset {offset}'}\n"
              f"# ({FC23_MAP} of msgs_config/: {GENERATOR_COMMAND} --write).\n"
              f"# Every key is documented in {source}.\n")
    return header + yaml.safe_dump(fc23_variant(name, offset), sort_keys=False, allow_unicode=True)


def main(argv: Sequence[str] | None = None) -> int:
    """``--fc23 [--map MAP] [--offset N] [--output PATH]``: the function-23 variant of a map
    (stdout without ``--output``); ``--write``: regenerate msgs_config/bench_modbus_fc23.yaml;
    ``--check``: exit 1 if it differs from its generator."""
    import argparse
    import sys

    from ..config import config_dir

    parser = argparse.ArgumentParser(prog="python -m ehs_ros.backends.register_map", description=main.__doc__)
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--fc23", action="store_true", help="print (or --output) the function-23 variant of --map")
    what.add_argument("--write", action="store_true", help=f"regenerate msgs_config/{FC23_MAP}")
    what.add_argument("--check", action="store_true", help=f"exit 1 if msgs_config/{FC23_MAP} is stale")
    parser.add_argument("--map", default=DEFAULT_MAP, help=f"register map YAML, a path or a name in msgs_config/ "
                                                           f"(default {DEFAULT_MAP})")
    parser.add_argument("--offset", type=int, default=16, help="first holding register of the mirrored signals")
    parser.add_argument("--output", type=Path, default=None, help="write the map here instead of stdout")
    args = parser.parse_args(argv)
    try:
        if args.offset < 0:
            raise ConfigError(f"--offset={args.offset}: must be >= 0 (a register address)")
        if args.fc23:
            text = fc23_map_text(args.map, args.offset)
            _check_map_text(text, f"the function-23 variant of {args.map} (--offset {args.offset})")
            if args.output is None:
                sys.stdout.write(text)
            else:
                args.output.write_text(text, encoding="utf-8")
                print(f"wrote {args.output}")
            return 0
        path = config_dir() / FC23_MAP
        text = fc23_map_text()
        if path.is_file() and path.read_text(encoding="utf-8") == text:
            return 0
        if args.check:
            print(f"differs from its generator ({GENERATOR_COMMAND} --write): {path}")
            return 1
        path.write_text(text, encoding="utf-8")
        print(f"wrote {path}")
        return 0
    except (ConfigError, OSError) as exc:
        print(f"register_map: error: {exc}", file=sys.stderr)
        return 2


def _check_map_text(text: str, what: str) -> None:
    """ConfigError, naming ``what``, unless ``text`` is a valid map file (e.g. an offset that
    makes the signals overlap the commands)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="ehs_map_") as tmp:
        path = Path(tmp) / "map.yaml"
        path.write_text(text, encoding="utf-8")
        try:
            load_register_map(str(path))
        except ConfigError as exc:
            raise ConfigError(str(exc).replace(str(path), what)) from None


if __name__ == "__main__":
    raise SystemExit(main())
