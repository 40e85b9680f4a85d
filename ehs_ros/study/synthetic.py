"""Bags of the loop's topics written by a third-party writer (``rosbags``), from given series.

For tests and benchmarks of the readers: a run with a known e(t) (or a simulated one) as a
rosbag2 bag that this project's recorder did not write — rosbag2 version 8 or 9, MCAP or
sqlite3, optionally under a namespace and split into several files. The topic layout is the
loop's (msgs_config/topics.yaml): plant joint_state and chamber pressures, controller
valve_voltage, diagnostics (labelled Float64MultiArray) and the two latched settings strings.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any, Literal
from collections.abc import Mapping

import numpy as np
import yaml

from .. import topics
from ..loop import step_diagnostics
from ..loop.step_diagnostics import DIAGNOSTIC_FIELDS

_SERIES = ("t", "y", "y_dot", "f_net", "P1", "P2", "e", "e_dot", "e_ddot", "u", "y_d")


def series_from_simulation(result: Any) -> dict[str, np.ndarray]:
    """The series a bag needs from a :class:`~ehs_ros.simulator.SimulationResult` (ideal
    derivatives: ẏ = ė + ẏ_d, F_net = m·(ë + ÿ_d))."""
    c = result.settings.controller
    r = c.reference
    t = result.t
    w = r.frequency_rad_per_s
    y_d_dot = r.amplitude_m * w * np.cos(w * t)
    y_d_ddot = -r.amplitude_m * w * w * np.sin(w * t)
    return {"t": t, "y": result.y, "y_dot": result.e_dot + y_d_dot,
            "f_net": result.settings.plant.m_kg * (result.e_ddot + y_d_ddot), "P1": result.P1, "P2": result.P2,
            "e": result.e, "e_dot": result.e_dot, "e_ddot": result.e_ddot, "u": result.u, "y_d": result.y_d}


def write_series_bag(path: str | Path, series: Mapping[str, np.ndarray], controller_settings: Mapping[str, Any],
                     plant_settings: Mapping[str, Any] | None = None, *, version: Literal[8, 9] = 9,
                     storage: str = "mcap",
                     namespace: str = "", split_parts: int = 1, start_ns: int = 1_700_000_000_000_000_000,
                     custom_data: Mapping[str, str] | None = None, compression: str | None = None,
                     legacy_diagnostics: bool = False) -> Path:
    """Write ``series`` (arrays over the samples: t [s], y, y_dot, f_net, P1, P2, e, e_dot,
    e_ddot, u, y_d; missing ones are zeros) as a rosbag2 bag at ``path`` with rosbags' Writer.
    Header stamps are t in integer ns (sim time); log times start at ``start_ns``.
    ``compression``: None, "file" or "message" (rosbag2 zstd compression).
    ``legacy_diagnostics``: the diagnostics as bags before issue 9 hold them (a
    Float64MultiArray with comma-joined labels) instead of the DiagnosticArray of
    :mod:`ehs_ros.loop.step_diagnostics`."""
    path = Path(path)
    n = len(series["t"])
    data = {k: np.asarray(series.get(k, np.zeros(n)), dtype=float) for k in _SERIES}
    if split_parts <= 1:
        _write(path, data, 0, n, controller_settings, plant_settings, version, storage, namespace, start_ns,
               custom_data, compression, legacy_diagnostics)
        return path
    bounds = np.linspace(0, n, split_parts + 1).round().astype(int)
    with tempfile.TemporaryDirectory(prefix="ehs_split_") as tmp:
        parts = []
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            part = Path(tmp) / f"part{i}"
            _write(part, data, int(a), int(b), controller_settings if i == 0 else None,
                   plant_settings if i == 0 else None, version, storage, namespace, start_ns, custom_data,
                   compression, legacy_diagnostics)
            parts.append(part)
        _merge(parts, path)
    return path


def _write(path: Path, d: Mapping[str, np.ndarray], a: int, b: int, controller_settings: Mapping[str, Any] | None,
           plant_settings: Mapping[str, Any] | None, version: Literal[8, 9], storage: str, namespace: str,
           start_ns: int,
           custom_data: Mapping[str, str] | None, compression: str | None = None,
           legacy_diagnostics: bool = False) -> None:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    JointState, FluidPressure = T["sensor_msgs/msg/JointState"], T["sensor_msgs/msg/FluidPressure"]
    F64Array, Layout, Dim = (T["std_msgs/msg/Float64MultiArray"], T["std_msgs/msg/MultiArrayLayout"],
                             T["std_msgs/msg/MultiArrayDimension"])
    String = T["std_msgs/msg/String"]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    ns = topics.check_namespace(namespace)
    writer = Writer(path, version=version, storage_plugin=plugin)
    if compression:
        writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with writer:
        def msgtype(key: str) -> str:
            if key == "diagnostics" and legacy_diagnostics:
                return step_diagnostics.LEGACY_TYPE_NAME
            return _ros2(topics.topic_type(key))

        conns = {key: writer.add_connection(topics.topic_name(key, ns), msgtype(key), typestore=ts)
                 for key in ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage",
                             "diagnostics", "controller_settings", "plant_settings")}
        encoder = step_diagnostics.StepDiagnosticsEncoder(DIAGNOSTIC_FIELDS)
        if custom_data and hasattr(writer, "set_custom_data"):
            for name, value in custom_data.items():
                writer.set_custom_data(name, value)
        for key, settings in (("controller_settings", controller_settings), ("plant_settings", plant_settings)):
            if settings is not None:
                writer.write(conns[key], start_ns, ts.serialize_cdr(String(data=json.dumps(dict(settings))),
                                                                    String.__msgtype__))
        layout = Layout(dim=[Dim(label=",".join(DIAGNOSTIC_FIELDS), size=len(DIAGNOSTIC_FIELDS),
                                 stride=len(DIAGNOSTIC_FIELDS))], data_offset=0)
        t0 = d["t"][0] if len(d["t"]) else 0.0
        for k in range(a, b):
            stamp_ns = int(round(d["t"][k] * 1e9))
            stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
            header = Header(stamp=stamp, frame_id="")
            log = start_ns + stamp_ns + 1000
            js = JointState(header=header, name=["cylinder"], position=np.array([d["y"][k]]),
                            velocity=np.array([d["y_dot"][k]]), effort=np.array([d["f_net"][k]]))
            writer.write(conns["joint_state"], log, ts.serialize_cdr(js, JointState.__msgtype__))
            for key, p in (("chamber_pressure_a", d["P1"][k]), ("chamber_pressure_b", d["P2"][k])):
                writer.write(conns[key], log, ts.serialize_cdr(FluidPressure(header=header, fluid_pressure=p,
                                                                             variance=0.0), FluidPressure.__msgtype__))
            vv = JointState(header=header, name=[], position=np.array([]), velocity=np.array([]),
                            effort=np.array([d["u"][k]]))
            writer.write(conns["valve_voltage"], log + 2000, ts.serialize_cdr(vv, JointState.__msgtype__))
            row = np.array([d["t"][k] - t0, d["e"][k], d["e_dot"][k], d["e_ddot"][k], d["u"][k], d["y_d"][k],
                            1e-6, 1e-3, float("nan")])
            diagnostics: bytes | memoryview
            if legacy_diagnostics:
                diagnostics = ts.serialize_cdr(F64Array(layout=layout, data=row), F64Array.__msgtype__)
            else:
                diagnostics = encoder.encode(stamp_ns, row.tolist())
            writer.write(conns["diagnostics"], log + 3000, diagnostics)


def _ros2(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else name


def _merge(parts: list[Path], target: Path) -> None:
    """Bags written one after another -> one split bag (several files, one metadata.yaml)."""
    target.mkdir(parents=True)
    infos = []
    for i, part in enumerate(parts):
        meta = yaml.safe_load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (src,) = meta["relative_file_paths"]
        name = f"{target.name}_{i}{''.join(Path(src).suffixes)}"
        shutil.move(str(part / src), target / name)
        infos.append((name, meta))
    first = infos[0][1]
    counts: dict[str, int] = {}
    for _, meta in infos:
        for t in meta["topics_with_message_count"]:
            counts[t["topic_metadata"]["name"]] = counts.get(t["topic_metadata"]["name"], 0) + t["message_count"]
    merged = dict(first)
    merged["relative_file_paths"] = [name for name, _ in infos]
    merged["message_count"] = sum(m["message_count"] for _, m in infos)
    start = min(m["starting_time"]["nanoseconds_since_epoch"] for _, m in infos)
    end = max(m["starting_time"]["nanoseconds_since_epoch"] + m["duration"]["nanoseconds"] for _, m in infos)
    merged["starting_time"] = {"nanoseconds_since_epoch": start}
    merged["duration"] = {"nanoseconds": end - start}
    merged["topics_with_message_count"] = [
        {**t, "message_count": counts[t["topic_metadata"]["name"]]} for t in first["topics_with_message_count"]]
    if "files" in first:
        merged["files"] = [{**m["files"][0], "path": name} for name, m in infos]
    (target / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": merged}, sort_keys=False))
