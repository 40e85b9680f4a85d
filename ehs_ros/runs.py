"""A recorded run read back from its bag: time series, settings and metrics.

Reads any rosbag2 bag through the project's one bag reader, :mod:`ehs_ros.bag.reader` (over
``rosbags``): bag directories (``metadata.yaml`` versions 4-9, split into several files,
zstd-compressed) in MCAP or sqlite3, a single ``.mcap`` / ``.db3`` file, or a directory of
storage files without ``metadata.yaml``. The loop's topics
(msgs_config/topics.yaml, relative names) sit under the namespace of the loop's nodes
(``read_run(bag, namespace="/rig1")``; found by itself when the bag holds one loop; an error
naming the namespaces found when it holds several). Bags of the former absolute names
(``/ehs/plant/joint_state``) hold their loop in namespace ``/ehs``. The fixed-layout CDR messages of the loop
are decoded column-wise with numpy (one pass per topic, ~100x faster than a per-message
deserializer); any message whose layout differs falls back to rosbags' deserializer.

The metrics are :func:`ehs_ros.study.scoring.series_metrics` (on top of
:func:`ehs_ros.metrics.summarize`), the same as for simulated runs.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from . import topics
from .loop import step_diagnostics
from .errors import RunError
from .metrics import DEFAULT_CONVERGENCE_TOLERANCE_M

NS_PER_S = 1_000_000_000
# The loop's topics a run is read from (keys of topics.yaml).
RUN_TOPIC_KEYS = ("diagnostics", "joint_state", "valve_voltage", "chamber_pressure_a", "chamber_pressure_b",
                  "controller_settings", "plant_settings")
# The plant supervisor's events (JSON strings), read beside the run's topics.
SAFETY_EVENTS_KEY = "safety_events"
#: The controller's status (JSON): its ``pairing`` tells which controller the plant paired with.
CONTROLLER_STATUS_KEY = "controller_status"
#: What the supervisor's action says when it put the valve neutral (e-stop, disarm, a soft
#: stroke or pressure limit, a sensor or state fault, a stale or non-finite command:
#: ehs_ros/loop/supervisor.py): from then on the recording is not the law's closed loop.
VALVE_NEUTRAL_ACTION = "valve neutral"
# A read is worth a progress bar from this many messages on.
PROGRESS_MIN_MESSAGES = 50_000


class RunReadError(RunError, ValueError):
    """The bag cannot be read, or does not hold what a recorded ehs_ros run needs; the message
    names the bag (or its bad file) and says what is wrong."""


@dataclass
class RecordedRun:
    """Series of one recorded run (SI units), by topic."""

    bag_dir: Path
    diagnostics: dict[str, np.ndarray]          # field name -> column (controller diagnostics)
    joint_state: dict[str, np.ndarray]          # stamp_ns, stamp_s, y_m, y_dot_m_per_s, net_force_N, received_s
    valve_voltage: dict[str, np.ndarray]        # stamp_ns, stamp_s, u_V
    controller_settings: dict[str, Any] = field(default_factory=dict)
    plant_settings: dict[str, Any] = field(default_factory=dict)
    #: Messages in the bag per topics.yaml key: every per-step topic (joint_state, both chamber
    #: pressures, clock, valve_voltage, diagnostics) and the two settings topics.
    message_counts: dict[str, int] = field(default_factory=dict)
    chamber_pressure: dict[str, np.ndarray] = field(default_factory=dict)   # stamp_ns, stamp_s, P1_Pa, P2_Pa
    custom_data: dict[str, str] = field(default_factory=dict)               # metadata.yaml custom_data
    namespace: str = "/"                                                     # the loop's namespace read
    topics: dict[str, str] = field(default_factory=dict)                    # every topic of the bag -> type
    #: The recorder's ``ehs_ros.completeness`` record (docs/loop_protocol.md); None: the bag
    #: has none (recorded before issue 6, or the recorder was killed), completeness unknown.
    completeness: dict[str, Any] | None = None
    #: Every controller settings revision, in the order recorded (custom_data
    #: ``controller.settings_history``, else the bag's controller settings messages).
    settings_history: list[Any] = field(default_factory=list)
    #: The plant supervisor's events (topic ``safety_events``) in the order recorded, each its
    #: JSON object (event, action, detail, value, stamp_ns: the sample time, t_ns) plus
    #: ``t_s``: seconds from the run's first sample (the diagnostics' t), None where unknown.
    safety_events: list[dict[str, Any]] = field(default_factory=list)
    #: What the reader found wrong with the bag and read around (a damaged summary read by
    #: scanning; best effort: what it skipped), one line each.
    bag_warnings: list[str] = field(default_factory=list)

    def valve_neutral_events(self) -> list[dict[str, Any]]:
        """The safety events in which the supervisor put the valve neutral: after the first,
        the recorded run is not the law's closed loop any more (a run the supervisor cut)."""
        return [e for e in self.safety_events if VALVE_NEUTRAL_ACTION in str(e.get("action", ""))]

    @property
    def missed_ticks(self) -> dict[str, Any] | None:
        """The realtime plant's missed ticks (:mod:`ehs_ros.loop.missed_ticks`), from the
        completeness record; None when the bag does not say (lockstep, an older recorder)."""
        record = (self.completeness or {}).get("missed_ticks")
        return record if isinstance(record, dict) else None

    def stale_policy_line(self) -> str | None:
        """A realtime run's stale-command policy in one line (from the plant's settings: hold
        up to ``stale_timeout_s``, then the ramp to 0 V) with the bound a dead controller's
        valve is neutral within; None for a run without one (lockstep)."""
        settings = self.plant_settings
        stale = settings.get("stale_timeout_s")
        supervisor = settings.get("supervisor") or {}
        if not isinstance(stale, (int, float)) or isinstance(stale, bool) or stale <= 0:
            return None
        rate, limit = supervisor.get("stale_ramp_V_per_s"), supervisor.get("valve_limit_V")
        if isinstance(rate, (int, float)) and rate > 0 and isinstance(limit, (int, float)):
            ramp = limit / rate
            return (f"stale policy: hold the last command {stale:g} s, then ramp to 0 V within {ramp:.3g} s (a dead "
                    f"controller: valve neutral within {stale + ramp:.3g} s of its last command's sample)")
        return f"stale policy: hold the last command {stale:g} s, then neutral (a step)"

    def missed_ticks_line(self) -> str | None:
        """One line on the plant's missed ticks, loud above 0.1 %; None when there were none."""
        from .loop.missed_ticks import missed_ticks_line

        return missed_ticks_line(self.missed_ticks)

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
        from .study.scoring import series_metrics

        d = self.diagnostics
        if d["t_s"].size == 0:
            raise RunReadError(f"{self.bag_dir}: no controller diagnostics recorded")
        out = series_metrics(d["t_s"], d["e_m"], d["u_V"], d.get("e_ddot_m_per_s2"),
                             window_start_s=window_start_s, activation_s=self.activation_delay_s,
                             tolerance_m=tolerance_m, tau_s=self.tau_s)
        out["samples"] = int(d["t_s"].size)
        out.update(self.loop_statistics())
        return out

    def loop_statistics(self) -> dict[str, float]:
        """Wall time of the loop (recorder receive times) and p50/p99 of the controller's
        period, latency and compute time [s], where recorded."""
        out: dict[str, float] = {}
        received = self.joint_state.get("received_s", np.empty(0))
        if received.size > 1:
            # Wall time the loop took, from the recorder's receive times of the first and last sample.
            out["loop_wall_time_s"] = float(received.max() - received.min())
            if out["loop_wall_time_s"] > 0:
                out["samples_per_s_wall"] = (received.size - 1) / out["loop_wall_time_s"]
        for name in ("period_s", "latency_s", "compute_s"):
            column = self.diagnostics.get(name)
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


