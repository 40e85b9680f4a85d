"""ehs_ros.replay.player without DDS: a fake clock that jumps to each deadline, a list of
messages as the bag. Publish times are compared exactly (integers of the fake clock)."""

from __future__ import annotations

import threading
import time

import pytest

from ehs_ros.bag.reader import BagReadError, RawMessage
from ehs_ros.config import ConfigError
from ehs_ros.replay import Player, PlayOptions, select_topics

MS = 1_000_000
T0 = 1_700_000_000_000_000_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 10**12

    def now_ns(self) -> int:
        return self.t

    def advance(self, ns: int) -> None:
        self.t += ns

    def wait_until(self, deadline, wake) -> None:
        if wake.is_set():
            return
        if deadline is None:
            wake.wait(0.02)      # paused: a real wait for a command from another thread
            return
        self.t = max(self.t, deadline)


class ListBag:
    """A bag in memory: /a every ms (k = 0..n-1), /b every 10 ms."""

    def __init__(self, n: int = 100, fail_after: int | None = None) -> None:
        self.messages_list = []
        for k in range(n):
            self.messages_list.append(RawMessage("/a", b"a%d" % k, T0 + k * MS))
            if k % 10 == 0:
                self.messages_list.append(RawMessage("/b", b"b%d" % k, T0 + k * MS + 1))
        self.topics = {"/a": None, "/b": None}
        self.start_time_ns = T0
        self.end_time_ns = self.messages_list[-1].log_time_ns
        self.message_count = len(self.messages_list)
        self.fail_after = fail_after
        self.reads = 0

    def messages(self, topics, start_ns, end_ns):
        self.reads += 1
        for i, m in enumerate(self.messages_list):
            if self.fail_after is not None and i == self.fail_after:
                raise BagReadError("/bags/x/x_0.mcap", "corrupt: chunk checksum mismatch")
            if m.topic in topics and start_ns <= m.log_time_ns < end_ns:
                yield m


class Recorder:
    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.got: list[tuple[int, RawMessage]] = []
        self.hook = None

    def __call__(self, message: RawMessage) -> None:
        self.got.append((self.clock.t, message))
        if self.hook is not None:
            self.hook(len(self.got), message)

    @property
    def names(self) -> list[bytes]:
        return [m.data for _, m in self.got]

    def offsets(self) -> list[int]:
        first = self.got[0][0]
        return [t - first for t, _ in self.got]


def play(bag, **options):
    clock = FakeClock()
    rec = Recorder(clock)
    player = Player(bag, rec, PlayOptions(**options), clock=clock)
    return player, rec, clock


def test_real_time_schedule_is_the_recorded_one() -> None:
    bag = ListBag()
    player, rec, clock = play(bag)
    start = clock.t
    status = player.run()
    assert rec.names == [m.data for m in bag.messages_list]
    assert [t - start for t, _ in rec.got] == [m.log_time_ns - T0 for m in bag.messages_list]
    assert status.finished and status.published == len(bag.messages_list)


@pytest.mark.parametrize("rate", [2.0, 0.5, 3.0])
def test_rate_scales_the_schedule(rate: float) -> None:
    bag = ListBag()
    player, rec, clock = play(bag, rate=rate)
    start = clock.t
    player.run()
    assert [t - start for t, _ in rec.got] == [int((m.log_time_ns - T0) / rate) for m in bag.messages_list]


def test_rate_zero_is_as_fast_as_possible() -> None:
    bag = ListBag(5000)
    player, rec, clock = play(bag, rate=0.0)
    start = clock.t
    player.run()
    assert len(rec.got) == len(bag.messages_list)
    assert {t for t, _ in rec.got} == {start}     # never waited


def test_start_offset_duration_and_delay() -> None:
    bag = ListBag()
    player, rec, clock = play(bag, start_offset_s=0.0205, duration_s=0.030, delay_s=2.0)
    start = clock.t
    player.run()
    want = [m for m in bag.messages_list if T0 + 20_500_000 <= m.log_time_ns < T0 + 50_500_000]
    assert rec.names == [m.data for m in want]
    # the range starts at the offset, not at its first message; after the 2 s delay
    assert [t - start for t, _ in rec.got] == [2 * 10**9 + m.log_time_ns - (T0 + 20_500_000) for m in want]


