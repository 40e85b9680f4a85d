"""Node parameters as ROS 2 users expect them: typed concrete defaults, ranges and choices in
the descriptors, the dump -> params-file round trip, refusals at start and at run time, and
msgs_config/<node>.params.yaml held equal to the parameter tables (ehs_ros/nodes/parameters.py).

The dump is what ``ros2 param dump`` does over the parameter services: list_parameters, then
get_parameters, written as ``{/ns/node: {ros__parameters: {...}}}`` with nested keys.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from ehs_ros.config import config_dir, load_mapping
from ehs_ros.nodes import parameters as tables
from ehs_ros.nodes._harness import Listener, NodeProcess, isolation_args
from ehs_ros.validation import FLOAT, INT, STR

START_TIMEOUT_S = 120.0


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        *heads, leaf = name.split(".")
        node = tree
        for head in heads:
            node = node.setdefault(head, {})
        node[leaf] = value
    return tree


def _file_values(node: str) -> dict[str, Any]:
    return _flatten(load_mapping(f"{node}.params.yaml")[node]["ros__parameters"])


# ====================================================================== the tables (no ROS)
@pytest.mark.parametrize("node", tables.NODES)
def test_the_params_files_are_generated_from_the_tables(node):
    path = config_dir() / f"{node}.params.yaml"
    assert path.read_text(encoding="utf-8") == tables.render_params_yaml(node), (
        f"{path} differs from ehs_ros/nodes/parameters.py: run {tables.REGENERATE_COMMAND}")
    values = _file_values(node)
    defaults = tables.default_values(node)
    assert values == defaults
    for name, value in values.items():       # typed as declared: 1000.0 stays a float, 50 an int
        assert type(value) is type(defaults[name]), name
    # rcl reads these files with its own parser: the floats must be floats for PyYAML too
    assert _flatten(yaml.safe_load(path.read_text())[node]["ros__parameters"]) == values


@pytest.mark.parametrize("node", tables.NODES)
def test_the_params_files_headers_give_commands_that_work_from_a_clone(node):
    """The header's two commands are the venv's (what scripts/setup creates, as the README's
    quick start works), not a bare ``python -m`` that needs the package on some Python's path:
    the node's console script is in pyproject.toml, and the generator's command, with --check
    for --write, finds every file current."""
    import subprocess
    import sys
    import tomllib

    root = Path(__file__).resolve().parents[1]
    header = (config_dir() / f"{node}.params.yaml").read_text(encoding="utf-8").splitlines()[:3]
    use = header[1].removeprefix("#").strip()
    regenerate = header[2].partition("(")[2].partition(")")[0]
    assert use == f".venv/bin/ehs-{node} --ros-args --params-file msgs_config/{node}.params.yaml", header
    assert regenerate == ".venv/bin/python -m ehs_ros.nodes.parameters --write", header
    scripts = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    assert scripts[f"ehs-{node}"] == f"ehs_ros.nodes.{node}:main"
    module = regenerate.split()[2]
    check = subprocess.run([sys.executable, "-m", module, "--check"], cwd=root, capture_output=True, text=True,
                           timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.parametrize("node", tables.NODES)
def test_every_parameter_has_a_description_a_type_and_what_is_allowed(node):
    for spec in tables.specs_of(node):
        assert spec.description and spec.allowed(), spec.name
        assert spec.default is not None, spec.name
        if spec.kind == STR and spec.choices is not None:
            assert spec.default in spec.choices, spec.name
        if spec.kind in (FLOAT, INT):
            spec.check(spec.default)


def test_ranges_and_enumerations_where_they_exist():
    controller = {s.name: s for s in tables.specs_of("controller")}
    assert controller["levant.alpha"].minimum == 0.0 and controller["levant.alpha"].min_open
    assert controller["phase_fraction"].allowed().startswith("a number in [0, 1)")
    assert controller["realtime_priority"].allowed() == "an integer in [0, 99]"
    assert set(controller["law"].choices) == {"levant", "optimal_reaching", "pid", "quasi_continuous"}
    assert controller["derivative_source"].choices == ("ideal", "model", "differentiator")
    assert controller["u_max_V"].derived and not controller["u_max_V"].read_only
    assert controller["mode"].read_only and controller["mode"].choices == ("lockstep", "realtime")
    plant = {s.name: s for s in tables.specs_of("plant")}
    assert plant["valve_limit_V"].minimum == 0.0 and plant["valve_limit_V"].min_open
    assert all(s.read_only for s in plant.values())
    assert plant["stale_timeout_s"].derived and plant["auto_arm"].derived
    recorder = {s.name: s for s in tables.specs_of("recorder")}
    assert recorder["realtime_priority"].maximum == 99 and recorder["executor"].choices


def test_the_valve_limit_and_the_times_have_physical_bounds():
    """valve_limit_V in (0, the valve's full scale 100 V]; a run's duration_s at most 1e6 s;
    a replay's times at most 1e9 s (beyond, the ns clocks overflow: 'unexpected error' before)."""
    from ehs_ros.config import ConfigError
    from ehs_ros.nodes._params import descriptor

    plant = {s.name: s for s in tables.specs_of("plant")}
    assert plant["valve_limit_V"].check(100.0) == 100.0
    with pytest.raises(ConfigError, match=r"^valve_limit_V=1000000000.0: must be in \(0, 100\] \[V\]$"):
        plant["valve_limit_V"].check(1e9)
    assert descriptor(plant["valve_limit_V"]).floating_point_range[0].to_value == 100.0
    with pytest.raises(ConfigError, match=r"^duration_s=1000000000000.0: must be in \[0, 1e\+06\] \[s\]$"):
        plant["duration_s"].check(1e12)
    replay = {s.name: s for s in tables.specs_of("replay")}
    for name in ("start_offset_s", "duration_s", "delay_s", "seek_s"):
        with pytest.raises(ConfigError, match=r"must be in \[0, 1e\+09\] \[s\]"):
            replay[name].check(1e300)
        assert replay[name].check(1e9) == 1e9


def test_the_default_bag_directory_names_the_namespace():
    """Two rigs started in the same second from one directory (two launches) get a bag each."""
    import time

    when = time.strptime("2026-12-15 02:31:52", "%Y-%m-%d %H:%M:%S")
    assert tables.default_bag_dir("/", when) == "bags/2026_12_15-02_31_52"
    assert tables.default_bag_dir("/rig1", when) == "bags/rig1_2026_12_15-02_31_52"
    assert tables.default_bag_dir("/lab/rig2", when) == "bags/lab_rig2_2026_12_15-02_31_52"


@pytest.mark.ros
def test_a_recorder_in_a_namespace_writes_its_default_bag_under_the_namespace_s_name(tmp_path, monkeypatch):
    import rclpy

    from ehs_ros.nodes._harness import random_domain_id
    from ehs_ros.nodes.recorder import Recorder

    monkeypatch.chdir(tmp_path)                     # the default output_dir is relative: bags/...
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=random_domain_id())
    try:
        recorders = [Recorder(context=context, namespace=namespace) for namespace in ("/rig1", "/rig2")]
        try:
            dirs = [Path(r.get_parameter("output_dir").value) for r in recorders]
            assert [d.name.split("_")[0] for d in dirs] == ["rig1", "rig2"]
            assert all(d.parent == Path("bags") and (tmp_path / d).is_dir() for d in dirs)
        finally:
            for recorder in recorders:
                recorder.close()
                recorder.destroy_node()
    finally:
        rclpy.shutdown(context=context)


