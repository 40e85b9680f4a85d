"""The recorder's completeness accounting (ehs_ros.loop.completeness) without DDS.

Synthetic stamp streams on the lockstep grid and in realtime: holes, duplicates from
resends, a restarted controller, a lost tail, statuses arriving before or after the data,
settings arriving after the first samples. Each case is checked against the missing ranges
it must produce, computed by hand here.
"""

from __future__ import annotations

import json
import math

import pytest
from rosbags.typesys import Stores, get_typestore

from ehs_ros import topics
from ehs_ros.loop.completeness import CompletenessTracker, diagnostics_stamp_ns

TAU = 1_000_000  # 1 ms
KEYS = ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage", "diagnostics",
        "clock", "controller_settings", "plant_settings")
NAMES = {topics.topic_name(k): k for k in KEYS}
N = {k: topics.topic_name(k) for k in KEYS}
PLANT = ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "clock")
CONTROLLER = ("valve_voltage", "diagnostics")
TS = get_typestore(Stores.ROS2_JAZZY)


def lockstep_tracker(samples: int | None = None) -> CompletenessTracker:
    tracker = CompletenessTracker(NAMES)
    tracker.set_plant_settings({"mode": "lockstep", "tau_s": TAU * 1e-9, "samples": samples})
    return tracker


def feed(tracker: CompletenessTracker, ks, keys=PLANT + CONTROLLER) -> None:
    for k in ks:
        for key in keys:
            tracker.add(N[key], k * TAU)


def status(tracker: CompletenessTracker, node: str, counts: dict[str, int], final=True, **extra) -> None:
    tracker.add_status({"node": node, "published": {N[k]: c for k, c in counts.items()}, "final": final,
                        **extra})


def statuses(tracker: CompletenessTracker, samples: int, plant_extra: int = 0, controller_extra: int = 0) -> None:
    status(tracker, "/plant", {k: samples + plant_extra for k in PLANT})
    status(tracker, "/controller", {k: samples + controller_extra for k in CONTROLLER})


def test_a_complete_lockstep_run_is_complete_and_the_watermark_follows_the_slowest_topic() -> None:
    t = lockstep_tracker()
    assert t.through_ns is None
    for key in PLANT:
        t.add(N[key], 0)
    assert t.through_ns is None                        # no controller topic has sample 0 yet
    assert t.add(N["valve_voltage"], 0) is False
    assert t.add(N["diagnostics"], 0) is True
    assert t.through_ns == 0
    feed(t, range(1, 100))
    assert t.through_ns == 99 * TAU
    statuses(t, 100)
    r = t.report()
    assert r["complete"] is True, r["problems"]
    assert r["problems"] == []
    for key in PLANT + CONTROLLER:
        entry = r["topics"][N[key]]
        assert entry["published"] == entry["written"] == 100
        assert entry["missing_ranges"] == [] and entry["missing"] == 0 and entry["exact"] is True
    json.dumps(r)  # JSON-ready


def test_a_hole_on_every_topic_is_reported_as_one_exact_range_and_holds_the_watermark() -> None:
    t = lockstep_tracker()
    feed(t, range(0, 300))
    feed(t, range(704, 1000))                          # 404 consecutive samples lost
    assert t.through_ns == 299 * TAU
    statuses(t, 1000)
    r = t.report()
    assert r["complete"] is False
    for key in PLANT + CONTROLLER:
        entry = r["topics"][N[key]]
        assert entry["missing_ranges"] == [[300 * TAU, 703 * TAU]]
        assert entry["missing"] == 404 == entry["published"] - entry["written"]
    assert any("404 samples missing" in p and "0.300000 s" in p for p in r["problems"])