def safety_event_text(event: Mapping[str, Any]) -> str:
    """One safety event in words: ``estop at t = 1.5 s: valve neutral, latched until reset
    (estop service)``."""
    t_s = event.get("t_s")
    when = f"t = {t_s:.6g} s" if isinstance(t_s, (int, float)) else "an unknown time"
    detail = event.get("detail")
    return (f"{event.get('event', '?')} at {when}: {event.get('action', '?')}"
            + (f" ({detail})" if detail else ""))


def safety_cut_note(events: Sequence[Mapping[str, Any]], what: str = "metrics") -> str:
    """The note for a run the plant's supervisor cut (``events``: its valve-neutral events,
    :meth:`RecordedRun.valve_neutral_events`), in the words every command uses beside the
    run's ``what`` (ehs-ros run: its metrics; compare: its metrics and differences)."""
    first = events[0].get("t_s") if events else None
    since = f" from t = {first:.6g} s on" if isinstance(first, (int, float)) else ""
    return ("CUT BY THE PLANT'S SAFETY SUPERVISOR: " + "; ".join(safety_event_text(e) for e in events)
            + f". Its {what} include the time{since} when the valve did not follow "
              "the law: not a complete run of its law.")


def _safety_events(texts: Sequence[str], first_stamp_ns: int | None) -> list[dict[str, Any]]:
    """The recorded safety_events strings as dicts, with t_s from the first sample's stamp; a
    string that is not a JSON object is kept as its text (event "unreadable")."""
    events = []
    for text in texts:
        value = _json_or_none(text)
        event = dict(value) if isinstance(value, dict) else {"event": "unreadable", "action": "?", "detail": text}
        stamp = event.get("stamp_ns")
        event["t_s"] = ((stamp - first_stamp_ns) * 1e-9 if isinstance(stamp, int) and not isinstance(stamp, bool)
                        and first_stamp_ns is not None else None)
        events.append(event)
    return events