def test_topic_selection_like_ros2_bag_play() -> None:
    names = ["/a", "/b", "/ehs/plant/joint_state", "/ehs/controller/diagnostics"]
    assert select_topics(names, PlayOptions())[0] == names
    assert select_topics(names, PlayOptions(topics=("/b", "/nope"))) == (["/b"], ["/nope"])
    assert select_topics(names, PlayOptions(exclude_topics=("/a",)))[0] == names[1:]
    assert select_topics(names, PlayOptions(topics_regex="/ehs/.*"))[0] == names[2:]
    assert select_topics(names, PlayOptions(topics=("/a",), topics_regex="/ehs/plant/.*",
                                            exclude_regex=".*joint.*"))[0] == ["/a"]
    bag = ListBag()
    player, rec, _ = play(bag, topics=("/b",))
    player.run()
    assert rec.names == [m.data for m in bag.messages_list if m.topic == "/b"]


def test_loop_repeats_with_the_same_schedule() -> None:
    bag = ListBag(20)
    player, rec, clock = play(bag, loop=True)
    per_loop = len(bag.messages_list)
    rec.hook = lambda n, m: player.stop() if n == 2 * per_loop + 5 else None
    start = clock.t
    status = player.run()
    assert rec.names == ([m.data for m in bag.messages_list] * 3)[: 2 * per_loop + 5]
    assert status.loops == 2 and not status.finished
    one = [t - start for t, _ in rec.got[:per_loop]]
    second = [t - rec.got[per_loop][0] for t, _ in rec.got[per_loop: 2 * per_loop]]
    assert second == one


def test_clock_follows_the_bag_and_freezes_while_paused() -> None:
    bag = ListBag(100)
    clock = FakeClock()
    ticks: list[tuple[int, int]] = []
    rec = Recorder(clock)
    player = Player(bag, rec, PlayOptions(clock_hz=100.0), clock=clock,
                    publish_clock=lambda t: ticks.append((clock.t, t)))
    start = clock.t
    player.run()
    assert len(ticks) >= 9
    assert [w - start for w, _ in ticks[:10]] == [k * 10 * MS for k in range(10)]
    assert [b - T0 for _, b in ticks[:10]] == [k * 10 * MS for k in range(10)]
    assert all(b2 >= b1 for (_, b1), (_, b2) in zip(ticks, ticks[1:]))

    paused_ticks: list[int] = []
    player = Player(bag, rec, PlayOptions(clock_hz=50.0, start_paused=True), clock=clock,
                    publish_clock=paused_ticks.append)
    thread = threading.Thread(target=player.run)
    thread.start()
    deadline = time.monotonic() + 10
    while len(paused_ticks) < 5 and time.monotonic() < deadline:
        clock.advance(20 * MS)
        time.sleep(0.01)
    player.stop()
    thread.join(10)
    assert len(paused_ticks) >= 5 and set(paused_ticks) == {T0}


def test_pause_and_resume_shift_the_rest_without_catching_up() -> None:
    bag = ListBag(100)
    player, rec, clock = play(bag)

    def hook(n, message):
        if n == 51:
            assert player.pause()
            assert not player.pause()

            def later():
                time.sleep(0.1)
                clock.advance(10**9)
                assert player.resume()
            threading.Thread(target=later).start()

    rec.hook = hook
    player.run()
    offsets = rec.offsets()
    natural = [m.log_time_ns - T0 for m in bag.messages_list]
    assert rec.names == [m.data for m in bag.messages_list]
    assert offsets[:51] == natural[:51]
    assert offsets[51:] == [x + 10**9 for x in natural[51:]]