@pytest.mark.parametrize("key", PLANT + CONTROLLER)
def test_a_missing_sample_0_is_a_loud_problem_on_any_per_step_topic(key: str) -> None:
    """A discovery race at the start (a publisher that had not yet matched the recorder's
    subscription) loses sample 0 of one topic: the bag is incomplete, never silently, even when
    the publisher did not count the lost copy (it publishes only to matched subscribers) and
    the counts agree with the bag."""
    t = lockstep_tracker(samples=10)
    feed(t, [0], keys=tuple(k for k in PLANT + CONTROLLER if k != key))
    feed(t, range(1, 10))
    status(t, "/plant", {k: 10 - (k == key) for k in PLANT})
    status(t, "/controller", {k: 10 - (k == key) for k in CONTROLLER})
    r = t.report()
    assert t.through_ns is None                        # the lockstep plant would not go on either
    assert r["complete"] is False
    assert r["topics"][N[key]]["missing"] == 1 and r["topics"][N[key]]["missing_ranges"] == [[0, 0]]
    assert [p for p in r["problems"] if p.startswith(N[key])] == [
        f"{N[key]}: 1 samples missing in 1 range(s), first at 0.000000 s"]


def test_a_missing_first_sample_in_realtime_is_a_problem() -> None:
    t = realtime_tracker()
    t0 = 1_700_000_000 * 10**9
    for k in range(1, 100):                            # the first one never arrived
        t.add(N["joint_state"], t0 + k * TAU)
    t.add_status({"node": "/plant", "published": {N["joint_state"]: 100}, "final": True})
    r = t.report()
    assert r["complete"] is False and r["topics"][N["joint_state"]]["missing"] == 1
    assert any(p.startswith(f"{N['joint_state']}: 1 of 100 published messages not in the bag") for p in r["problems"])


def test_holes_on_one_topic_only_and_a_late_sample_filling_a_hole() -> None:
    t = lockstep_tracker()
    feed(t, range(10), keys=PLANT + ("valve_voltage",))
    feed(t, [0, 1, 2, 5, 7, 8, 9], keys=("diagnostics",))
    assert t.through_ns == 2 * TAU
    t.add(N["diagnostics"], 3 * TAU)                   # out of order: fills part of the hole
    assert t.through_ns == 3 * TAU
    statuses(t, 10)
    r = t.report()
    assert r["topics"][N["diagnostics"]]["missing_ranges"] == [[4 * TAU, 4 * TAU], [6 * TAU, 6 * TAU]]
    assert r["topics"][N["valve_voltage"]]["missing_ranges"] == []
    assert not r["complete"]


def test_a_tail_lost_on_every_topic_is_caught_by_the_published_counts() -> None:
    t = lockstep_tracker()
    feed(t, range(900))
    statuses(t, 1000)                                  # the last 100 never reached the bag
    r = t.report()
    assert not r["complete"]
    for key in PLANT + CONTROLLER:
        entry = r["topics"][N[key]]
        assert entry["missing"] == 100
        assert entry["missing_ranges"] == [[900 * TAU, 999 * TAU]]
        assert entry["exact"] is False                 # placed after the last sample, not seen


def test_resends_are_duplicates_counted_on_both_sides() -> None:
    t = lockstep_tracker()
    feed(t, range(50))
    for _ in range(3):                                 # the plant resends sample 50, the controller answers again
        feed(t, [50], keys=("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage"))
    feed(t, [50], keys=("clock", "diagnostics"))
    feed(t, range(51, 60))
    # sample 50 three times (once + two resends) on the resent topics
    status(t, "/plant", {"joint_state": 62, "chamber_pressure_a": 62, "chamber_pressure_b": 62, "clock": 60})
    status(t, "/controller", {"valve_voltage": 62, "diagnostics": 60})
    r = t.report()
    assert r["complete"] is True, r["problems"]
    assert r["topics"][N["joint_state"]]["duplicates"] == 2
    assert r["topics"][N["clock"]]["duplicates"] == 0
    assert t.through_ns == 59 * TAU
    # one resend lost: the count says so even though every sample is there
    t.add_status({"node": "/controller", "published": {N["valve_voltage"]: 63, N["diagnostics"]: 60},
                  "final": True})
    r = t.report()
    assert not r["complete"]
    assert r["topics"][N["valve_voltage"]]["missing"] == 1