def _paired_identities(events: Sequence[Mapping[str, Any]], statuses: Sequence[Any]) -> set[str]:
    """The identities of the controllers the plant paired with: the ``pairing`` of its
    ``paired`` events, matched with the controllers' status (each says the pairing it holds).
    Empty when the bag does not tell (older bags, no status recorded): then every controller
    settings message counts."""
    pairings = {e["value"].get("pairing") for e in events
                if e.get("event") == "paired" and isinstance(e.get("value"), dict)}
    identities = set()
    for status in statuses:
        if isinstance(status, dict) and isinstance(status.get("pairing"), dict) and \
                status["pairing"].get("pairing") in pairings and status.get("identity"):
            identities.add(str(status["identity"]))
    return identities


def _json_or_none(text: str | None) -> Any:
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return None


# ============================================================================ reading a bag
def _resolve_namespace(bag: Path, present: Iterable[str], namespace: str | None) -> str:
    """The namespace of the loop to read ('/' for the root; a bag of the former ``/ehs/...``
    names holds its loop in '/ehs'): ``namespace``, or the only loop the bag holds."""
    try:
        return topics.select_namespace(present, namespace, str(bag))
    except topics.NamespaceError as exc:
        raise RunReadError(str(exc)) from None


def read_run(bag_dir: str | Path, namespace: str | None = None, progress: bool | None = False,
             best_effort: bool = False) -> RecordedRun:
    """Read the run recorded in ``bag_dir`` (a bag directory or storage file).

    ``namespace``: the namespace of the loop's nodes (e.g. "/rig1", "/" for the root); None:
    the only loop of the bag (RunReadError naming the namespaces found if there are several).
    ``progress``: a tqdm bar on stderr for long reads (None: only on a terminal).
    ``best_effort``: read the readable part of a damaged bag (see :mod:`ehs_ros.bag.reader`).
    Raises :class:`RunReadError` naming the bag (or its bad file) for a missing, corrupt,
    truncated or foreign bag."""
    from .bag.reader import BagReadError, open_bag

    bag_dir = Path(bag_dir)
    if not best_effort and bag_dir.is_dir() and any(bag_dir.glob("*.mcap")):
        from .bag.verify import verify_bag

        health = verify_bag(bag_dir)  # every chunk CRC-checked: never read a damaged bag as if whole
        # A bag without metadata.yaml is allowed (the storage files say what they hold); damaged
        # storage files, or a metadata.yaml that disagrees with them, are not.
        metadata_absent = not (bag_dir / "metadata.yaml").exists()
        # A file whose only fault is its summary (index, Statistics) loses nothing: the reader
        # scans its data section instead, and the run says so (RecordedRun.bag_warnings).
        if health.files and (not all(f.intact or (not f.damage and f.messages_lost == 0)
                                     for f in health.files)
                             or (health.metadata_problems and not metadata_absent)):
            raise RunReadError(f"{health.summary()}; see `ehs-ros repair --check {bag_dir}`, repair "
                               f"it with `ehs-ros repair {bag_dir}`")
    try:
        with open_bag(bag_dir, best_effort=best_effort) as bag:
            run = _read(bag, bag_dir, namespace, progress)
        for warning in run.bag_warnings:     # one line each, whichever tool reads the run
            print(f"warning: {warning}", file=sys.stderr, flush=True)
        return run
    except BagReadError as exc:
        raise RunReadError(str(exc)) from exc


