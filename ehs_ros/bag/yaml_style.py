"""A small YAML emitter that lays documents out the way rosbag2's yaml-cpp does.

rosbag2 writes metadata.yaml with yaml-cpp's default emitter: block style, two-space indent,
a sequence under a key indented by two more spaces (``key:\\n  - item``), ``~`` for an empty
(null) map, ``[]`` for an empty sequence, ``""`` for an empty string, and no newline after
the last line. This module reproduces that layout for the value kinds metadata uses:
mappings (insertion order), sequences, str, int, bool and None.

Strings are written plain when that is safe and reads back as the same string, otherwise
double-quoted with backslash escapes (yaml-cpp's choice too). "Reads back as the same string"
is checked against PyYAML's YAML 1.1 resolver, the strictest reader the project uses, so a
value such as ``"1.0"``, ``"yes"`` or ``"null"`` stays a string for every reader.
"""

from __future__ import annotations

import functools
from typing import Any
from collections.abc import Mapping, Sequence

import yaml

_INDENT = "  "
_PLAIN_FORBIDDEN_FIRST = set("-?:,[]{}#&*!|>'\"%@`")
_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b",
            "\f": "\\f", "\0": "\\0"}


@functools.lru_cache(maxsize=4096)
def _is_plain_safe(text: str) -> bool:
    if not text or text != text.strip():
        return False
    if text[0] in _PLAIN_FORBIDDEN_FIRST:
        return False
    if ": " in text or " #" in text or text.endswith(":"):
        return False
    if any(ch < " " or ch == "\x7f" for ch in text):
        return False
    try:
        return yaml.safe_load(text) == text
    except yaml.YAMLError:
        return False


def scalar(value: Any) -> str:
    """One scalar in yaml-cpp's spelling."""
    if value is None:
        return "~"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        if _is_plain_safe(value):
            return value
        escaped = "".join(
            _ESCAPES.get(ch) or (f"\\x{ord(ch):02X}" if ch < " " or ch == "\x7f" else ch)
            for ch in value
        )
        return f'"{escaped}"'
    raise TypeError(f"cannot emit {type(value).__name__} {value!r}; allowed: mapping, "
                    "sequence, str, int, float, bool, None")


def _is_collection(value: Any) -> bool:
    return isinstance(value, Mapping) or (
        isinstance(value, Sequence) and not isinstance(value, (str, bytes))
    )


def _inline(value: Any) -> str | None:
    """The text of a value that fits after ``key: `` / ``- ``, or None if it needs a block."""
    if isinstance(value, Mapping):
        return "~" if not value else None  # rosbag2's empty custom_data is a null node
    if _is_collection(value):
        return "[]" if not value else None
    return scalar(value)


def _block(value: Any, depth: int) -> list[str]:
    pad = _INDENT * depth
    lines: list[str] = []
    if isinstance(value, Mapping):
        for key, item in value.items():
            inline = _inline(item)
            if inline is not None:
                lines.append(f"{pad}{scalar(key)}: {inline}")
            else:
                lines.append(f"{pad}{scalar(key)}:")
                lines.extend(_block(item, depth + 1))
        return lines
    for item in value:
        inline = _inline(item)
        if inline is not None:
            lines.append(f"{pad}- {inline}")
            continue
        nested = _block(item, depth + 1)
        # "- " takes the place of the first nested line's indent, as yaml-cpp writes it.
        nested[0] = f"{pad}- {nested[0][len(pad) + len(_INDENT):]}"
        lines.extend(nested)
    return lines


def dump(value: Any) -> str:
    """The document for ``value`` without a trailing newline (yaml-cpp's ``YAML::Dump``)."""
    inline = _inline(value)
    if inline is not None:
        return inline
    return "\n".join(_block(value, 0))