def test_a_restarted_controller_without_identity_adds_its_counts() -> None:
    t = lockstep_tracker()
    feed(t, range(100))
    status(t, "/controller", {k: 40 for k in CONTROLLER}, final=False)
    status(t, "/controller", {k: 60 for k in CONTROLLER}, final=False)  # first instance, later
    status(t, "/controller", {k: 5 for k in CONTROLLER}, final=False)   # counts went down: new instance
    status(t, "/controller", {k: 40 for k in CONTROLLER})               # its final one
    status(t, "/plant", {k: 100 for k in PLANT})
    r = t.report()
    assert r["complete"] is True, r["problems"]
    assert r["topics"][N["valve_voltage"]]["published"] == 100
    assert t.all_final


def test_identities_are_summed_and_not_final_until_every_one_has_stopped() -> None:
    t = lockstep_tracker()
    feed(t, range(10))
    status(t, "/plant", {k: 10 for k in PLANT})
    status(t, "/controller", {k: 4 for k in CONTROLLER}, identity="/controller#a")
    status(t, "/controller", {k: 6 for k in CONTROLLER}, final=False, identity="/controller#b")
    assert not t.all_final
    assert t.report()["topics"][N["diagnostics"]]["published"] == 10
    status(t, "/controller", {k: 6 for k in CONTROLLER}, identity="/controller#b")
    assert t.all_final


def test_without_status_a_run_that_reached_its_planned_end_is_complete_and_one_that_did_not_is_unverified() -> None:
    t = lockstep_tracker(samples=100)
    feed(t, range(100))
    assert t.report()["complete"] is True
    t = lockstep_tracker(samples=100)
    feed(t, range(60))
    r = t.report()
    assert not r["complete"]
    assert any("unverified" in p for p in r["problems"])


def test_stamps_before_the_plant_settings_are_replayed_on_the_grid() -> None:
    t = CompletenessTracker(NAMES)
    feed(t, range(5))
    assert t.through_ns is None
    t.set_plant_settings({"mode": "lockstep", "tau_s": 1e-3})
    assert t.through_ns == 4 * TAU
    assert t.written[N["joint_state"]] == 5
    feed(t, range(5, 8))
    statuses(t, 8)
    assert t.report()["complete"] is True


def test_no_plant_settings_means_the_grid_is_unknown_and_the_bag_unverified() -> None:
    t = CompletenessTracker(NAMES)
    feed(t, range(5))
    statuses(t, 5)
    r = t.report()
    assert not r["complete"]
    assert any("plant settings" in p for p in r["problems"])


def test_off_grid_and_unreadable_stamps_are_problems() -> None:
    t = lockstep_tracker()
    feed(t, range(10))
    t.add(N["joint_state"], 5 * TAU + 3)
    t.add(N["diagnostics"], None)
    statuses(t, 10)
    r = t.report()
    assert not r["complete"]
    assert sum("without a sample stamp" in p for p in r["problems"]) == 2


def test_a_plant_restart_is_counted() -> None:
    t = lockstep_tracker()
    feed(t, range(10))
    feed(t, [0])                                       # resend of 0 at start would not count; this is after 9
    assert t.plant_restarts == 1


def test_status_names_may_be_keys_or_remapped_names_and_unknown_topics_are_ignored() -> None:
    t = lockstep_tracker()
    feed(t, range(3))
    assert t.add_status({"node": "/plant", "final": True, "published": {
        "joint_state": 3, "/ehs_123/ehs/plant/chamber_pressure_a": 3, N["chamber_pressure_b"]: 3,
        "clock": 3, "/somewhere/else": 7, N["valve_voltage"]: "x"}})
    assert t.published() == {N["joint_state"]: 3, N["chamber_pressure_a"]: 3, N["chamber_pressure_b"]: 3,
                             N["clock"]: 3}
    assert not t.add_status_text("not json")
    assert not t.add_status({"node": "/x"})