def _read(bag: Any, bag_dir: Path, namespace: str | None, progress: bool | None) -> RecordedRun:
    present = bag.topics
    ns = _resolve_namespace(bag_dir, present, namespace)
    by_topic = {topics.topic_name(k, ns): k for k in (*RUN_TOPIC_KEYS, SAFETY_EVENTS_KEY, CONTROLLER_STATUS_KEY)}
    types: dict[str, str] = {}
    for name, key in by_topic.items():
        info = present.get(name)
        if info is None:
            continue
        expected = topics.topic_type(key)
        legacy = key == "diagnostics" and _ros2_type(info.type) == step_diagnostics.LEGACY_TYPE_NAME
        if _ros2_type(info.type) != _ros2_type(expected) and not legacy:
            raise RunReadError(f"{bag_dir}: topic {name} has type {info.type}, the loop's is {expected}")
        types[key] = info.type
    wanted = [name for name, key in by_topic.items() if key in types]
    raws: dict[str, list[bytes]] = {k: [] for k in by_topic.values()}
    log_ns: dict[str, list[int]] = {k: [] for k in by_topic.values()}
    total = sum(present[name].message_count for name in wanted)
    bar = None
    if progress is not False and total >= PROGRESS_MIN_MESSAGES:
        from tqdm import tqdm
        bar = tqdm(total=total, desc=f"reading {bag_dir.name}", unit="msg", unit_scale=True, leave=False,
                   disable=None if progress is None else False, file=sys.stderr)
    try:
        for i, message in enumerate(bag.messages(topics=wanted)):
            key = by_topic[message.topic]
            raws[key].append(message.data)
            log_ns[key].append(message.log_time_ns)
            if bar is not None and i % 10000 == 9999:
                bar.update(10000)
    finally:
        if bar is not None:
            bar.close()

    def fallback(key: str) -> Any:
        msgtype = types[key]
        return lambda raw: bag.typestore.deserialize_cdr(raw, msgtype)

    settings: dict[str, dict[str, Any]] = {}
    texts: dict[str, list[str]] = {"controller_settings": [], "plant_settings": []}
    events = [fallback(SAFETY_EVENTS_KEY)(raw).data for raw in raws[SAFETY_EVENTS_KEY]]
    paired = _paired_identities(_safety_events(events, None), [_json_or_none(fallback(CONTROLLER_STATUS_KEY)(raw).data)
                                                                for raw in raws[CONTROLLER_STATUS_KEY]])
    for key in ("controller_settings", "plant_settings"):
        for raw in raws[key]:
            text = fallback(key)(raw).data
            try:
                value = json.loads(text)
            except json.JSONDecodeError as exc:
                raise RunReadError(f"{bag_dir}: {topics.topic_name(key, ns)} is not JSON: {exc}") from exc
            if key == "controller_settings" and paired and isinstance(value, dict) and \
                    value.get("identity") not in paired:
                continue        # another controller on the loop's topics (not paired): not the run's
            texts[key].append(text)
            settings[key] = value if isinstance(value, dict) else {"settings": value}
    custom = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in bag.custom_data.items()}
    completeness = _json_or_none(custom.get("ehs_ros.completeness"))
    history = _json_or_none(custom.get("controller.settings_history"))
    if isinstance(history, list) and paired:
        history = [h for h in history if not isinstance(h, dict) or h.get("identity") in paired]
    if not isinstance(history, list):
        history = [_json_or_none(text) or {"settings": text} for text in texts["controller_settings"]]
    for key, prefix in (("controller_settings", "controller."), ("plant_settings", "plant.")):
        if key not in settings:          # settings topics not recorded: metadata custom_data holds them
            settings[key] = _unflatten(custom, prefix)

    if raws["diagnostics"] and _ros2_type(types["diagnostics"]) == step_diagnostics.LEGACY_TYPE_NAME:
        diag, labels = _decode_diagnostics(raws["diagnostics"], fallback("diagnostics"))
        if labels is None:
            raise RunReadError(f"{bag_dir}: diagnostics carry no field labels in layout.dim[0].label")
    else:
        diag, labels = _decode_step_diagnostics(raws["diagnostics"],
                                                fallback("diagnostics") if raws["diagnostics"] else None)
    js = _decode_joint_state(raws["joint_state"], fallback("joint_state") if raws["joint_state"] else None)
    vv = _decode_joint_state(raws["valve_voltage"], fallback("valve_voltage") if raws["valve_voltage"] else None)
    pa = _decode_pressure(raws["chamber_pressure_a"],
                          fallback("chamber_pressure_a") if raws["chamber_pressure_a"] else None)
    pb = _decode_pressure(raws["chamber_pressure_b"],
                          fallback("chamber_pressure_b") if raws["chamber_pressure_b"] else None)

    def ordered(columns: dict[str, np.ndarray], first: str) -> dict[str, np.ndarray]:
        order = np.argsort(columns[first], kind="stable")
        return {k: v[order] for k, v in columns.items()}

    names = labels or ["t_s"]
    diagnostics = ordered({n: (diag[:, i] if diag.shape[1] > i else np.empty(0)) for i, n in enumerate(names)}, "t_s")
    joint_state = ordered({"stamp_ns": js[0], "stamp_s": _seconds(js[0]), "y_m": js[1][:, 0],
                           "y_dot_m_per_s": js[2][:, 0],
                           "net_force_N": js[3][:, 0],
                           "received_s": np.asarray(log_ns["joint_state"], dtype=np.int64) * 1e-9}, "stamp_ns")
    valve_voltage = ordered({"stamp_ns": vv[0], "stamp_s": _seconds(vv[0]), "u_V": vv[3][:, 0]}, "stamp_ns")
    chamber = {}
    if pa[0].size and pb[0].size:
        # P1 and P2 of the same sample share its stamp; a sample with only one of them is left out.
        stamps, ia, ib = np.intersect1d(pa[0], pb[0], assume_unique=False, return_indices=True)
        chamber = {"stamp_ns": stamps, "stamp_s": _seconds(stamps), "P1_Pa": pa[1][ia], "P2_Pa": pb[1][ib]}
    first_stamp = int(joint_state["stamp_ns"][0]) if joint_state["stamp_ns"].size else None
    safety = _safety_events(events, first_stamp)
    return RecordedRun(
        bag_dir=bag_dir, diagnostics=diagnostics, joint_state=joint_state, valve_voltage=valve_voltage,
        controller_settings=settings.get("controller_settings", {}),
        plant_settings=settings.get("plant_settings", {}),
        message_counts={**{k: len(raws[k]) for k in RUN_TOPIC_KEYS}, "clock": _clock_count(present, ns)},
        chamber_pressure=chamber, custom_data=custom, namespace=ns,
        topics={name: info.type for name, info in present.items()},
        completeness=completeness if isinstance(completeness, dict) else None, settings_history=history,
        safety_events=safety, bag_warnings=list(bag.problems))


