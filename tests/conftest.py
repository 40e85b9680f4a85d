"""Shared fixtures for the core tests (keep this small: fixtures and the DDS rerun rule).

The core tests are ROS-free: they call the numba kernels and the offline simulator directly.
Hypothesis runs without a deadline because the first call of a kernel may load (or compile)
it from numba's on-disk cache.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any
from collections.abc import Callable

import pytest
import yaml
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ehs", deadline=None, suppress_health_check=[HealthCheck.too_slow], print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ehs"))

#: Reruns of a failed DDS test (marked ``ros``): real nodes in separate processes on a shared
#: 2-core VM that freezes for tens to hundreds of ms; a start-up or discovery that misses its
#: (generous) window there is not a defect of the code under test. A test that fails every
#: time still fails, and pytest's summary lists every rerun ("N rerun"). The ROS-free tests
#: are deterministic and never rerun. EHS_DDS_RERUNS=0 turns it off.
DDS_RERUNS = int(os.environ.get("EHS_DDS_RERUNS", "2"))


def pytest_collection_modifyitems(config: Any, items: list[Any]) -> None:
    if DDS_RERUNS <= 0 or not config.pluginmanager.hasplugin("rerunfailures"):
        return
    for item in items:
        if item.get_closest_marker("ros") is not None and item.get_closest_marker("flaky") is None:
            item.add_marker(pytest.mark.flaky(reruns=DDS_RERUNS, reruns_delay=2))


@pytest.fixture(autouse=True)
def _pytest_keeps_normal_scheduling():
    """A test must not leave the pytest process at a real-time policy: a node constructed
    in-process with realtime_priority > 0 sets SCHED_FIFO on every thread of the process,
    and everything pytest starts afterwards would inherit it (two busy children at SCHED_FIFO
    starve a 2-core machine). Found threads are put back to SCHED_OTHER and the test errors."""
    yield
    leaked = []
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                leaked.append(tid)
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:                              # the thread ended meanwhile
            continue
    if leaked:
        pytest.fail(f"the test left {len(leaked)} thread(s) of the pytest process at a real-time "
                    "scheduling policy (set realtime_priority:=0 for nodes made in-process)")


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