def test_more_written_than_published_is_a_warning_not_a_hole() -> None:
    t = lockstep_tracker()
    feed(t, range(10))
    feed(t, range(10), keys=("valve_voltage",))        # a second controller on the topic
    statuses(t, 10)
    r = t.report()
    assert r["complete"] is True
    assert any("more messages written" in w for w in r["warnings"])


# ------------------------------------------------------------------ realtime

def realtime_tracker() -> CompletenessTracker:
    t = CompletenessTracker(NAMES)
    t.set_plant_settings({"mode": "realtime", "tau_s": 1e-3})
    return t


def test_realtime_counts_are_exact_and_the_gaps_locate_the_loss() -> None:
    t = realtime_tracker()
    t0 = 1_700_000_000 * 10**9
    jitter = [0, 37_000, -12_000, 150_000]
    stamps = [t0 + k * TAU + jitter[k % 4] for k in range(1000)]
    kept = stamps[:400] + stamps[450:]                 # 50 lost
    for s in kept:
        t.add(N["joint_state"], s)
    for s in stamps:
        t.add(N["valve_voltage"], s)
    t.add_status({"node": "/plant", "published": {N["joint_state"]: 1000}, "final": True})
    t.add_status({"node": "/controller", "published": {N["valve_voltage"]: 1000}, "final": True})
    assert t.through_ns is None                        # no grid in realtime
    r = t.report()
    js = r["topics"][N["joint_state"]]
    assert js["missing"] == 50 and js["exact"] is False
    (lo, hi), = js["missing_ranges"]
    assert lo <= stamps[400] and hi >= stamps[449]
    assert lo > stamps[399] and hi < stamps[450]
    assert r["topics"][N["valve_voltage"]]["missing"] == 0
    assert not r["complete"]
    assert any("approximate" in p for p in r["problems"])


@pytest.mark.parametrize("relative", [False, True])
def test_realtime_diagnostics_losses_are_placed_by_their_stamps(relative: bool) -> None:
    """DiagnosticArray diagnostics carry the answered sample's stamp (placed like the valve
    commands); the former Float64MultiArray ones only t_s from the first step (shifted by the
    first command's stamp)."""
    t = realtime_tracker()
    t.relative_diagnostics = relative
    t0 = 1_700_000_000 * 10**9
    stamps = [t0 + k * TAU for k in range(600)]
    for s in stamps:
        t.add(N["valve_voltage"], s)
    for s in stamps[:300] + stamps[320:]:              # 20 lost
        t.add(N["diagnostics"], s - t0 if relative else s)
    t.add_status({"node": "/controller", "published": {N["valve_voltage"]: 600, N["diagnostics"]: 600},
                  "final": True})
    diag = t.report()["topics"][N["diagnostics"]]
    assert diag["missing"] == 20
    (lo, hi), = diag["missing_ranges"]
    assert stamps[299] < lo <= stamps[300] and stamps[319] <= hi < stamps[320]


def test_realtime_plant_deadline_misses_are_not_losses() -> None:
    t = realtime_tracker()
    stamps = [k * TAU for k in range(100) if k not in (30, 31, 32)]
    for s in stamps:
        t.add(N["joint_state"], s)
    t.add_status({"node": "/plant", "published": {N["joint_state"]: len(stamps)}, "final": True})
    r = t.report()
    entry = r["topics"][N["joint_state"]]
    assert entry["missing"] == 0 and entry["missing_ranges"] == [] and entry["gaps"] == 1
    # other per-step topics were recorded but never published nor counted: unverified
    assert not r["complete"]


def test_realtime_without_status_is_unverified() -> None:
    t = realtime_tracker()
    for k in range(10):
        t.add(N["joint_state"], k * TAU)
    r = t.report()
    assert not r["complete"]
    assert any(N["joint_state"] in p and "unverified" in p for p in r["problems"])


# ------------------------------------------------------------------ diagnostics stamp