def _clock_count(present: Mapping[str, Any], namespace: str) -> int:
    """Messages of the loop's clock (not read: the bag's count): its own ``<ns>/clock`` (remapped
    into the namespace), else ``/clock``; 0 if neither is recorded (a realtime run has none)."""
    for name in (topics.resolve_name("clock", namespace), topics.topic_name("clock", namespace)):
        if name in present:
            return int(present[name].message_count)
    return 0


def _seconds(stamp_ns: np.ndarray) -> np.ndarray:
    """Integer-ns stamps as seconds (sec + nanosec*1e-9, as the stamps read)."""
    return (stamp_ns // NS_PER_S).astype(np.float64) + (stamp_ns % NS_PER_S).astype(np.float64) * 1e-9


def _ros2_type(name: str) -> str:
    """'sensor_msgs/JointState' and 'sensor_msgs/msg/JointState' are the same type."""
    parts = name.split("/")
    return "/".join([parts[0], "msg", parts[-1]]) if len(parts) == 2 else name


def _unflatten(custom: dict[str, str], prefix: str) -> dict[str, Any]:
    """custom_data ``<prefix>key: value`` (values JSON where they parse) -> {key: value}."""
    out: dict[str, Any] = {}
    for k, v in custom.items():
        if k.startswith(prefix):
            try:
                out[k[len(prefix):]] = json.loads(v)
            except (TypeError, ValueError):
                out[k[len(prefix):]] = v
    return out


# ============================================================================ column-wise CDR decoding
class _Walk:
    """Offsets of one little-endian CDR message's fields (for the loop's fixed-layout types).
    ``lengths``: offsets of every length prefix, which must be equal in all messages for them
    to share the layout."""

    def __init__(self, buf: bytes):
        if len(buf) < 4 or buf[:2] != b"\x00\x01":           # CDR_LE encapsulation
            raise ValueError("not little-endian CDR")
        self.buf = buf
        self.pos = 4
        self.lengths: list[int] = []

    def align(self, n: int) -> None:
        self.pos = 4 + ((self.pos - 4 + n - 1) // n) * n

    def u32(self, length: bool = True) -> int:
        self.align(4)
        if self.pos + 4 > len(self.buf):
            raise ValueError("truncated")
        if length:
            self.lengths.append(self.pos)
        value = int.from_bytes(self.buf[self.pos:self.pos + 4], "little")
        self.pos += 4
        return value

    def string(self) -> None:
        n = self.u32()               # (not `self.pos += self.u32()`: that adds to the old pos)
        self.pos += n

    def header(self) -> int:
        self.align(4)
        stamp = self.pos
        self.pos += 8
        self.string()
        return stamp

    def f64(self) -> int:
        self.align(8)
        off = self.pos
        self.pos += 8
        return off

    def f64_seq(self) -> tuple[int, int]:
        n = self.u32()
        if n:
            self.align(8)
        off = self.pos
        self.pos += 8 * n
        return off, n

    def check_end(self) -> None:
        if self.pos > len(self.buf):
            raise ValueError("truncated")


def _table(raws: Sequence[bytes], walk: _Walk) -> np.ndarray | None:
    """The messages as a (n, size) byte array if all share the first one's layout, else None."""
    size = len(raws[0])
    if any(len(r) != size for r in raws):
        return None
    table = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), size)
    check = [0, 1] + [p + i for p in walk.lengths for i in range(4)]
    if not np.all(table[:, check] == table[0, check]):
        return None
    return table


