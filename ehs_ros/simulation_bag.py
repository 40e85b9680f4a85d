"""An offline simulation written as a bag of the ROS loop's topics, without ROS.

:func:`write_simulation_bag` takes a :class:`~ehs_ros.simulator.SimulationResult` recorded with
``measurements=True`` (so the true ẏ and F_net are known) and writes, through this project's
bag writer (:class:`ehs_ros.bag.writer.BagWriter`: rosbag2 directory, metadata.yaml v9, MCAP,
CDR), per sample the messages a lockstep run records — joint_state (y, ẏ, F_net),
chamber_pressure_a/b (P1, P2), valve_voltage (u), diagnostics (t, e, ė, ë, u, y_d; the timing
columns NaN: nothing was timed) — and the latched controller and plant settings JSON, stamped
with the sample times. :func:`ehs_ros.runs.read_run` and ``ehs-ros evaluate`` read it like a
recorded run; evaluate's closed loop reproduces it exactly (the same simulator).

The measurement and command messages have a fixed layout, so each topic's CDR is one
template (serialized once by ``rosbags``) with the stamp and the values patched in
column-wise with numpy; the diagnostics are the controller's own DiagnosticArray encoding
(:class:`ehs_ros.loop.step_diagnostics.StepDiagnosticsEncoder`).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import numpy as np

from . import topics
from .bag.metadata import TopicMetadata
from .bag.msgdef import type_description_hash
from .bag.qos import QosProfileRecord
from .bag.writer import BagWriter, BagWriterOptions, FlushPolicy
from .errors import RunError
from .loop.step_diagnostics import DIAGNOSTIC_FIELDS, StepDiagnosticsEncoder

PLANT_FRAME = "plant"
CONTROLLER_FRAME = "offline_simulator#0"
RECORDED_BY = "ehs_ros.simulation_bag (offline simulator, no ROS)"
# Sentinels that locate the value slots in a template message (distinct, never produced).
_SENTINELS = tuple(float(np.float64(1.2345678901234567e-300) * (i + 1)) for i in range(9))


def _find(blob: bytes, value: float) -> int:
    pattern = np.float64(value).astype("<f8").tobytes()
    at = blob.find(pattern)
    if at < 0 or blob.find(pattern, at + 1) >= 0:
        raise RunError(f"cannot locate a value slot in the serialized template ({value!r})")
    return at


class _Template:
    """One topic's serialized message with the stamp at bytes 4..12 and value slots at offsets."""

    def __init__(self, blob: bytes, slots: list[int]):
        self.blob = np.frombuffer(blob, dtype=np.uint8)
        self.slots = slots

    def fill(self, stamps_ns: np.ndarray, columns: list[np.ndarray]) -> np.ndarray:
        """(n, len) uint8: the template per sample with the stamps and the values written in."""
        n = stamps_ns.size
        out = np.empty((n, self.blob.size), dtype=np.uint8)
        out[:] = self.blob
        # std_msgs/Header first: int32 sec, uint32 nanosec (little-endian)
        out[:, 4:8] = (stamps_ns // 1_000_000_000).astype("<i4").view(np.uint8).reshape(n, 4)
        out[:, 8:12] = (stamps_ns % 1_000_000_000).astype("<u4").view(np.uint8).reshape(n, 4)
        for at, column in zip(self.slots, columns):
            out[:, at:at + 8] = np.ascontiguousarray(column, dtype="<f8").view(np.uint8).reshape(n, 8)
        return out


def _templates() -> dict[str, _Template]:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    JointState, FluidPressure = T["sensor_msgs/msg/JointState"], T["sensor_msgs/msg/FluidPressure"]
    s = _SENTINELS

    def header(frame: str) -> Any:
        return Header(stamp=Time(sec=0, nanosec=0), frame_id=frame)

    def cdr(msg: Any) -> bytes:
        return bytes(ts.serialize_cdr(msg, type(msg).__msgtype__))

    joint = cdr(JointState(header=header(PLANT_FRAME), name=["cylinder"], position=np.array([s[0]]),
                           velocity=np.array([s[1]]), effort=np.array([s[2]])))
    pressure = cdr(FluidPressure(header=header(PLANT_FRAME), fluid_pressure=s[0], variance=0.0))
    valve = cdr(JointState(header=header(CONTROLLER_FRAME), name=["servo_valve"], position=np.array([]),
                           velocity=np.array([]), effort=np.array([s[0]])))
    return {
        "joint_state": _Template(joint, [_find(joint, v) for v in s[:3]]),
        "chamber_pressure": _Template(pressure, [_find(pressure, s[0])]),
        "valve_voltage": _Template(valve, [_find(valve, s[0])]),
    }


def _topic(writer: BagWriter, key: str) -> Any:
    """Add topic ``key`` of topics.yaml to the bag, named as the loop's nodes in the root
    namespace name it, with the QoS its publishers offer."""
    spec = topics.topic(key)
    q = topics.load_config().profile(spec.qos)
    profile = QosProfileRecord(history=q.history, depth=q.depth, reliability=q.reliability, durability=q.durability)
    # Every topic, the diagnostics included, is declared as the type written below (the
    # controller's DiagnosticArray encoding, ehs_ros.loop.step_diagnostics).
    type_ = spec.type
    return writer.add_topic(TopicMetadata(topics.topic_name(key), type_, offered_qos_profiles=(profile,),
                                          type_description_hash=type_description_hash(type_)))


def simulation_settings_json(result: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """The (controller, plant) settings JSON of a simulated run, with the keys the nodes publish
    that an offline run has (the controller's model is the simulated plant: no parameters file)."""
    s = result.settings
    c = s.controller
    controller = c.as_dict()
    controller.update(node="offline_simulator", mode="offline", rate_hz=1.0 / c.tau_s, parameters_file=None,
                      output_limit_V=c.output_limit(), identity=CONTROLLER_FRAME)
    n = int(result.t.size)
    plant = {"node": "offline_simulator", "backend": "sim", "mode": "offline", "provides_net_force": True,
             "parameters_file": None, "parameters": s.plant.as_dict(),
             "initial_state": [float(v) for v in s.plant.initial_state()], "tau_s": c.tau_s,
             "rate_hz": 1.0 / c.tau_s, "max_substep_s": s.max_substep_s, "duration_s": s.duration_s, "samples": n}
    return controller, plant


def write_simulation_bag(bag_dir: str | Path, result: Any, *, custom_data: Mapping[str, str] | None = None,
                         start_time_ns: int | None = None) -> Path:
    """Write ``result`` (simulate(..., measurements=True), decimate 1) as a bag at ``bag_dir``
    (must not exist). Log times are ``start_time_ns`` (default: now) plus the sample time."""
    if result.measurements is None:
        raise RunError("write_simulation_bag needs simulate(..., measurements=True) (the true y_dot and F_net)")
    from .simulator import K_E, K_EDDOT, K_T, K_EDOT, K_P1, K_P2, K_U, K_Y, K_YD, MEAS_F_NET, MEAS_Y_DOT

    s = result.settings
    tau_ns = s.controller.tau_ns * s.decimate
    d = result.data
    n = d.shape[0]
    stamps = np.arange(n, dtype=np.int64) * tau_ns
    base = time.time_ns() if start_time_ns is None else int(start_time_ns)
    controller_json, plant_json = simulation_settings_json(result)
    tpl = _templates()
    meas = result.measurements
    rows = {
        "joint_state": tpl["joint_state"].fill(stamps, [d[:, K_Y], meas[:, MEAS_Y_DOT], meas[:, MEAS_F_NET]]),
        "chamber_pressure_a": tpl["chamber_pressure"].fill(stamps, [d[:, K_P1]]),
        "chamber_pressure_b": tpl["chamber_pressure"].fill(stamps, [d[:, K_P2]]),
        "valve_voltage": tpl["valve_voltage"].fill(stamps, [d[:, K_U]]),
    }
    # diagnostics: the controller's DiagnosticArray codec (values as shortest round-trip strings)
    encoder = StepDiagnosticsEncoder(DIAGNOSTIC_FIELDS)
    nan = math.nan
    diag_columns = [d[:, K_T].tolist(), d[:, K_E].tolist(), d[:, K_EDOT].tolist(), d[:, K_EDDOT].tolist(),
                    d[:, K_U].tolist(), d[:, K_YD].tolist()]
    diagnostics = [encoder.encode(int(stamps[k]), [c[k] for c in diag_columns] + [nan, nan, nan])
                   for k in range(n)]
    extra = {"ehs_ros.recorded_by": RECORDED_BY, **dict(custom_data or {})}
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    String = ts.types["std_msgs/msg/String"]
    # Written offline: no crash-loss window to keep short (the default flushes every 0.5 s).
    options = BagWriterOptions(custom_data=extra, flush=FlushPolicy(chunk_flush_period_s=3600.0,
                                                                    metadata_period_s=3600.0))
    with BagWriter(bag_dir, options) as writer:
        handles = {key: _topic(writer, key) for key in (*rows, "diagnostics", "controller_settings",
                                                        "plant_settings")}
        for key, settings in (("controller_settings", controller_json), ("plant_settings", plant_json)):
            text = json.dumps(settings, sort_keys=True)
            writer.write(handles[key], bytes(ts.serialize_cdr(String(data=text), String.__msgtype__)), base)
        order = [(handles[k], rows[k], off) for k, off in (("joint_state", 0), ("chamber_pressure_a", 0),
                                                          ("chamber_pressure_b", 0), ("valve_voltage", 1))]
        diag_handle = handles["diagnostics"]
        write = writer.write
        for k in range(n):
            log = base + int(stamps[k])
            for handle, data, off in order:
                write(handle, data[k].tobytes(), log + off)
            write(diag_handle, diagnostics[k], log + 1)
    return Path(bag_dir)