def _diagnostics_cdr(t_s: float, labels: str = "t_s,e_m,u_V", little: bool = True) -> bytes:
    import numpy as np

    Msg = TS.types["std_msgs/msg/Float64MultiArray"]
    Dim = TS.types["std_msgs/msg/MultiArrayDimension"]
    Layout = TS.types["std_msgs/msg/MultiArrayLayout"]
    names = labels.split(",")
    values = np.arange(len(names), dtype=float) + 100.0
    if "t_s" in names:
        values[names.index("t_s")] = t_s
    msg = Msg(layout=Layout(dim=[Dim(label=labels, size=len(names), stride=len(names))], data_offset=0),
              data=values)
    return bytes(TS.serialize_cdr(msg, "std_msgs/msg/Float64MultiArray", little_endian=little))


@pytest.mark.parametrize("labels", ["t_s,e_m,u_V", "e_m,t_s", "abc,e_m,u_V,y,t_s",
                                    "t_s,e_m,e_dot_m_per_s,e_ddot_m_per_s2,u_V,y_d_m,compute_s,period_s,latency_s"])
def test_diagnostics_stamp_is_read_from_the_labelled_field(labels: str) -> None:
    assert diagnostics_stamp_ns(_diagnostics_cdr(12.345, labels)) == 12_345_000_000
    assert diagnostics_stamp_ns(_diagnostics_cdr(0.0, labels)) == 0
    k = 987_654
    assert diagnostics_stamp_ns(_diagnostics_cdr(float(k * TAU) * 1e-9, labels)) == k * TAU


def test_diagnostics_without_t_s_or_truncated_gives_none() -> None:
    assert diagnostics_stamp_ns(_diagnostics_cdr(1.0, "a,t_x")) is None
    assert diagnostics_stamp_ns(_diagnostics_cdr(2.5, little=False)) == 2_500_000_000
    data = _diagnostics_cdr(1.0)
    assert diagnostics_stamp_ns(data[:20]) is None
    assert diagnostics_stamp_ns(b"") is None
    assert diagnostics_stamp_ns(b"\x01\x02" + data[2:]) is None
    assert diagnostics_stamp_ns(_diagnostics_cdr(math.nan)) is None


def test_a_deficit_on_a_status_topic_is_a_warning_only() -> None:
    t = lockstep_tracker()
    feed(t, range(5))
    for _ in range(2):
        t.add(N["plant_settings"])
    status(t, "/plant", {**{k: 5 for k in PLANT}, "plant_settings": 3})
    status(t, "/controller", {k: 5 for k in CONTROLLER})
    r = t.report()
    assert r["complete"] is True
    assert r["topics"][N["plant_settings"]] == {"published": 3, "written": 2}
    assert any(N["plant_settings"] in w for w in r["warnings"])


def test_realtime_without_clock_does_not_need_one() -> None:
    t = realtime_tracker()
    for k in range(10):
        for key in ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage", "diagnostics"):
            t.add(N[key], k * TAU)
    status(t, "/plant", {k: 10 for k in ("joint_state", "chamber_pressure_a", "chamber_pressure_b")})
    status(t, "/controller", {k: 10 for k in CONTROLLER})
    r = t.report()
    assert r["complete"] is True, r["problems"]
    assert r["topics"][N["clock"]] == {"published": None, "written": 0}


def test_the_watermark_is_the_minimum_over_topics_whatever_the_order():
    """add() keeps the watermark incrementally (it recomputes only when the last topic at the
    floor moves): against the plain definition, for stamps in a random order with holes,
    duplicates and off-grid stamps, and a 'True' exactly when the watermark advanced."""
    import random

    rng = random.Random(3)
    per_step = PLANT + CONTROLLER
    for trial in range(30):
        tracker = lockstep_tracker()
        written: dict[str, set[int]] = {key: set() for key in per_step}
        events = [(key, k) for key in per_step for k in range(40) if rng.random() > 0.05]
        events += [(rng.choice(per_step), rng.randrange(40)) for _ in range(10)]     # duplicates
        rng.shuffle(events)
        before = tracker.through_ns
        for key, k in events:
            stamp = k * TAU + (1 if rng.random() < 0.02 else 0)                        # a few off-grid
            advanced = tracker.add(N[key], stamp)
            if stamp % TAU == 0:
                written[key].add(k)

            def contiguous(ks: set[int]) -> int:
                n = 0
                while n in ks:
                    n += 1
                return n

            floor = min(contiguous(ks) for ks in written.values())
            expected = None if floor == 0 else (floor - 1) * TAU
            assert tracker.through_ns == expected, (trial, key, k)
            assert advanced == (expected != before), (trial, key, k)
            before = expected