# ====================================================================== over ROS
def _client(listener: Listener, node: str) -> Any:
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(listener.node, node)
    assert client.wait_for_services(timeout_sec=START_TIMEOUT_S), f"no parameter services of {node}"
    return client


def dump(listener: Listener, node: str) -> dict[str, Any]:
    """``ros2 param dump``: every parameter name, then every value."""
    from rclpy.parameter import parameter_value_to_python

    client = _client(listener, node)
    names = list(listener.call(lambda: client.list_parameters([], 0), timeout=30.0).result.names)
    values = listener.call(lambda: client.get_parameters(names), timeout=30.0).values
    return {name: parameter_value_to_python(v) for name, v in zip(names, values)}


def describe(listener: Listener, node: str, names: list[str]) -> dict[str, Any]:
    client = _client(listener, node)
    return {d.name: d for d in listener.call(lambda: client.describe_parameters(names), timeout=30.0).descriptors}


def set_values(listener: Listener, node: str, **values: Any) -> Any:
    from rclpy.parameter import Parameter

    client = _client(listener, node)
    return listener.call(lambda: client.set_parameters([Parameter(k, value=v) for k, v in values.items()]),
                         timeout=30.0).results[0]


def write_dump(path: Path, fqn: str, values: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump({fqn: {"ros__parameters": _nest(values)}}, sort_keys=True), encoding="utf-8")
    return path


