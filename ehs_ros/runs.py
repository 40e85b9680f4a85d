"""A recorded run read back from its bag: time series, settings and metrics.

Reads the bag directory the recorder writes (``metadata.yaml`` + ``.mcap`` files) with the
``mcap`` reader and rclpy's CDR deserializer, so it sees exactly what was on the wire. The
metrics are :func:`ehs_ros.metrics.summarize`, the same as for offline runs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from . import topics
from .bag.metadata import read_metadata
from .bag.verify import verify_bag
from .errors import RunError
from .metrics import DEFAULT_CONVERGENCE_TOLERANCE_M, summarize

NS_PER_S = 1_000_000_000


class RunReadError(RunError, ValueError):
    """The bag does not hold what a recorded ehs_ros run needs; the message says what is missing."""


@dataclass
class RecordedRun:
    """Series of one recorded run (SI units), by topic."""

    bag_dir: Path
    diagnostics: dict[str, np.ndarray]          # field name -> column (controller diagnostics)
    joint_state: dict[str, np.ndarray]          # stamp_s, y_m, y_dot_m_per_s, net_force_N, received_s
    valve_voltage: dict[str, np.ndarray]        # stamp_s, u_V
    controller_settings: dict[str, Any] = field(default_factory=dict)
    plant_settings: dict[str, Any] = field(default_factory=dict)
    message_counts: dict[str, int] = field(default_factory=dict)
    #: The recorder's ``ehs_ros.completeness`` record (docs/loop_protocol.md); None: the bag
    #: has none (recorded before issue 6, or the recorder was killed), completeness unknown.
    completeness: dict[str, Any] | None = None
    #: Every controller settings revision, in the order recorded (custom_data
    #: ``controller.settings_history``, else the bag's controller settings messages).
    settings_history: list[Any] = field(default_factory=list)

    @property
    def complete(self) -> bool | None:
        """True/False as the recorder checked the bag at close; None when unknown."""
        return None if self.completeness is None else bool(self.completeness.get("complete"))

    def completeness_summary(self) -> str:
        """One line: complete, incomplete (with the first problems) or unknown."""
        return completeness_summary(self.completeness)

    @property
    def activation_delay_s(self) -> float:
        return float(self.controller_settings.get("activation_delay_s", 0.0))

    @property
    def tau_s(self) -> float | None:
        tau = self.controller_settings.get("tau_s")
        return None if tau is None else float(tau)

    def metrics(self, window_start_s: float = 0.0,
                tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M) -> dict[str, Any]:
        d = self.diagnostics
        if d["t_s"].size == 0:
            raise RunReadError(f"{self.bag_dir}: no controller diagnostics recorded")
        out = summarize(d["t_s"], d["e_m"], d["u_V"], d["e_ddot_m_per_s2"], window_start_s=window_start_s,
                        tolerance_m=tolerance_m, tau_s=self.tau_s, activation_s=self.activation_delay_s)
        out["samples"] = int(d["t_s"].size)
        received = self.joint_state["received_s"]
        if received.size > 1:
            # Wall time the loop took, from the recorder's receive times of the first and last sample.
            out["loop_wall_time_s"] = float(received.max() - received.min())
            out["samples_per_s_wall"] = (received.size - 1) / out["loop_wall_time_s"]
        for name in ("period_s", "latency_s", "compute_s"):
            column = d.get(name)
            if column is not None and column.size:
                finite = column[np.isfinite(column)]
                if finite.size:
                    out[f"{name[:-2]}_p50_s"] = float(np.percentile(finite, 50))
                    out[f"{name[:-2]}_p99_s"] = float(np.percentile(finite, 99))
        return out


def completeness_summary(record: dict[str, Any] | None) -> str:
    if record is None:
        return "unknown (the bag has no completeness record: recorded by an older recorder, or killed)"
    if record.get("complete"):
        return "complete (every published sample is in the bag)"
    problems = list(record.get("problems") or [])
    more = f"; and {len(problems) - 3} more" if len(problems) > 3 else ""
    return "INCOMPLETE: " + "; ".join(problems[:3]) + more


def _custom_data(bag_dir: Path) -> dict[str, str]:
    try:
        return dict(read_metadata(bag_dir).custom_data)
    except Exception:  # noqa: BLE001 - no or damaged metadata: nothing to read from it
        return {}


def _json_or_none(text: str | None) -> Any:
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return None


def _storage_files(bag_dir: Path) -> list[Path]:
    try:
        metadata = read_metadata(bag_dir)
        files = [bag_dir / p for p in metadata.relative_file_paths]
    except Exception:  # noqa: BLE001 - no or damaged metadata: fall back to the files present
        files = sorted(bag_dir.glob("*.mcap"))
    if not files:
        raise RunReadError(f"{bag_dir}: no .mcap files (is it a bag directory written by the recorder?)")
    return files


def _messages(files: list[Path], wanted: set[str]) -> Iterator[tuple[str, bytes, int]]:
    from mcap.reader import make_reader

    for path in files:
        with path.open("rb") as stream:
            reader = make_reader(stream)
            for _schema, channel, message in reader.iter_messages(topics=sorted(wanted), log_time_order=False):
                yield channel.topic, message.data, message.log_time


def read_run(bag_dir: str | Path) -> RecordedRun:
    """Read the run recorded in ``bag_dir``."""
    from rclpy.serialization import deserialize_message

    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        raise RunReadError(f"bag directory {str(bag_dir)!r} does not exist")
    health = verify_bag(bag_dir)  # every chunk CRC-checked: never read a damaged bag as if whole
    if health.files and not health.intact:  # (a bag without .mcap files: other storage, below)
        raise RunReadError(f"{health.summary()}; see `ehs-ros repair --check {bag_dir}`, repair "
                           f"it with `ehs-ros repair {bag_dir}`")
    keys = ("diagnostics", "joint_state", "valve_voltage", "controller_settings", "plant_settings")
    by_name = {topics.topic_name(k): k for k in keys}
    classes = {k: topics.message_class(topics.topic_type(k)) for k in keys}
    rows: dict[str, list] = {k: [] for k in keys}
    labels: list[str] | None = None
    settings: dict[str, dict[str, Any]] = {}
    for topic_name, data, log_time_ns in _messages(_storage_files(bag_dir), set(by_name)):
        key = by_name[topic_name]
        msg = deserialize_message(data, classes[key])
        if key == "diagnostics":
            if labels is None and msg.layout.dim:
                labels = msg.layout.dim[0].label.split(",")
            rows[key].append(tuple(msg.data))
        elif key == "joint_state":
            s = msg.header.stamp
            rows[key].append((s.sec + s.nanosec * 1e-9, msg.position[0], msg.velocity[0], msg.effort[0],
                              log_time_ns * 1e-9))
        elif key == "valve_voltage":
            s = msg.header.stamp
            rows[key].append((s.sec + s.nanosec * 1e-9, msg.effort[0]))
        else:
            rows[key].append((msg.data,))
            try:
                settings[key] = json.loads(msg.data)
            except json.JSONDecodeError as exc:
                raise RunReadError(f"{bag_dir}: {topic_name} is not JSON: {exc}") from exc

    def columns(key: str, names: list[str]) -> dict[str, np.ndarray]:
        data = np.array(rows[key], dtype=float).reshape(-1, len(names)) if rows[key] else np.empty((0, len(names)))
        order = np.argsort(data[:, 0], kind="stable")
        return {name: data[order, i] for i, name in enumerate(names)}

    if rows["diagnostics"] and labels is None:
        raise RunReadError(f"{bag_dir}: diagnostics carry no field labels in layout.dim[0].label")
    custom = _custom_data(bag_dir)
    completeness = _json_or_none(custom.get("ehs_ros.completeness"))
    history = _json_or_none(custom.get("controller.settings_history"))
    if not isinstance(history, list):
        history = [_json_or_none(text) or {"settings": text} for (text,) in rows["controller_settings"]]
    return RecordedRun(
        bag_dir=bag_dir,
        diagnostics=columns("diagnostics", labels or ["t_s"]),
        joint_state=columns("joint_state", ["stamp_s", "y_m", "y_dot_m_per_s", "net_force_N", "received_s"]),
        valve_voltage=columns("valve_voltage", ["stamp_s", "u_V"]),
        controller_settings=settings.get("controller_settings", {}),
        plant_settings=settings.get("plant_settings", {}),
        message_counts={k: len(v) for k, v in rows.items()},
        completeness=completeness if isinstance(completeness, dict) else None,
        settings_history=history,
    )


def run_figure(run: RecordedRun, path: Path, title: str = "") -> Path:
    """y and y_d, log |e| and u of a recorded run, one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    d = run.diagnostics
    t = d["t_s"]
    fig = Figure(figsize=(9, 8), layout="constrained")
    ax_y, ax_e, ax_u = fig.subplots(3, 1, sharex=True)
    js = run.joint_state
    ax_y.plot(t, d["y_d_m"] * 1e3, color="k", linewidth=1.0, label="reference y_d")
    # Diagnostics time counts from the first sample; stamps are sim time (lockstep) or wall time.
    t_js = js["stamp_s"] - (js["stamp_s"][0] if js["stamp_s"].size else 0.0)
    ax_y.plot(t_js, js["y_m"] * 1e3, color="tab:blue", linewidth=0.8, label="piston y")
    ax_y.set_ylabel("position [mm]")
    ax_y.legend(loc="upper right")
    abs_e = np.abs(d["e_m"])
    ax_e.semilogy(t, np.where(abs_e > 0, abs_e, np.nan), color="tab:blue", linewidth=0.6)
    ax_e.set_ylabel("|e| [m]")
    ax_e.grid(True, which="major", alpha=0.3)
    ax_u.plot(t, d["u_V"], color="tab:blue", linewidth=0.4)
    ax_u.set_ylabel("valve voltage u [V]")
    ax_u.set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
