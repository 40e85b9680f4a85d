"""The recorder's completeness accounting: what the bag holds against what was published.

Plain Python, no ROS. The recorder feeds it every message it writes (topic name and sample
stamp), the plant's settings (mode, ``tau_s``, planned ``samples``) and the plant's and the
controller's status JSON (``published`` counts); it answers the watermark ``through_ns`` the
lockstep plant paces on, and at close the ``ehs_ros.completeness`` record (docs/loop_protocol.md).

Per-step topics and their sample stamps: ``joint_state``, ``chamber_pressure_a``/``_b``,
``valve_voltage``, ``diagnostics`` (header stamp: the DiagnosticArray of a step is stamped
with the sample it answers) and ``clock`` (``clock`` for /clock). The former diagnostics type,
a Float64MultiArray, carried no stamp: its field ``t_s`` (labels in ``layout.dim[0].label``,
in ns rounded, :func:`diagnostics_stamp_ns`) stands in, with ``relative_diagnostics``.

What is exact and what is approximate:

- **Lockstep** (sample k stamped ``k*tau_ns``): the missing samples of each per-step topic are
  exact inside ``[0, end]``, where ``end`` is the last sample seen on any per-step topic (plant
  topics) or on any controller topic (``valve_voltage``, ``diagnostics``): the controller
  answers the plant's samples, it never has to answer one the plant did not publish. A
  missing *tail* (the last samples lost on every topic of a group) is caught by the counts:
  ``published - written`` messages not in the bag, taken to be the samples after ``end``
  (exact when the lost tail holds no resend). Without any status, a run that reached the
  plant's planned last sample (its settings' ``samples``) with no hole is complete.
- **Realtime** (stamps are wall-clock sample times, no grid): the number of missing messages
  is exact (``published - written``, from the publishers' final status); where they are is
  approximate: the gaps of more than 1.5 periods between consecutive stamps, which also
  contain the samples the realtime plant missed by itself (its deadline misses). With
  ``relative_diagnostics`` (the former Float64MultiArray), the diagnostics stamp in realtime
  is ``t_s`` counted from the controller's first answered sample; its ranges are then shifted
  by the first ``valve_voltage`` stamp written (approximate).
- Resends (a lockstep plant publishing the current sample again, the controller answering a
  stamp again) are counted as duplicates; they are in ``published`` and ``written`` alike.
- A status without ``identity`` is told apart from a restarted instance of the same node by
  its counts: a count that goes down starts a new instance (the old counts are kept).

- More than one publisher at once on a per-step topic (the recorder asks the ROS graph,
  :meth:`CompletenessTracker.note_publishers`; /clock aside, which has its own warning): two
  plants or two controllers on one loop's topics. Their messages cannot be told apart, so
  such a bag is never complete, whatever the counts say (``mixed_publishers``).

The record also carries the realtime plant's ``missed_ticks`` (from its status: ticks it
should have taken and did not, :mod:`ehs_ros.loop.missed_ticks`): samples never published, so
not a problem of the bag, but part of the run's result.

The bag is ``complete`` when ``problems`` is empty. Only the per-step topics decide it; a
count deficit on another topic (a status or settings message published before the recorder
joined: latched topics keep the last one only) is a warning.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Iterable, Mapping, Sequence

from ..errors import ConfigError
from ..validation import check_period

PLANT_KEYS = ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "clock")
CONTROLLER_KEYS = ("valve_voltage", "diagnostics")
PER_STEP_KEYS = PLANT_KEYS + CONTROLLER_KEYS
DIAGNOSTICS_KEY = "diagnostics"
STAMP_FIELD = "t_s"
MAX_RANGES = 1000          # missing_ranges listed per topic (the count stays exact)
MAX_STORED_GAPS = 100_000  # realtime gaps kept while recording
CUSTOM_DATA_KEY = "ehs_ros.completeness"
NS_PER_S = 1_000_000_000


# ------------------------------------------------------------------ stamps from CDR
_U32 = {1: struct.Struct("<I"), 0: struct.Struct(">I")}
_F64 = {1: struct.Struct("<d"), 0: struct.Struct(">d")}
_label_index: dict[bytes, int | None] = {}


def diagnostics_stamp_ns(data: bytes) -> int | None:
    """``data[t_s]`` of a serialized std_msgs/Float64MultiArray in ns (rounded), or None.

    XCDR1: 4-byte encapsulation header, then ``layout.dim`` (uint32 count; per dimension a
    string label, uint32 size, uint32 stride), uint32 ``data_offset``, ``data`` (uint32 count,
    float64 values aligned to 8), alignment counted from the end of the header.
    """
    if len(data) < 12 or data[0] != 0 or data[1] not in (0, 1):
        return None
    u32, f64 = _U32[data[1]], _F64[data[1]]
    try:
        (dims,) = u32.unpack_from(data, 4)
        if dims < 1:
            return None
        (length,) = u32.unpack_from(data, 8)
        label = bytes(data[12:12 + length])
        offset = 12 + length
        index = _label_index.get(label, -1)
        if index == -1:
            names = label.rstrip(b"\0").decode("utf-8", "replace").split(",")
            index = names.index(STAMP_FIELD) if STAMP_FIELD in names else None
            if len(_label_index) < 64:
                _label_index[label] = index
        if index is None:
            return None
        offset += -(offset - 4) % 4 + 8               # size, stride
        for _ in range(dims - 1):
            (length,) = u32.unpack_from(data, offset)
            offset += 4 + length
            offset += -(offset - 4) % 4 + 8
        offset += 4                                   # data_offset
        (count,) = u32.unpack_from(data, offset)
        offset += 4
        if index >= count:
            return None
        offset += -(offset - 4) % 8
        (t_s,) = f64.unpack_from(data, offset + 8 * index)
    except struct.error:
        return None
    if not math.isfinite(t_s) or abs(t_s) > 1e9:
        return None
    return int(round(t_s * NS_PER_S))


# ------------------------------------------------------------------ one topic
class _Series:
    """The stamps written on one per-step topic."""

    __slots__ = ("name", "key", "written", "next_k", "ahead", "max_k", "duplicates", "off_grid",
                 "bad_stamps", "first_ns", "last_ns", "gaps", "gap_count", "pending")

    def __init__(self, name: str, key: str) -> None:
        self.name = name
        self.key = key
        self.written = 0
        self.next_k = 0                 # lockstep: every sample k < next_k is written
        self.ahead: set[int] = set()    # lockstep: samples > next_k written (after a hole)
        self.max_k = -1
        self.duplicates = 0
        self.off_grid = 0
        self.bad_stamps = 0
        self.first_ns: int | None = None  # realtime
        self.last_ns: int | None = None
        self.gaps: list[tuple[int, int]] = []  # realtime: (stamp before, stamp after)
        self.gap_count = 0
        self.pending: list[int] | None = []    # stamps before the grid is known


@dataclass
class _Instance:
    """The latest status of one publisher instance."""

    identity: str
    published: dict[str, int] = field(default_factory=dict)
    final: bool = False
    missed_ticks: dict[str, Any] | None = None      # a realtime plant's (realtime.missed_ticks)


def _ranges(missing: Iterable[int]) -> list[list[int]]:
    """Sorted sample indices -> [[first, last], ...] of consecutive runs."""
    out: list[list[int]] = []
    for k in missing:
        if out and out[-1][1] == k - 1:
            out[-1][1] = k
        else:
            out.append([k, k])
    return out


def _seconds(ns: int) -> str:
    return f"{ns / NS_PER_S:.6f} s"


class CompletenessTracker:
    """Counts what the recorder writes per topic and checks it against the publishers.

    ``topics`` maps each recorded topic name to its topics.yaml key (None for a topic outside
    topics.yaml); per-step keys get stamp accounting, every topic gets a written count.
    """

    def __init__(self, topics: Mapping[str, str | None]) -> None:
        self._keys = dict(topics)
        self._written = {name: 0 for name in topics}
        self._series: dict[str, _Series] = {
            name: _Series(name, key) for name, key in topics.items() if key in PER_STEP_KEYS}
        self._mode: str | None = None
        self._tau_ns: int | None = None
        self._planned_samples: int | None = None
        self._through_k = -1
        self._at_floor = len(self._series)  # series whose next_k is through_k + 1 (the minimum)
        self._instances: dict[str, _Instance] = {}
        self._retired: list[_Instance] = []
        self.plant_restarts = 0
        #: per-step topic -> the publishers seen at once when there were more than one (most)
        self.mixed_publishers: dict[str, list[str]] = {}
        #: True when the diagnostics stamps are ``t_s`` counted from the first step (the
        #: former Float64MultiArray diagnostics), False for header stamps (DiagnosticArray).
        self.relative_diagnostics = False

    # -- configuration -------------------------------------------------------------------------

    def note_publishers(self, name: str, publishers: Sequence[str]) -> bool:
        """The publishers (node names) the graph shows on topic ``name`` now; True the first
        time a per-step topic (not /clock) has more than one (the bag then is not complete)."""
        series = self._series.get(name)
        if series is None or series.key == "clock" or len(publishers) < 2:
            return False
        first = name not in self.mixed_publishers
        if len(publishers) > len(self.mixed_publishers.get(name, ())):
            self.mixed_publishers[name] = sorted(publishers)
        return first

    @property
    def mode(self) -> str | None:
        return self._mode

    @property
    def tau_ns(self) -> int | None:
        return self._tau_ns

    def set_plant_settings(self, settings: Mapping[str, Any]) -> None:
        """Take ``mode``, ``tau_s`` and ``samples`` from the plant's settings JSON (once: the
        grid of a bag does not change; later settings are ignored unless they agree)."""
        mode = settings.get("mode")
        if mode not in ("lockstep", "realtime"):
            return
        try:
            period = check_period(settings.get("tau_s"), tau_name="plant settings tau_s")
        except ConfigError:
            return
        samples = settings.get("samples")
        if isinstance(samples, int) and not isinstance(samples, bool) and samples > 0:
            self._planned_samples = samples
        if self._tau_ns is not None:
            return
        self._mode = mode
        self._tau_ns = period.tau_ns
        for series in self._series.values():
            pending, series.pending = series.pending, None
            for stamp in pending or ():
                series.written -= 1
                self._account(series, stamp)
        self._update_through()

    # -- messages ------------------------------------------------------------------------------

    def add(self, name: str, stamp_ns: int | None = None) -> bool:
        """One message written on ``name`` with sample stamp ``stamp_ns`` (None: not a
        per-step topic, or no stamp could be read). True if ``through_ns`` advanced."""
        if name in self._written:
            self._written[name] += 1
        else:
            self._written[name] = 1
        series = self._series.get(name)
        if series is None:
            return False
        before = series.next_k
        self._account(series, stamp_ns)
        if series.next_k != before and before == self._through_k + 1:
            # It left the floor; the watermark moves once the last series at the floor has.
            self._at_floor -= 1
            if self._at_floor <= 0:
                return self._update_through()
        return False

    def add_stamps(self, name: str, stamps: Sequence[int | None]) -> bool:
        """:meth:`add` for each stamp of ``stamps`` (messages written on ``name``, in order):
        the same accounting; a lockstep run of consecutive samples costs one comparison."""
        count = len(stamps)
        if not count:
            return False
        self._written[name] = self._written.get(name, 0) + count
        series = self._series.get(name)
        if series is None:
            return False
        before = series.next_k
        tau = self._tau_ns
        if tau is not None and self._mode == "lockstep" and not series.ahead and \
                stamps == list(range(before * tau, (before + count) * tau, tau)):
            series.written += count                  # samples next_k .. next_k + count - 1
            series.next_k = before + count
            if series.next_k - 1 > series.max_k:
                series.max_k = series.next_k - 1
        else:
            account = self._account
            for stamp in stamps:
                account(series, stamp)
        if series.next_k != before and before == self._through_k + 1:
            self._at_floor -= 1
            if self._at_floor <= 0:
                return self._update_through()
        return False

    def _account(self, s: _Series, stamp: int | None) -> None:
        s.written += 1
        if stamp is None:
            s.bad_stamps += 1
            return
        tau = self._tau_ns
        if tau is None:
            s.pending.append(stamp)  # type: ignore[union-attr]
            return
        if self._mode == "lockstep":
            k, rest = divmod(stamp, tau)
            if rest or k < 0:
                s.off_grid += 1
                return
            if k == s.next_k:
                k += 1
                ahead = s.ahead
                while k in ahead:
                    ahead.discard(k)
                    k += 1
                s.next_k = k
                if k - 1 > s.max_k:
                    s.max_k = k - 1
            elif k < s.next_k or k in s.ahead:
                s.duplicates += 1
                if k == 0 and s.key == "joint_state" and s.max_k > 0:
                    self.plant_restarts += 1
            else:
                s.ahead.add(k)
                if k > s.max_k:
                    s.max_k = k
            return
        last = s.last_ns
        if last is None:
            s.first_ns = s.last_ns = stamp
            return
        gap = stamp - last
        if gap <= 0:
            s.duplicates += 1
            return
        if 2 * gap > 3 * tau:
            s.gap_count += 1
            if len(s.gaps) < MAX_STORED_GAPS:
                s.gaps.append((last, stamp))
        s.last_ns = stamp

    def _update_through(self) -> bool:
        if self._mode != "lockstep" or not self._series:
            return False
        floor = min(s.next_k for s in self._series.values())
        self._at_floor = sum(1 for s in self._series.values() if s.next_k == floor)
        through = floor - 1
        if through != self._through_k:
            self._through_k = through
            return True
        return False

    @property
    def through_ns(self) -> int | None:
        """The watermark: every per-step topic holds every sample stamped <= it (lockstep);
        None before sample 0 is complete, and always in realtime."""
        if self._mode != "lockstep" or self._through_k < 0 or self._tau_ns is None:
            return None
        return self._through_k * self._tau_ns

    @property
    def written(self) -> dict[str, int]:
        return dict(self._written)

    # -- publishers' status --------------------------------------------------------------------

    def resolve(self, topic: str) -> str | None:
        """The recorded topic a status names (a name, a topics.yaml key, or a remapped name
        ending in a recorded name)."""
        if topic in self._keys:
            return topic
        for name, key in self._keys.items():
            if topic == key or (topic.endswith(name) and name.startswith("/")):
                return name
        return None

    def add_status(self, status: Mapping[str, Any]) -> bool:
        """A plant or controller status (parsed JSON). False if it carries no usable counts."""
        published = status.get("published")
        if not isinstance(published, Mapping):
            return False
        counts: dict[str, int] = {}
        for topic, count in published.items():
            name = self.resolve(str(topic))
            if name is not None and isinstance(count, int) and not isinstance(count, bool) \
                    and count >= 0:
                counts[name] = count
        identity = str(status.get("identity") or status.get("node") or "?")
        previous = self._instances.get(identity)
        if previous is not None and any(counts.get(t, 0) < c for t, c in previous.published.items()):
            self._retired.append(previous)   # the same name counting from 0: a new instance
        realtime = status.get("realtime")
        missed = realtime.get("missed_ticks") if isinstance(realtime, Mapping) else None
        if previous is not None and missed is None:
            missed = previous.missed_ticks
        self._instances[identity] = _Instance(identity, counts, bool(status.get("final")),
                                              dict(missed) if isinstance(missed, Mapping) else None)
        return True

    def missed_ticks(self) -> dict[str, Any] | None:
        """The realtime plant's missed ticks (its status's ``realtime.missed_ticks``,
        :mod:`ehs_ros.loop.missed_ticks`), summed over its instances; None if no status
        carried them (lockstep, or an older plant)."""
        records = [i.missed_ticks for i in [*self._retired, *self._instances.values()] if i.missed_ticks]
        if not records:
            return None
        out: dict[str, Any] = dict(records[-1])
        for key in ("due", "taken", "missed"):
            out[key] = sum(int(r.get(key) or 0) for r in records)
        out["longest_gap_s"] = max(float(r.get("longest_gap_s") or 0.0) for r in records)
        out["share"] = out["missed"] / out["due"] if out["due"] else 0.0
        return out

    def add_status_text(self, text: str) -> bool:
        try:
            status = json.loads(text)
        except ValueError:
            return False
        return isinstance(status, dict) and self.add_status(status)

    @property
    def status_sources(self) -> list[str]:
        return sorted(self._instances)

    @property
    def all_final(self) -> bool:
        """Every publisher instance heard from has sent its final status."""
        return bool(self._instances) and all(i.final for i in self._instances.values())

    def published(self) -> dict[str, int]:
        """Messages published per topic, summed over every instance's latest status."""
        total: dict[str, int] = {}
        for instance in [*self._retired, *self._instances.values()]:
            for name, count in instance.published.items():
                total[name] = total.get(name, 0) + count
        return total

    # -- the record ----------------------------------------------------------------------------

    def report(self) -> dict[str, Any]:
        """The ``ehs_ros.completeness`` record (JSON-ready)."""
        published = self.published()
        problems: list[str] = []
        warnings: list[str] = []
        topics: dict[str, dict[str, Any]] = {}
        tau = self._tau_ns
        mode = self._mode
        if mode is None and self._series:
            problems.append("no plant settings recorded: the sample grid is unknown")
        plant_end = max((s.max_k for s in self._series.values()), default=-1)
        controller_end = max((s.max_k for s in self._series.values()
                              if s.key in CONTROLLER_KEYS), default=-1)
        first_valve = next((s.first_ns for s in self._series.values()
                            if s.key == "valve_voltage" and s.first_ns is not None), None)
        # A publisher whose final status never came counted only up to its last status: more
        # written than that is its own later messages, not another publisher's.
        unfinished = [i for i in self._instances.values() if not i.final]
        counted_early = {name for i in unfinished for name in i.published}
        if mode == "realtime":   # (lockstep: the sample grid finds the holes without the counts)
            for instance in unfinished:
                keys = {self._keys.get(name) for name in instance.published}
                role = ("the controller's" if keys & set(CONTROLLER_KEYS) else
                        "the plant's" if keys & set(PLANT_KEYS) else f"{instance.identity}'s")
                problems.append(f"{role} final status never arrived: it died or was killed "
                                f"({instance.identity}); its messages after its last status are "
                                "unverified")
        for name, written in self._written.items():
            entry: dict[str, Any] = {"published": published.get(name), "written": written}
            series = self._series.get(name)
            if series is not None and mode == "realtime" and series.key == "clock" and not written \
                    and not published.get(name):
                series = None   # the realtime plant publishes no /clock: nothing to account
            if series is not None:
                end_k = plant_end if series.key in PLANT_KEYS else controller_end
                planned = self._planned_samples
                entry.update(self._series_entry(
                    series, published.get(name), problems, warnings, end_k,
                    planned is not None and end_k == planned - 1, first_valve,
                    counted_to_the_end=name not in counted_early))
            elif name in published and written < published[name]:
                # latched or event topics (status, settings): a late joiner gets the last one only
                warnings.append(f"{name}: {published[name] - written} of {published[name]} "
                                "published messages not in the bag")
            topics[name] = entry
        for name, nodes in sorted(self.mixed_publishers.items()):
            problems.append(f"{name}: {len(nodes)} publishers at once ({', '.join(nodes)}): the bag mixes their "
                            "messages (one plant and one controller per loop)")
        return {
            "complete": not problems,
            "mixed_publishers": dict(sorted(self.mixed_publishers.items())),
            "mode": mode,
            "tau_ns": tau,
            "through_ns": self.through_ns,
            "planned_samples": self._planned_samples,
            "status_sources": self.status_sources,
            "plant_restarts": self.plant_restarts,
            "problems": problems,
            "warnings": warnings,
            "topics": topics,
            # Not a problem of the bag (those samples were never published): the run's own result.
            "missed_ticks": self.missed_ticks(),
        }

    def _series_entry(self, s: _Series, published: int | None, problems: list[str],
                      warnings: list[str], end_k: int, planned_reached: bool,
                      first_valve: int | None, counted_to_the_end: bool = True) -> dict[str, Any]:
        tau = self._tau_ns
        entry: dict[str, Any] = {"duplicates": s.duplicates}
        ranges: list[list[int]] = []
        missing = 0
        exact = True
        deficit = None if published is None else published - s.written
        if s.bad_stamps or s.off_grid:
            problems.append(f"{s.name}: {s.bad_stamps + s.off_grid} messages without a sample "
                            "stamp on the grid")
        if tau is not None and self._mode == "lockstep":
            holes = self._holes(s, end_k)
            missing = sum(b - a + 1 for a, b in holes)
            ranges = [[a * tau, b * tau] for a, b in holes[:MAX_RANGES]]
            if deficit is not None and deficit > missing:
                # Published but neither written nor a hole: a tail lost on every topic of the
                # group, or lost resends; counted exactly, placed after the last sample.
                extra = deficit - missing
                ranges.append([(end_k + 1) * tau, (end_k + extra) * tau])
                missing += extra
                exact = False
            if missing:
                problems.append(f"{s.name}: {missing} samples missing in {len(ranges)} range(s), "
                                f"first at {_seconds(ranges[0][0])}")
            elif deficit is None and not planned_reached:
                problems.append(f"{s.name}: no status gives its published count and it does not "
                                "reach the plant's planned last sample: its tail is unverified")
        elif tau is not None:  # realtime
            exact = False
            offset = first_valve if (s.key == DIAGNOSTICS_KEY and self.relative_diagnostics
                                     and first_valve is not None) else 0
            if deficit is None:
                problems.append(f"{s.name}: no status gives its published count: unverified")
            elif deficit > 0:
                missing = deficit
                half = tau // 2
                ranges = [[a + half + offset, b - half + offset] for a, b in s.gaps[:MAX_RANGES]]
                if not ranges and s.last_ns is not None:
                    ranges = [[s.last_ns + tau + offset, s.last_ns + deficit * tau + offset]]
                problems.append(f"{s.name}: {deficit} of {published} published messages not in "
                                f"the bag (realtime: where is approximate, {len(ranges)} gap(s))")
            if s.gap_count:
                entry["gaps"] = s.gap_count
        if deficit is not None and deficit < 0 and counted_to_the_end:
            warnings.append(f"{s.name}: {-deficit} more messages written than the statuses count "
                            "(another publisher on the topic?)")
        entry.update({"missing": missing, "missing_ranges": ranges, "exact": exact})
        if len(ranges) >= MAX_RANGES:
            entry["missing_ranges_truncated"] = True
        return entry

    @staticmethod
    def _holes(s: _Series, end_k: int) -> list[tuple[int, int]]:
        """Missing sample indices of ``s`` in [0, end_k] as (first, last) runs."""
        holes: list[tuple[int, int]] = []
        k = s.next_k
        for present in sorted(s.ahead):
            if present > end_k:
                break
            if present > k:
                holes.append((k, present - 1))
            k = present + 1
        if k <= end_k:
            holes.append((k, end_k))
        return holes