@pytest.mark.parametrize("seed", range(6))
def test_stamps_added_in_runs_are_accounted_as_one_at_a_time(seed: int, fast: list[int]) -> None:
    """add_stamps (the composed recorder: one call per topic and batch) gives the accounting
    of add for each stamp: the same report, watermark after each run, and True exactly when
    the watermark advanced; with holes, resends, a restart, off-grid and unreadable stamps,
    and stamps before the plant settings."""
    import random

    rng = random.Random(seed)
    streams = {key: [] for key in PLANT + CONTROLLER}
    k = {key: 0 for key in streams}
    for _ in range(3000):
        key = rng.choice(list(streams))
        roll = rng.random()
        if roll < 0.9:
            stamp = k[key] * TAU
            k[key] += 1
        elif roll < 0.94:
            stamp = max(0, k[key] - rng.randrange(1, 4)) * TAU          # a resend / duplicate
        elif roll < 0.96 and seed % 3 == 0:
            k[key] += rng.randrange(1, 5)                                # a hole (for good)
            stamp = k[key] * TAU
        elif roll < 0.97:
            stamp = k[key] * TAU + 17                                    # off the grid
        elif roll < 0.98:
            stamp = None                                                 # unreadable
        elif roll < 0.9805 and key == "joint_state":
            stamp = 0                                                    # a plant restart
        else:
            stamp = (k[key] + 3) * TAU                                   # ahead, filled later
        streams[key].append(stamp)
    settings_after = rng.randrange(0, 40)
    one, runs = CompletenessTracker(NAMES), CompletenessTracker(NAMES)
    position = {key: 0 for key in streams}
    step = 0
    while any(position[key] < len(streams[key]) for key in streams):
        if step == settings_after:
            for tracker in (one, runs):
                tracker.set_plant_settings({"mode": "lockstep", "tau_s": TAU * 1e-9, "samples": 900})
        step += 1
        key = rng.choice(list(streams))
        n = rng.choice((1, 2, 5, 30))
        chunk = streams[key][position[key]:position[key] + n]
        position[key] += len(chunk)
        before = one.through_ns
        advanced = [one.add(N[key], stamp) for stamp in chunk]
        assert runs.add_stamps(N[key], chunk) == any(advanced) == (one.through_ns != before and bool(chunk))
        assert runs.through_ns == one.through_ns
    assert runs.add_stamps(N["joint_state"], []) is False
    statuses(one, 900)
    statuses(runs, 900)
    assert runs.report() == one.report()
    assert runs.written == one.written
    assert fast[0] > 50 or seed % 3 == 0          # the one-comparison path was taken


