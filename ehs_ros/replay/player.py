"""The bag player without ROS: schedule, rate, loop, range, pause/resume/step/seek, /clock.

:class:`Player` reads raw messages from a :class:`ehs_ros.bag.reader.BagReader` (anything
with ``messages(topics, start_ns, end_ns)``, ``start_time_ns``, ``end_time_ns`` and
``topics``) on a read-ahead thread and hands each one to ``publish(message)`` at

    wall_anchor + (log_time - bag_anchor) / rate          (monotonic ns)

re-anchored whenever playback (re)starts, resumes, changes rate, seeks or loops, so a pause
or a rate change never makes the player catch up. ``rate == 0`` publishes as fast as
possible. ``publish_clock(bag_time_ns)`` is called every ``1/clock_hz`` s of wall time with
the bag time now (frozen while paused; the last published message's time at rate 0), the
way ``ros2 bag play --clock`` drives ``use_sim_time`` nodes.

Commands (:meth:`pause`, :meth:`resume`, :meth:`toggle_paused`, :meth:`play_next`,
:meth:`seek`, :meth:`set_rate`, :meth:`stop`) may come from any thread; :meth:`run` plays
in the calling thread until the range ends (or forever with ``loop``) or :meth:`stop`.
Time comes from a clock object (``now_ns()``, ``wait_until(deadline_ns | None, wake)``), so
the tests drive the player with a fake clock and no DDS.
"""

from __future__ import annotations

import math
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Callable, Iterable, Sequence

from ..config import ConfigError

NS_PER_S = 1_000_000_000
DEFAULT_CLOCK_SPIN_NS = 200_000     # busy-wait the last 0.2 ms before a deadline
READ_AHEAD_BATCH = 256              # messages per batch handed from the reader thread
READ_AHEAD_BATCHES = 8              # batches queued ahead (~2000 messages)
STEP_TIMEOUT_S = 10.0


# ------------------------------------------------------------------ options
@dataclass(frozen=True)
class PlayOptions:
    """What to play and how; names as ``ros2 bag play``'s options (docs/replay_compare.md)."""

    rate: float = 1.0                    # factor; 0 = as fast as possible
    loop: bool = False
    start_offset_s: float = 0.0          # from the bag's first message
    duration_s: float = 0.0              # of bag time from the start offset; 0 = to the end
    delay_s: float = 0.0                 # wall time to wait before playing
    topics: tuple[str, ...] = ()         # only these (empty: all)
    topics_regex: str = ""               # ... or these (a Python regex, full match)
    exclude_topics: tuple[str, ...] = ()
    exclude_regex: str = ""
    clock_hz: float = 0.0                # publish /clock at this rate; 0 = off
    start_paused: bool = False

    def __post_init__(self) -> None:
        _non_negative("rate", self.rate, "a factor; 0 = as fast as possible")
        _non_negative("start_offset_s", self.start_offset_s, "s")
        _non_negative("duration_s", self.duration_s, "s; 0 = to the end of the bag")
        _non_negative("delay_s", self.delay_s, "s")
        _non_negative("clock", self.clock_hz, "Hz; 0 = no /clock")
        for name in ("loop", "start_paused"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"parameter {name}={getattr(self, name)!r}: must be true or false")
        for name in ("topics", "exclude_topics"):
            for topic in getattr(self, name):
                if not isinstance(topic, str) or not topic:
                    raise ConfigError(f"parameter {name}: {topic!r} is invalid; allowed: topic names")
        for name in ("topics_regex", "exclude_regex"):
            try:
                re.compile(getattr(self, name))
            except re.error as exc:
                raise ConfigError(f"parameter {name}={getattr(self, name)!r}: not a regex ({exc})") from None