def _f64(table: np.ndarray, off: int, n: int = 1) -> np.ndarray:
    return np.ascontiguousarray(table[:, off:off + 8 * n]).view("<f8").reshape(len(table), n)


def _stamps(table: np.ndarray, off: int) -> np.ndarray:
    """header.stamp as integer nanoseconds."""
    sec = np.ascontiguousarray(table[:, off:off + 4]).view("<i4").ravel().astype(np.int64)
    nsec = np.ascontiguousarray(table[:, off + 4:off + 8]).view("<u4").ravel().astype(np.int64)
    return sec * NS_PER_S + nsec


def _decode_joint_state(raws: list[bytes], fallback: Any) -> tuple[np.ndarray, ...]:
    """(stamp [ns], position, velocity, effort) of JointState messages (first joint of each)."""
    if not raws:
        empty = np.empty((0, 1))
        return np.empty(0, dtype=np.int64), empty, empty, empty
    try:
        w = _Walk(raws[0])
        stamp = w.header()
        for _ in range(w.u32()):
            w.string()
        fields = [w.f64_seq() for _ in range(3)]
        w.check_end()
        table = _table(raws, w)
    except ValueError:
        table = None
    if table is not None:
        return (_stamps(table, stamp), *(_f64(table, off, 1) if n else np.full((len(raws), 1), np.nan)
                                         for off, n in fields))
    rows, stamps = [], []
    for raw in raws:
        m = fallback(raw)
        s = m.header.stamp
        rows.append((_first(m.position), _first(m.velocity), _first(m.effort)))
        stamps.append(s.sec * NS_PER_S + s.nanosec)
    a = np.array(rows, dtype=float).reshape(-1, 3)
    return np.array(stamps, dtype=np.int64), a[:, 0:1], a[:, 1:2], a[:, 2:3]