def test_play_next_while_paused_then_seek_and_resume() -> None:
    bag = ListBag(100)
    player, rec, clock = play(bag, start_paused=True)
    assert not player.play_next(timeout_s=0.1)   # not running yet
    thread = threading.Thread(target=player.run)
    thread.start()
    deadline = time.monotonic() + 10
    while not player.started and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        assert player.play_next() and player.play_next() and player.play_next()
        assert rec.names == [b"a0", b"b0", b"a1"]
        assert player.seek(T0 + 50 * MS) == T0 + 50 * MS
        assert player.play_next()
        assert rec.names[-1] == b"a50"
        assert player.status().bag_time_ns == T0 + 50 * MS
        assert player.seek(T0 - 10**9) == T0                       # clamped to the range
        assert player.seek(T0 + 10**12) == bag.end_time_ns          # clamped to the end
        player.seek(T0 + 90 * MS)
        before = len(rec.got)
        player.resume()
        assert not player.play_next(timeout_s=0.1)                   # not paused
        thread.join(10)
        assert rec.names[before:] == [m.data for m in bag.messages_list if m.log_time_ns >= T0 + 90 * MS]
    finally:
        player.stop()
        thread.join(10)
    assert not thread.is_alive()
    assert not player.play_next(timeout_s=0.1)                       # finished


def test_seek_while_playing_restarts_the_schedule_at_the_target() -> None:
    bag = ListBag(100)
    player, rec, clock = play(bag)
    rec.hook = lambda n, m: player.seek(T0 + 80 * MS) if m.data == b"a10" else None
    player.run()
    names = rec.names
    i = names.index(b"a10")
    assert names[i + 1] == b"a80"
    assert rec.got[i + 1][0] == rec.got[i][0]        # at once: the target's time is now
    assert names[i + 1:] == [m.data for m in bag.messages_list if m.log_time_ns >= T0 + 80 * MS]


def test_set_rate_mid_play_re_anchors() -> None:
    bag = ListBag(100)
    player, rec, clock = play(bag)
    rec.hook = lambda n, m: player.set_rate(4.0) if m.data == b"a40" else None
    player.run()
    times = {m.data: t for t, m in rec.got}
    assert times[b"a41"] - times[b"a40"] == MS // 4
    assert times[b"a80"] - times[b"a40"] == 40 * MS // 4


def test_bad_options_and_a_bag_error_surface_clearly() -> None:
    for bad in ({"rate": -1.0}, {"rate": float("nan")}, {"start_offset_s": -0.1}, {"clock_hz": -5.0},
                {"loop": "yes"}, {"topics_regex": "("}, {"duration_s": True}):
        with pytest.raises(ConfigError):
            PlayOptions(**bad)
    with pytest.raises(ConfigError, match="start_offset_s"):
        play(ListBag(100), start_offset_s=5.0)
    player, rec, _ = play(ListBag(1000, fail_after=600))
    with pytest.raises(BagReadError, match="corrupt"):
        player.run()
    assert len(rec.got) == 600