# ------------------------------------------------------------------ after a repair
REPAIRED_KEY = "ehs_ros.repaired"   # custom_data: "repaired: N of M messages lost" (ehs-ros repair)


def repaired_text(lost: int | None, expected: int, exact: bool) -> str:
    """``repaired: N of M messages lost`` (``at least N`` when ``exact`` is False; an unknown
    number when ``lost`` is None: the messages a killed recorder had not yet flushed)."""
    if lost is None:
        return (f"repaired: an unknown number of messages lost (not flushed when the recording "
                f"stopped), {expected} kept")
    return f"repaired: {'' if exact else 'at least '}{lost} of {expected} messages lost"


def record_after_repair(record: Mapping[str, Any] | None, kept: Mapping[str, int],
                        lost: Mapping[str, int], exact: bool, unknown: bool) -> dict[str, Any]:
    """The ``ehs_ros.completeness`` record of a repaired bag, from what the repair kept.

    ``kept``: messages per topic the repaired bag holds; ``lost``: messages per topic the
    repair could not save (a lower bound unless ``exact``); ``unknown``: some loss could not be
    counted at all. The recorder's record (None: the bag had none) is kept with ``written``
    set to what the bag now holds (the recorder's count in ``recorded``), ``lost_in_repair``
    per topic, the summary line first in ``problems`` and ``repaired``; any loss makes the bag
    incomplete, whatever the recorder found at close.
    """
    out: dict[str, Any] = json.loads(json.dumps(dict(record))) if record is not None else {
        "complete": None, "problems": [], "warnings": [], "topics": {}}
    total_lost = sum(lost.values())
    expected = sum(kept.values()) + total_lost
    text = repaired_text(None if unknown and not total_lost else total_lost, expected,
                         exact and not unknown)
    found = out.get("topics")
    topics: dict[str, Any] = found if isinstance(found, dict) else {}
    for name in sorted(set(kept) | set(lost)):
        old = topics.get(name)
        entry: dict[str, Any] = old if isinstance(old, dict) else {}
        if "written" in entry and "recorded" not in entry:
            entry["recorded"] = entry["written"]
        entry["written"] = kept.get(name, 0)
        if lost.get(name):
            entry["lost_in_repair"] = lost[name]
        topics[name] = entry
    out["topics"] = topics
    problems = [p for p in (out.get("problems") or []) if not str(p).startswith("repaired: ")]
    if total_lost or unknown:
        problems.insert(0, text + (" (" + ", ".join(f"{t}: {n}" for t, n in sorted(lost.items()) if n)
                                   + ")" if total_lost else ""))
        out["complete"] = False
    out["problems"] = problems
    out["repaired"] = {"text": text, "lost": None if unknown and not total_lost else total_lost,
                       "of": expected, "exact": exact and not unknown,
                       "lost_by_topic": {t: n for t, n in sorted(lost.items()) if n}}
    return out
