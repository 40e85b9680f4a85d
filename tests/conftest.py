"""Shared fixtures for the core tests (keep this small: fixtures only).

The core tests are ROS-free: they call the numba kernels and the offline simulator directly.
Hypothesis runs without a deadline because the first call of a kernel may load (or compile)
it from numba's on-disk cache.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

import pytest
import yaml
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ehs", deadline=None, suppress_health_check=[HealthCheck.too_slow], print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ehs"))


@pytest.fixture(scope="session")
def table1():
    """The plant of the paper's Table 1 as shipped in msgs_config/plant_table1.yaml."""
    from ehs_ros.model import PlantParameters
    return PlantParameters.from_yaml("plant_table1.yaml")


@pytest.fixture(scope="session")
def scenario() -> Callable[[str], dict[str, Any]]:
    """scenario('scenario_1') -> the entry of msgs_config/scenarios.yaml plus a
    ``reference`` (ehs_ros.control.Reference) built from it."""
    from ehs_ros.config import load_mapping
    from ehs_ros.control import Reference

    data = load_mapping("scenarios.yaml")

    def get(name: str) -> dict[str, Any]:
        entry = dict(data[name])
        entry["reference"] = Reference(entry["amplitude_m"], entry["frequency_rad_per_s"], entry["offset_m"])
        return entry

    return get


@pytest.fixture
def write_yaml(tmp_path: Path) -> Callable[[Any, str], Path]:
    """write_yaml(data, name='file.yaml') -> path of ``data`` dumped as YAML under tmp_path."""

    def write(data: Any, name: str = "file.yaml") -> Path:
        path = tmp_path / name
        path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False),
                        encoding="utf-8")
        return path

    return write