def _process(listener: Listener, node: str, params: dict[str, Any] | None = None,
             params_file: Path | None = None) -> NodeProcess:
    extra = isolation_args(listener.prefix) + (["--params-file", str(params_file)] if params_file else [])
    return NodeProcess(node, params, listener.domain_id, extra_ros_args=extra)


def _replay_bag(tmp_path: Path) -> Path:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from _bags import schedule, write_rosbags

    return write_rosbags(tmp_path / "input_bag", schedule(20))


#: What each node needs to start and stay up; the rest are its defaults.
def _start_params(node: str, tmp_path: Path) -> dict[str, Any]:
    if node == "recorder":
        return {"output_dir": str(tmp_path / "bag1")}
    if node == "replay":
        return {"bag": str(_replay_bag(tmp_path)), "start_paused": True}
    return {}


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("node", tables.NODES)
def test_dump_then_params_file_round_trips_and_the_defaults_are_the_files(node, tmp_path):
    """Started with its defaults, the node's dump holds msgs_config/<node>.params.yaml's values
    (and the derived ones, concrete); restarted from the dump, it dumps the same again."""
    start = _start_params(node, tmp_path)
    with Listener(topics=()) as listener:
        fqn = f"/{listener.prefix}/{node}"
        with _process(listener, node, start) as process:
            first = dump(listener, node)
            assert process.returncode is None, process.output()
        assert None not in first.values(), {k: v for k, v in first.items() if v is None}
        expected = _file_values(node)
        expected.update(start)
        assert {k: first[k] for k in expected} == expected
        derived = set(first) - set(expected) - set(tables.RCLPY_PARAMETERS)
        assert derived == {s.name for s in tables.specs_of(node) if s.derived and s.name not in expected}
        if node == "controller":
            assert first["rate_hz"] == 1000.0 and first["tau_s"] == 0.001 and first["u_max_V"] == 100.0
        if node == "plant":
            assert first["stale_timeout_s"] == 0.02 and first["auto_arm"] is True

        again = dict(first)
        if node == "recorder":
            again["output_dir"] = str(tmp_path / "bag2")     # a new bag: the first one exists
        path = write_dump(tmp_path / f"{node}.dump.yaml", fqn, again)
        with _process(listener, node, params_file=path) as process:
            second = dump(listener, node)
            assert process.returncode is None, process.output()
        assert second == again
        assert {k: type(v) for k, v in second.items()} == {k: type(v) for k, v in again.items()}


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_run_time_changes_are_checked_and_integers_are_taken_for_floats(tmp_path):
    with Listener(topics=()) as listener:
        with _process(listener, "controller", {"rate_hz": 500, "levant.alpha": 80}) as process:
            values = dump(listener, "controller")
            assert values["rate_hz"] == 500.0 and values["tau_s"] == 0.002 and values["levant.alpha"] == 80.0
            assert isinstance(values["rate_hz"], float)
            d = describe(listener, "controller", ["levant.alpha", "phase_fraction", "realtime_priority", "law",
                                                  "mode", "u_max_V"])
            assert d["levant.alpha"].floating_point_range[0].from_value == 0.0
            assert d["levant.alpha"].floating_point_range[0].to_value == math.inf
            assert d["levant.alpha"].description == "levant: control magnitude [V]"
            assert (d["phase_fraction"].floating_point_range[0].from_value,
                    d["phase_fraction"].floating_point_range[0].to_value) == (0.0, 1.0)
            assert d["phase_fraction"].read_only and not d["levant.alpha"].read_only
            assert (d["realtime_priority"].integer_range[0].from_value,
                    d["realtime_priority"].integer_range[0].to_value) == (0, 99)
            assert d["law"].additional_constraints == "one of levant, optimal_reaching, pid, quasi_continuous"
            assert d["mode"].additional_constraints == "one of lockstep, realtime"

            result = set_values(listener, "controller", **{"levant.alpha": 50})        # an int: 50.0
            assert result.successful, result.reason
            assert dump(listener, "controller")["levant.alpha"] == 50.0
            for values, reason in [
                ({"levant.alpha": -5.0}, "Parameter levant.alpha out of range Min: 0.0, Max: inf, value: -5.0"),
                ({"levant.alpha": 0.0}, "parameter levant.alpha=0.0: must be > 0 [V]"),
                ({"u_max_V": 0.0}, "parameter u_max_V=0.0: must be > 0 [V]"),
                ({"derivative_source": "oracle"},
                 "parameter derivative_source='oracle': must be one of ideal, model, differentiator"),
                ({"law": "bang_bang"}, "parameter law='bang_bang': must be one of levant, optimal_reaching, pid, "
                                       "quasi_continuous"),
                ({"phase_fraction": 0.1}, "Trying to set a read-only parameter: phase_fraction."),
                ({"levant.alpha": "big"}, "Wrong parameter type, expected 'Type.DOUBLE' got 'Type.STRING'"),
            ]:
                result = set_values(listener, "controller", **values)
                assert not result.successful and result.reason == reason, (values, result.reason)
            assert dump(listener, "controller")["levant.alpha"] == 50.0
            assert process.returncode is None, process.output()

        bag = _replay_bag(tmp_path)
        with _process(listener, "replay", {"bag": str(bag), "start_paused": True}) as process:
            result = set_values(listener, "replay", rate=-1.0)
            assert not result.successful and "out of range" in result.reason and "-1.0" in result.reason
            result = set_values(listener, "replay", rate=2)                 # an int: 2.0
            assert result.successful, result.reason
            assert dump(listener, "replay")["rate"] == 2.0
            assert process.returncode is None, process.output()


