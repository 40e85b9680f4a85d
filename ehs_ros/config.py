"""Finding and reading the project's YAML configuration (``msgs_config/``)."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import yaml


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``14.0e6`` and ``1e6`` as floats (YAML 1.2 core schema).

    PyYAML follows YAML 1.1, where an exponent needs a sign (``14.0e+6``) and ``14.0e6`` is
    the *string* '14.0e6'; the plant tables write exponents the ordinary way.
    """


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


class ConfigError(ValueError):
    """A configuration value or file is invalid; the message names the key and what is allowed."""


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
    """Load a YAML file given as a path or as a name inside ``msgs_config/``."""
    path = config_path(name)
    try:
        with path.open("r", encoding="utf-8") as stream:
            return yaml.load(stream, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc


def load_mapping(name: str | Path) -> dict[str, Any]:
    """Load a YAML file whose top level must be a mapping."""
    data = load_yaml(name)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: top level must be a mapping of keys to values, got {type(data).__name__}")
    return data