# ---------------------------------------------------------------- QoS and the CLI (no DDS)
def test_replay_qos_adapts_the_offers_and_overrides_in_rosbag2_format(tmp_path) -> None:
    from ehs_ros.bag.qos import QosDuration, QosProfileRecord
    from ehs_ros.replay.qos import apply_override, load_qos_overrides, replay_qos

    latched = QosProfileRecord(history="keep_last", depth=1, reliability="reliable", durability="transient_local")
    fast = QosProfileRecord(history="keep_last", depth=50, reliability="best_effort", durability="volatile")
    assert replay_qos([latched]) == latched
    mixed = replay_qos([latched, fast])
    assert (mixed.reliability, mixed.durability, mixed.depth) == ("best_effort", "volatile", 50)
    assert replay_qos([]).reliability == "reliable" and replay_qos([]).depth == 10
    path = tmp_path / "qos.yaml"
    path.write_text("/a:\n  reliability: best_effort\n  depth: 3\n  deadline: {sec: 1, nsec: 5}\n"
                    "/b:\n  durability: 1\n")
    overrides = load_qos_overrides(path)
    assert overrides == {"/a": {"reliability": "best_effort", "depth": 3, "deadline": QosDuration(1, 5)},
                         "/b": {"durability": "transient_local"}}
    assert apply_override(latched, overrides["/a"]).deadline == QosDuration(1, 5)
    for text, word in (("/a:\n  reliability: sometimes\n", "reliability"), ("/a:\n  colour: red\n", "colour"),
                       ("/a:\n  depth: -1\n", "depth"), ("a:\n  depth: 1\n", "absolute"),
                       ("[1, 2]\n", "must map"), ("/a: [\n", "YAML")):
        path.write_text(text)
        with pytest.raises(ConfigError, match=word):
            load_qos_overrides(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_qos_overrides(tmp_path / "missing.yaml")


def test_cli_options_map_to_the_node_parameters(tmp_path, capsys) -> None:
    import sys as _sys

    _sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from _bags import schedule, write_rosbags

    from ehs_ros.cli import build_parser, main
    from ehs_ros.commands.replay import ros_arguments

    args = build_parser().parse_args(["replay", "bags/x", "-r", "2", "-l", "--start-offset", "1.5",
                                      "--playback-duration", "3", "-d", "0.5", "--topics", "/a", "/b",
                                      "-x", "/c.*", "-e", "[a-z]+", "--clock", "-p", "-m", "/a:=/z",
                                      "--best-effort", "--strict", "--node-name", "rosbag2_player"])
    ros = ros_arguments(args)
    params = dict(ros[i + 1].split(":=", 1) for i in range(len(ros)) if ros[i] == "-p")
    assert params == {"bag": "'bags/x'", "rate": "2.0", "loop": "true", "start_offset_s": "1.5",
                      "duration_s": "3.0", "delay_s": "0.5", "clock": "40.0", "start_paused": "true",
                      "best_effort": "true", "strict": "true", "quiet": "false", "topics": "['/a', '/b']",
                      "topics_regex": "'[a-z]+'", "exclude_regex": "'/c.*'"}
    remaps = [ros[i + 1] for i in range(len(ros)) if ros[i] == "-r"]
    assert remaps == ["/a:=/z", "__node:=rosbag2_player"]

    bag = write_rosbags(tmp_path / "bag", schedule(20), storage="sqlite3")
    assert main(["replay", str(bag), "--info"]) == 0
    out = capsys.readouterr().out
    assert "sqlite3" in out and "/ehs/plant/joint_state  sensor_msgs/msg/JointState  20 msgs" in out
    assert "best_effort/volatile/depth 10" in out
    assert main(["replay", str(tmp_path / "nope"), "--info"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_info_shows_the_recorded_qos_and_says_when_history_and_depth_were_not_announced(tmp_path, capsys) -> None:
    """A bag recorded over DDS discovery (the sample bags, like ros2 bag record's) holds
    history unknown, depth 0: --info says they were not announced, never "depth 0"; a bag
    whose writer knew its publishers' profiles (keep_last 1 / 10) shows them; every topic
    shows the profile the replay publishes with."""
    import sys as _sys

    _sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from _bags import JS_TOPIC, STRING_TOPIC, schedule, write_rosbags

    from ehs_ros.bag.qos import QosDuration, QosProfileRecord
    from ehs_ros.cli import main
    from ehs_ros.replay.qos import describe_offered

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    assert main(["replay", str(root / "bags" / "samples" / "optimal_reaching-s2"), "--info"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert not [line for line in lines if "depth 0" in line and not line.startswith("note:")]
    clock = lines[lines.index("  /clock  rosgraph_msgs/msg/Clock  3001 msgs") + 1]
    assert clock.strip() == ("offered QoS: [reliable, volatile, history and depth not announced]; "
                             "replayed as reliable/volatile/depth 10"), clock
    assert any(line.startswith("note:") and "do not travel over DDS discovery" in line for line in lines)

    bag = write_rosbags(tmp_path / "bag", schedule(20))
    assert main(["replay", str(bag), "--info"]) == 0
    out = capsys.readouterr().out
    assert f"  {JS_TOPIC}  sensor_msgs/msg/JointState  20 msgs" in out
    assert "offered QoS: [best_effort, volatile, keep_last 10]; replayed as best_effort/volatile/depth 10" in out
    assert "[reliable, transient_local, keep_last 1]; replayed as reliable/transient_local/depth 1" in out, (
        STRING_TOPIC, out)
    assert "not announced" not in out and "note:" not in out
    assert describe_offered(QosProfileRecord(history="keep_all", deadline=QosDuration(0, 100_000_000),
                                             liveliness="manual_by_topic")) == \
        "reliable, volatile, keep_all, deadline 0.1 s, liveliness manual_by_topic"