def _non_negative(name: str, value: Any, unit: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value < 0:
        raise ConfigError(f"parameter {name}={value!r}: must be a finite number >= 0 [{unit}]")


def select_topics(bag_topics: Iterable[str], options: PlayOptions) -> tuple[list[str], list[str]]:
    """(topics to play in bag order, requested topics the bag does not have).

    Like ``ros2 bag play``: ``topics`` and ``topics_regex`` select (none given: all), then
    ``exclude_topics`` and ``exclude_regex`` remove."""
    names = list(bag_topics)
    include = set(options.topics)
    include_re = re.compile(options.topics_regex) if options.topics_regex else None
    exclude = set(options.exclude_topics)
    exclude_re = re.compile(options.exclude_regex) if options.exclude_regex else None
    chosen = []
    for name in names:
        if (include or include_re) and name not in include and not (
                include_re and include_re.fullmatch(name)):
            continue
        if name in exclude or (exclude_re and exclude_re.fullmatch(name)):
            continue
        chosen.append(name)
    missing = sorted(include - set(names))
    return chosen, missing


# ------------------------------------------------------------------ clocks
class MonotonicClock:
    """CLOCK_MONOTONIC; waits sleep until shortly before the deadline, then spin."""

    def __init__(self, spin_ns: int = DEFAULT_CLOCK_SPIN_NS) -> None:
        self.spin_ns = spin_ns
        try:
            from ..nodes._realtime import reduce_timer_slack

            self._slack = reduce_timer_slack
        except ImportError:  # pragma: no cover
            self._slack = lambda: False
        self._slack_done: set[int] = set()

    now_ns = staticmethod(time.monotonic_ns)

    def wait_until(self, deadline_ns: int | None, wake: threading.Event) -> None:
        """Return at ``deadline_ns`` or as soon as ``wake`` is set (None: wait for wake)."""
        ident = threading.get_ident()
        if ident not in self._slack_done:
            self._slack()
            self._slack_done.add(ident)
        if deadline_ns is None:
            wake.wait(0.1)
            return
        now = time.monotonic_ns
        remaining = deadline_ns - now()
        if remaining > self.spin_ns and wake.wait((remaining - self.spin_ns) * 1e-9):
            return
        while now() < deadline_ns:
            if wake.is_set():
                return


# ------------------------------------------------------------------ status
@dataclass(frozen=True)
class PlayStatus:
    """A snapshot for progress displays."""

    bag_time_ns: int
    range_start_ns: int
    range_end_ns: int
    published: int
    rate: float
    paused: bool
    loops: int
    finished: bool

    @property
    def elapsed_s(self) -> float:
        return (self.bag_time_ns - self.range_start_ns) / NS_PER_S

    @property
    def length_s(self) -> float:
        return (self.range_end_ns - self.range_start_ns) / NS_PER_S


_END = object()


class _ReadAhead(threading.Thread):
    """Reads messages of one range into a bounded queue of batches (one per seek/loop)."""

    def __init__(self, source: Any, topics: Sequence[str], start_ns: int, end_ns: int) -> None:
        super().__init__(name="ehs-replay-read", daemon=True)
        self.queue: queue.Queue = queue.Queue(maxsize=READ_AHEAD_BATCHES)
        self._source = source
        self._topics = list(topics)
        self._range = (start_ns, end_ns)
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run(self) -> None:
        batch: list = []
        try:
            for message in self._source.messages(self._topics, *self._range):
                batch.append(message)
                if len(batch) >= READ_AHEAD_BATCH:
                    if not self._put(batch):
                        return
                    batch = []
            if batch and not self._put(batch):
                return
            self._put(_END)
        except BaseException as exc:  # noqa: BLE001 - handed to the player thread, raised there
            if batch and not self._put(batch):   # what was read before the error still plays
                return
            self._put(exc)


# ------------------------------------------------------------------ player
@dataclass
class _Step:
    done: threading.Event = field(default_factory=threading.Event)
    published: bool = False


class Player:
    """Plays one bag's messages (see the module docstring)."""

    def __init__(self, source: Any, publish: Callable[[Any], None], options: PlayOptions, *,
                 topics: Sequence[str] | None = None,
                 publish_clock: Callable[[int], None] | None = None,
                 on_status: Callable[[PlayStatus], None] | None = None,
                 status_period_s: float = 0.5, clock: Any = None) -> None:
        self.options = options
        self._source = source
        self._publish = publish
        self._publish_clock = publish_clock if options.clock_hz > 0 else None
        self._on_status = on_status
        self._status_period_ns = int(status_period_s * NS_PER_S)
        self._clock = clock or MonotonicClock()
        self.topics = list(topics) if topics is not None else select_topics(source.topics, options)[0]
        bag_start, bag_end = source.start_time_ns, source.end_time_ns
        if source.message_count == 0 or bag_end < bag_start:
            bag_start = bag_end = 0
        length_ns = bag_end - bag_start
        offset_ns = round(options.start_offset_s * NS_PER_S)
        if offset_ns > length_ns:
            raise ConfigError(f"parameter start_offset_s={options.start_offset_s!r}: beyond the bag's "
                              f"length {length_ns / NS_PER_S:.3f} s; allowed: 0..{length_ns / NS_PER_S:.3f}")
        self.range_start_ns = bag_start + offset_ns
        self.range_end_ns = bag_end + 1   # exclusive
        if options.duration_s > 0:
            self.range_end_ns = min(self.range_end_ns,
                                    self.range_start_ns + round(options.duration_s * NS_PER_S))
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopped = False
        self._paused = options.start_paused
        self._rate = float(options.rate)
        self._bag_anchor = self.range_start_ns
        self._wall_anchor = 0
        self._last_bag_ns = self.range_start_ns   # time of the last published message (or seek target)
        self._paused_at = self.range_start_ns
        self._seek_to: int | None = None
        self._steps: list[_Step] = []
        self._reader: _ReadAhead | None = None
        self._buffer: list = []
        self._index = 0
        self.published = 0
        self.loops = 0
        self.finished = False
        self.started = False

    # -- commands (any thread) ------------------------------------------------------------------

    def _bag_now(self, now_ns: int) -> int:
        """Bag time now (call with the lock held)."""
        if self._paused:
            return self._paused_at
        if self._rate == 0 or not self.started:
            return self._last_bag_ns
        t = self._bag_anchor + int((now_ns - self._wall_anchor) * self._rate)
        return max(self.range_start_ns, min(t, self.range_end_ns - 1))

    @property
    def bag_time_ns(self) -> int:
        with self._lock:
            return self._bag_now(self._clock.now_ns())

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def rate(self) -> float:
        return self._rate

    def pause(self) -> bool:
        """Pause; False if already paused."""
        with self._lock:
            if self._paused:
                return False
            self._paused_at = self._bag_now(self._clock.now_ns())
            self._paused = True
        self._wake.set()
        return True

    def resume(self) -> bool:
        """Resume from the bag time where it paused; False if it was not paused."""
        with self._lock:
            if not self._paused:
                return False
            self._bag_anchor = self._paused_at
            self._wall_anchor = self._clock.now_ns()
            self._paused = False
        self._wake.set()
        return True

    def toggle_paused(self) -> bool:
        """Pause or resume; returns the new paused state."""
        with self._lock:
            paused = self._paused
        (self.resume if paused else self.pause)()
        return not paused

    def set_rate(self, rate: float) -> None:
        _non_negative("rate", rate, "a factor; 0 = as fast as possible")
        with self._lock:
            now = self._clock.now_ns()
            self._bag_anchor = self._bag_now(now)
            self._wall_anchor = now
            self._rate = float(rate)
        self._wake.set()

    def seek(self, bag_time_ns: int) -> int:
        """Go to bag time ``bag_time_ns`` (ns since the epoch, clamped to the played range);
        the next message is the first at or after it. Returns the time sought to."""
        target = max(self.range_start_ns, min(int(bag_time_ns), self.range_end_ns - 1))
        with self._lock:
            self._seek_to = target
        self._wake.set()
        return target

    def play_next(self, timeout_s: float = STEP_TIMEOUT_S) -> bool:
        """While paused: publish the next message now. False if not paused, at the end of the
        range, or the player is not running."""
        with self._lock:
            if not self._paused or self._stopped or self.finished or not self.started:
                return False
            step = _Step()
            self._steps.append(step)
        self._wake.set()
        if not step.done.wait(timeout_s):
            with self._lock:
                if step in self._steps:
                    self._steps.remove(step)
        return step.published

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
            steps, self._steps = self._steps, []
        for step in steps:
            step.done.set()
        self._wake.set()

    @property
    def stopped(self) -> bool:
        return self._stopped

    def status(self) -> PlayStatus:
        with self._lock:
            return PlayStatus(self._bag_now(self._clock.now_ns()), self.range_start_ns,
                              self.range_end_ns, self.published, self._rate, self._paused,
                              self.loops, self.finished)

    # -- the loop -------------------------------------------------------------------------------

    def _restart_reader(self, start_ns: int) -> None:
        if self._reader is not None:
            self._reader.stop()
        self._buffer, self._index = [], 0
        self._reader = _ReadAhead(self._source, self.topics, start_ns, self.range_end_ns)
        self._reader.start()

    def _peek(self) -> Any:
        """The next message of the current range, or None at its end (blocks on the reader)."""
        if self._index < len(self._buffer):
            return self._buffer[self._index]
        assert self._reader is not None
        item = self._reader.queue.get()
        if item is _END:
            self._reader.queue.put(_END)  # stays at the end until the next restart
            return None
        if isinstance(item, BaseException):
            raise item
        self._buffer, self._index = item, 0
        return item[0]

    def _emit(self, message: Any) -> None:
        self._publish(message)
        self._index += 1
        self.published += 1
        self._last_bag_ns = message.log_time_ns

    def run(self) -> PlayStatus:
        """Play until the end of the range (never with ``loop``) or :meth:`stop`."""
        clock = self._clock
        wake = self._wake
        if self.options.delay_s > 0:
            end = clock.now_ns() + round(self.options.delay_s * NS_PER_S)
            while not self._stopped and clock.now_ns() < end:
                clock.wait_until(end, wake)
                wake.clear()
        try:
            self._restart_reader(self.range_start_ns)
            self._peek()   # the first batch is in before the schedule starts (no late start)
            with self._lock:
                self._wall_anchor = clock.now_ns()
                self._bag_anchor = self.range_start_ns
                self.started = True
            self._loop()
        finally:
            if self._reader is not None:
                self._reader.stop()
            with self._lock:
                steps, self._steps = self._steps, []
            for step in steps:
                step.done.set()
            self._report(force=True)
        return self.status()

    def _report(self, force: bool = False) -> None:
        if self._on_status is None:
            return
        now = self._clock.now_ns()
        if force or now >= self._next_status:
            self._next_status = now + self._status_period_ns
            self._on_status(self.status())

    _next_status = 0

    def _loop(self) -> None:
        clock = self._clock
        wake = self._wake
        clock_period = round(NS_PER_S / self.options.clock_hz) if self._publish_clock else 0
        next_tick = clock.now_ns() if clock_period else 0
        publish_clock = self._publish_clock
        report = self._on_status is not None
        while not self._stopped:
            if wake.is_set():
                wake.clear()
                if self._apply_commands():
                    continue
            now = clock.now_ns()
            if clock_period and publish_clock is not None and now >= next_tick:
                with self._lock:
                    bag_now = self._bag_now(now)
                publish_clock(bag_now)
                next_tick += clock_period
                if next_tick <= now:
                    next_tick = now + clock_period
            if report and now >= self._next_status:
                self._report()
            if self._paused:
                clock.wait_until(next_tick if clock_period else None, wake)
                continue
            message = self._peek()
            if message is None:
                if self.options.loop and not self._stopped:
                    self.loops += 1
                    self._restart_reader(self.range_start_ns)
                    self._peek()
                    with self._lock:
                        self._bag_anchor = self.range_start_ns
                        self._last_bag_ns = self.range_start_ns
                        self._wall_anchor = clock.now_ns()
                    if self.published == 0:   # nothing to play in the range: do not spin
                        clock.wait_until(clock.now_ns() + NS_PER_S // 10, wake)
                    continue
                self.finished = True
                return
            rate = self._rate
            if rate > 0:
                deadline = self._wall_anchor + int((message.log_time_ns - self._bag_anchor) / rate)
                if now < deadline:
                    clock.wait_until(min(deadline, next_tick) if clock_period else deadline, wake)
                    if clock.now_ns() < deadline or wake.is_set():
                        continue
            self._emit(message)

    def _apply_commands(self) -> bool:
        """Seek and step requests (player thread). True if the loop should re-evaluate."""
        with self._lock:
            target, self._seek_to = self._seek_to, None
            steps, self._steps = self._steps, []
        changed = False
        if target is not None:
            self._restart_reader(target)
            self._peek()
            with self._lock:
                self._bag_anchor = target
                self._wall_anchor = self._clock.now_ns()
                self._last_bag_ns = target
                self._paused_at = target
            changed = True
        for step in steps:
            if self._paused and not self._stopped:
                message = self._peek()
                if message is not None:
                    self._emit(message)
                    with self._lock:
                        self._paused_at = message.log_time_ns
                    step.published = True
            step.done.set()
            changed = True
        return changed