def _refused(listener: Listener, node: str, params: dict[str, Any] | None = None,
             params_file: Path | None = None) -> str:
    with _process(listener, node, params, params_file) as process:
        code = process.wait(timeout=START_TIMEOUT_S)
        output = process.output()
    assert code == 2, output
    assert "Traceback" not in output, output
    return output


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_bad_values_and_unknown_keys_are_refused_at_start(tmp_path):
    bag = str(_replay_bag(tmp_path))
    with Listener(topics=()) as listener:
        fqn = f"/{listener.prefix}"
        # an unknown key in a params file (a typo), and a retired parameter: named, known keys listed
        path = write_dump(tmp_path / "typo.yaml", f"{fqn}/controller", {"levant.alpah": 1.0, "law": "levant"})
        output = _refused(listener, "controller", params_file=path)
        assert (f"controller: error: parameter levant.alpah: node {fqn}/controller has no such parameter; "
                "known: activation_delay_s, autostart, compute_on_arrival, cpu_wakeup_latency_us, "
                "derivative_source, ") in output, output
        assert "levant.alpha, levant.beta1" in output
        path = write_dump(tmp_path / "recorder.yaml", f"{fqn}/recorder",
                          {"output_dir": str(tmp_path / "r"), "max_bag_size": 100})
        output = _refused(listener, "recorder", params_file=path)
        # one error shape for every node, the CLI's (ehs_ros.errors.error_line): "<node>: error: ..."
        assert f"recorder: error: parameter max_bag_size: node {fqn}/recorder has no such parameter; known: " \
            in output, output
        assert "[recorder]" not in output
        assert "max_bag_size_bytes" in output
        for node, params, message in [
            ("recorder", {"output_dir": str(tmp_path / "r"), "realtime_priority": 120},
             "parameter realtime_priority=120: must be in [0, 99]"),
            ("recorder", {"output_dir": str(tmp_path / "r"), "discovery_period_s": 0.0},
             "parameter discovery_period_s=0.0: must be > 0 [s]"),
            ("replay", {"bag": bag, "rate": -2.0}, "parameter rate=-2.0: must be >= 0"),
            ("replay", {"bag": bag, "unknown_option": True}, "parameter unknown_option: node "),
            ("plant", {"command_timeout_s": 0.05},      # a retired name
             "parameter command_timeout_s: node "),
            ("plant", {"P1_0_Pa": 5e6}, "parameters P1_0_Pa and P2_0_Pa: give both or neither"),
            ("plant", {"rate_hz": 500.0, "tau_s": 0.001},
             "parameter rate_hz=500.0 and parameter tau_s=0.001: must agree"),
            ("controller", {"late_wait_fraction": 1.0}, "parameter late_wait_fraction=1.0: must be in [0, 1)"),
            ("controller", {"rate_hz": "fast"}, "parameter rate_hz='fast': must be a number > 0 [Hz]"),
        ]:
            output = _refused(listener, node, params)
            assert f"{node}: error: {message}" in output, (node, params, output)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("node", ["plant", "controller"])
