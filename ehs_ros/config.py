"""Finding and reading the project's YAML configuration (``msgs_config/``)."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError

__all__ = ["ConfigError", "config_dir", "config_path", "load_mapping", "load_yaml", "yaml_error_text"]


def yaml_error_text(exc: yaml.YAMLError) -> str:
    """A YAML parse error on one line: ``(line L, column C): what`` (PyYAML's own message
    spans lines, with a drawing of the place)."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"(line {mark.line + 1}, column {mark.column + 1}): " if mark is not None else ""
        return where + " ".join(str(exc.problem or exc.context or "syntax error").split())
    return " ".join(str(exc).split())


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``14.0e6`` and ``1e6`` as floats (YAML 1.2 core schema), and
    refuses a key given twice in one mapping (PyYAML silently keeps the last value).

    PyYAML follows YAML 1.1, where an exponent needs a sign (``14.0e+6``) and ``14.0e6`` is
    the *string* '14.0e6'; the plant tables write exponents the ordinary way.
    """


class _DuplicateKey(yaml.constructor.ConstructorError):
    """A mapping names a key twice (turned into a one-line ConfigError by load_yaml)."""


def _construct_unique_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False) -> Any:
    first_line: dict[Any, int] = {}
    for key_node, _value_node in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue  # '<<: *anchor' merges are overridden on purpose
        key = loader.construct_object(key_node, deep=True)
        try:
            if key in first_line:
                raise _DuplicateKey(
                    None, None, f"duplicate key {key!r} at line {key_node.start_mark.line + 1} "
                    f"(first at line {first_line[key]}): each key may appear once",
                    key_node.start_mark)
            first_line[key] = key_node.start_mark.line + 1
        except TypeError:  # an unhashable (complex) key: the constructor reports it
            pass
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def config_dir() -> Path:
    """The ``msgs_config`` directory: the repository's, else the installed copy in share/."""
    here = Path(__file__).resolve()
    candidates = [
        here.parents[1] / "msgs_config",                              # source tree / editable
        Path(sys.prefix) / "share" / "ehs_ros" / "msgs_config",       # pip into a venv
    ]
    if len(here.parents) > 4:  # colcon: <prefix>/lib/pythonX.Y/site-packages/ehs_ros/config.py
        candidates.append(here.parents[4] / "share" / "ehs_ros" / "msgs_config")
    try:  # an ament prefix that knows the package (colcon or AMENT_PREFIX_PATH)
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory("ehs_ros")) / "msgs_config")
    except Exception:  # noqa: BLE001 - not installed, or no ament index: the others remain
        pass
    for candidate in candidates:
        if (candidate / "plant_table1.yaml").is_file():
            return candidate
    raise ConfigError(
        "cannot find msgs_config/: looked in " + ", ".join(str(c) for c in candidates)
    )


def config_path(name: str | Path) -> Path:
    """Resolve ``name``: an existing path as given, else a file name inside ``config_dir()``."""
    path = Path(name)
    if path.is_file():
        return path
    inside = config_dir() / path
    if inside.is_file():
        return inside
    raise ConfigError(f"config file {str(name)!r} not found (as a path or in {config_dir()})")


def load_yaml(name: str | Path) -> Any:
    """Load a YAML file given as a path or as a name inside ``msgs_config/``.

    Every failure is a one-line ConfigError: unreadable, not UTF-8 text (a binary file),
    not valid YAML (with line and column), or a key given twice in one mapping.
    """
    path = config_path(name)
    try:
        with path.open("r", encoding="utf-8") as stream:
            return yaml.load(stream, Loader=_Loader)
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {exc.object[exc.start]:#04x} at "
                          f"offset {exc.start}); a YAML file is expected") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except _DuplicateKey as exc:
        raise ConfigError(f"{path}: {exc.problem}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML {yaml_error_text(exc)}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to be read (lists or mappings thousands of levels deep); "
                          "a configuration file is expected") from None


def load_mapping(name: str | Path) -> dict[str, Any]:
    """Load a YAML file whose top level must be a mapping."""
    data = load_yaml(name)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: top level must be a mapping of keys to values, got {type(data).__name__}")
    return data