@pytest.fixture
def fast(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the stamps add_stamps accounted without _account (its one-comparison path)."""
    from ehs_ros.loop import completeness

    taken = [0]
    original = completeness.CompletenessTracker.add_stamps
    account = completeness.CompletenessTracker._account

    def add_stamps(self, name, stamps):
        calls = [0]

        def counting(s, stamp):
            calls[0] += 1
            account(self, s, stamp)

        self._account = counting
        try:
            return original(self, name, stamps)
        finally:
            del self._account
            if name in self._series and calls[0] == 0:
                taken[0] += len(stamps)

    monkeypatch.setattr(completeness.CompletenessTracker, "add_stamps", add_stamps)
    return taken


def test_the_realtime_plants_missed_ticks_are_in_the_record_beside_a_complete_bag() -> None:
    """The plant's own missed ticks (its status's realtime.missed_ticks) go into the record, and
    a plant restarted under the same name adds its own; they never make the bag incomplete."""
    t = realtime_tracker()
    stamps = [k * TAU for k in range(100) if k not in (30, 31, 32)]
    for key in PLANT[:3] + CONTROLLER:
        for s in stamps:
            t.add(N[key], s)
    missed = {"due": 100, "taken": 97, "missed": 3, "share": 0.03, "longest_gap_s": 0.004, "period_s": 0.001}
    status(t, "/plant", {k: len(stamps) for k in PLANT[:3]}, realtime={"missed_ticks": missed})
    status(t, "/controller", {k: len(stamps) for k in CONTROLLER})
    r = t.report()
    assert r["complete"] and r["missed_ticks"] == missed
    status(t, "/plant", {k: 10 for k in PLANT[:3]}, realtime={"missed_ticks": {**missed, "due": 10, "taken": 9,
                                                                                  "missed": 1, "longest_gap_s": 0.002}})
    both = t.report()["missed_ticks"]
    assert (both["due"], both["missed"], both["longest_gap_s"]) == (110, 4, 0.004)
    assert lockstep_tracker().report()["missed_ticks"] is None


def test_realtime_controller_killed_before_its_final_status_is_incomplete_and_named() -> None:
    """The controller's last periodic status counted 600 of its 1000 answers, then it was
    killed: no final status. The bag is not called complete, and the record names the cause
    instead of blaming another publisher for the 400 written after that status (issue 18)."""
    t = realtime_tracker()
    for k in range(1000):
        for key in ("joint_state", "chamber_pressure_a", "chamber_pressure_b", "valve_voltage", "diagnostics"):
            t.add(N[key], k * TAU)
    status(t, "/plant", {k: 1000 for k in ("joint_state", "chamber_pressure_a", "chamber_pressure_b")})
    status(t, "/controller", {k: 600 for k in CONTROLLER}, final=False)
    r = t.report()
    assert r["complete"] is False
    assert any(p.startswith("the controller's final status never arrived: it died or was killed")
               for p in r["problems"]), r["problems"]
    assert not any("another publisher" in w for w in r["warnings"]), r["warnings"]
    status(t, "/controller", {k: 1000 for k in CONTROLLER})     # had it arrived: complete
    assert t.report()["complete"] is True


def test_two_plants_on_one_loop_s_topics_are_never_complete_whatever_the_counts() -> None:
    """Two plants colliding on one domain (issue 18, case 2): two instances whose statuses
    sum to what the bag holds (duplicated stamps pass as resends) would look complete; more
    than one publisher at once on a per-step topic says otherwise."""
    t = lockstep_tracker(samples=100)
    feed(t, range(100))
    feed(t, range(100), keys=PLANT)                      # the second plant's samples
    status(t, "/plant", {k: 100 for k in PLANT}, identity="/plant#a")
    status(t, "/plant", {k: 100 for k in PLANT}, identity="/plant#b")
    status(t, "/controller", {k: 100 for k in CONTROLLER})
    assert t.report()["complete"] is True                # what the counts alone say
    assert t.note_publishers(N["joint_state"], ["/plant", "/plant"]) is True
    assert t.note_publishers(N["joint_state"], ["/plant", "/plant"]) is False      # reported once
    assert t.note_publishers(N["clock"], ["/plant", "/other/plant"]) is False      # /clock: its own warning
    assert t.note_publishers(N["valve_voltage"], ["/controller"]) is False         # one: nothing to say
    r = t.report()
    assert r["complete"] is False
    assert r["mixed_publishers"] == {N["joint_state"]: ["/plant", "/plant"]}
    assert f"{N['joint_state']}: 2 publishers at once (/plant, /plant): the bag mixes their messages" in \
        " ".join(r["problems"])