def test_an_unconfigured_managed_node_shows_every_parameter_and_configure_reads_them(node, tmp_path):
    """Started with autostart:=false (as ehs-ros run and the launch file do), a managed node
    answers list/describe/dump with every parameter of its table before configure (the derived
    ones at their values in use); configure reads them (a value set before it counts) and the
    unconfigured dump round-trips as --params-file."""
    from ehs_ros.nodes.lifecycle_client import LifecycleClient

    with Listener(topics=("controller_settings",)) as listener:
        fqn = f"/{listener.prefix}/{node}"
        lifecycle = LifecycleClient(listener.node)
        with _process(listener, node, {"autostart": False}) as process:
            unconfigured = dump(listener, node)
            assert lifecycle.state(fqn, 30.0) == "unconfigured", process.output()
            descriptors = describe(listener, node, ["rate_hz", "mode", "realtime_priority"])
        expected = {**_file_values(node), "autostart": False}
        assert {k: unconfigured.get(k) for k in expected} == expected
        derived = set(unconfigured) - set(expected) - set(tables.RCLPY_PARAMETERS)
        assert derived == {s.name for s in tables.specs_of(node) if s.derived and s.name not in expected}
        assert None not in unconfigured.values()
        rate = descriptors["rate_hz"]
        assert rate.floating_point_range[0].from_value == 0.0 and "Hz" in rate.description
        assert "lockstep" in descriptors["mode"].additional_constraints
        assert descriptors["realtime_priority"].integer_range[0].to_value == 99
        assert descriptors["mode"].read_only

        path = write_dump(tmp_path / f"{node}.dump.yaml", fqn, unconfigured)
        with _process(listener, node, params_file=path) as process:
            again = dump(listener, node)
            if node == "controller":   # a settable value set before configure is what configure reads
                assert set_values(listener, node, law="levant").successful
            assert lifecycle.wait_for(fqn, 30.0) and lifecycle.change(fqn, "configure"), process.output()
            configured = dump(listener, node)
            assert process.returncode is None, process.output()
            if node == "controller":
                assert listener.wait_until(lambda: "controller_settings" in listener.settings, 30.0)
                import json

                assert json.loads(listener.settings["controller_settings"])["law"] == "levant"
    assert again == unconfigured
    if node == "controller":
        from ehs_ros.laws import get_law

        levant = get_law("levant")
        bound = float(levant.output_bound(levant.resolve({g: configured[f"levant.{g}"] for g in
                                                          (p.name for p in levant.parameters)})))
        assert configured["law"] == "levant" and configured["u_max_V"] == bound   # derived again
        assert {k: v for k, v in configured.items() if k not in ("law", "u_max_V")} == \
            {k: v for k, v in unconfigured.items() if k not in ("law", "u_max_V")}
    else:
        assert configured == unconfigured