def _first(values: Any) -> float:
    return float(values[0]) if len(values) else float("nan")


def _decode_pressure(raws: list[bytes], fallback: Any) -> tuple[np.ndarray, np.ndarray]:
    """(stamp [ns], fluid_pressure [Pa]) of FluidPressure messages."""
    if not raws:
        return np.empty(0, dtype=np.int64), np.empty(0)
    try:
        w = _Walk(raws[0])
        stamp = w.header()
        off = w.f64()
        w.f64()
        w.check_end()
        table = _table(raws, w)
    except ValueError:
        table = None
    if table is not None:
        return _stamps(table, stamp), _f64(table, off)[:, 0]
    stamps = [fallback(raw) for raw in raws]
    return (np.array([m.header.stamp.sec * NS_PER_S + m.header.stamp.nanosec for m in stamps], dtype=np.int64),
            np.array([m.fluid_pressure for m in stamps], dtype=float))


def _decode_step_diagnostics(raws: list[bytes], fallback: Any) -> tuple[np.ndarray, list[str] | None]:
    """(rows, field names) of DiagnosticArray diagnostics (:mod:`ehs_ros.loop.step_diagnostics`):
    the keys of status[0] in the first message's order; a field a message lacks is NaN."""
    if not raws:
        return np.empty((0, 0)), None
    decode, to_float = step_diagnostics.decode, step_diagnostics.to_float
    labels: list[str] | None = None
    rows = []
    for raw in raws:
        decoded = decode(raw)
        if decoded is None:                        # big-endian or odd: the full deserializer
            m = fallback(raw)
            values = {kv.key: kv.value for kv in m.status[0].values} if len(m.status) else {}
        else:
            values = decoded[1]
        if labels is None:
            labels = list(values)
        rows.append([to_float(values.get(name, "nan")) for name in labels])
    width = len(labels or [])
    return np.array(rows, dtype=float).reshape(-1, width), labels


def _decode_diagnostics(raws: list[bytes], fallback: Any) -> tuple[np.ndarray, list[str] | None]:
    """(rows of data, labels of layout.dim[0]) of Float64MultiArray diagnostics (bags
    recorded before issue 9)."""
    if not raws:
        return np.empty((0, 0)), None
    try:
        w = _Walk(raws[0])
        n_dim = w.u32()
        label_at = None
        for i in range(n_dim):
            n = w.u32()
            if i == 0:
                label_at = (w.pos, n)
            w.pos += n
            w.u32(length=False)
            w.u32(length=False)
        w.u32(length=False)                  # data_offset
        off, n = w.f64_seq()
        w.check_end()
        table = _table(raws, w)
    except ValueError:
        table = None
    if table is not None:
        labels = None
        if label_at is not None and label_at[1] > 1:
            labels = raws[0][label_at[0]:label_at[0] + label_at[1] - 1].decode("utf-8", "replace").split(",")
            # Every message must carry the same labels for one decode to serve them all.
            label_bytes = slice(label_at[0], label_at[0] + label_at[1])
            if not np.all(table[:, label_bytes] == table[0, label_bytes]):
                table = None
        if table is not None:
            return _f64(table, off, n), labels
    rows, labels = [], None
    for raw in raws:
        m = fallback(raw)
        if labels is None and len(m.layout.dim):
            labels = m.layout.dim[0].label.split(",")
        rows.append(np.asarray(m.data, dtype=float))
    width = len(labels) if labels else (len(rows[0]) if rows else 0)
    return np.array([r[:width] if r.size >= width else np.pad(r, (0, width - r.size), constant_values=np.nan)
                     for r in rows], dtype=float).reshape(-1, width), labels


# ============================================================================ figure of one run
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
