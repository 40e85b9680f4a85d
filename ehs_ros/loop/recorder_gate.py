"""The realtime plant's start gate: no sample before the recorder can take every one.

Plain Python, no ROS (docs/loop_protocol.md, "Realtime: the recorder first"). A realtime plant
cannot re-send a sample (its stamps are wall-clock instants), so a sample published before the
recorder's readers matched is lost for good; the completeness accounting only counts it
(``published - written``). With ``wait_for_recorder`` the plant therefore takes no sample
until both hold:

- the recorder's ``recorder_progress`` says ``ready``: its subscriptions matched a publisher
  on every topic of the loop (the plant's and the controller's per-step and settings topics);
- each of the plant's own per-step publishers has matched the recorder's subscription (the
  reader side's match does not imply the writer side's: DDS matches the two on their own), and
  every other reader the graph shows on it: the node passes, per topic, whether the recorder
  is among the topic's readers and how many of them the publisher has matched.

A recorder that is not there within ``timeout_ns`` of the first check gives ``GIVE_UP`` with
the reason (the node: valve neutral, exit 1), never a run whose bag misses its start.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from .plant_lockstep import RecorderProgress

WAIT = "wait"
OPEN = "open"
GIVE_UP = "give_up"


@dataclass(frozen=True)
class TopicMatch:
    """One per-step publisher of the plant: the recorder among its readers (graph), readers in
    the graph, readers its writer matched."""

    recorder_reads: bool
    readers: int
    matched: int

    @property
    def ok(self) -> bool:
        return self.recorder_reads and self.matched >= self.readers


class RecorderGate:
    """See the module docstring. Times are integer ns of a monotonic clock (the node's)."""

    def __init__(self, timeout_ns: int) -> None:
        if timeout_ns <= 0:
            raise ValueError(f"timeout_ns={timeout_ns!r}: must be > 0")
        self.timeout_ns = timeout_ns
        self.progress: RecorderProgress | None = None
        self.failure = ""
        self._since_ns: int | None = None
        self._opened = False

    @property
    def opened(self) -> bool:
        """The gate has opened (it stays open)."""
        return self._opened

    @property
    def recorder(self) -> str:
        """The recorder's fully qualified node name ('' before its first progress)."""
        return "" if self.progress is None else self.progress.node

    def on_progress(self, progress: RecorderProgress) -> None:
        self.progress = progress

    def check(self, now_ns: int, topics: Mapping[str, TopicMatch]) -> str:
        """OPEN (sample now; it stays open), WAIT, or GIVE_UP (reason in ``failure``)."""
        if self._opened:
            return OPEN
        if self._since_ns is None:
            self._since_ns = now_ns
        waiting = self.waiting_for(topics)
        if not waiting:
            self._opened = True
            return OPEN
        if now_ns - self._since_ns >= self.timeout_ns:
            self.failure = (f"not starting: {waiting} after {self.timeout_ns * 1e-9:g} s "
                            "(recorder_timeout_s; wait_for_recorder is set: a realtime sample taken before the "
                            "recorder is there would be lost)")
            return GIVE_UP
        return WAIT

    def waiting_for(self, topics: Mapping[str, TopicMatch]) -> str:
        """What the gate waits for, in words ('' when nothing)."""
        p = self.progress
        if p is None:
            return "no recorder_progress from a recorder"
        if not p.ready:
            return f"recorder {p.node or '?'} not ready (no publisher matched on: {', '.join(p.missing) or '?'})"
        unmatched = [f"{name} ({'recorder not among its readers' if not m.recorder_reads else ''}"
                     f"{', ' if not m.recorder_reads and m.matched < m.readers else ''}"
                     f"{f'{m.matched} of {m.readers} readers matched' if m.matched < m.readers else ''})"
                     for name, m in topics.items() if not m.ok]
        if unmatched:
            return f"recorder {p.node or '?'} ready, but not matched by the plant on {'; '.join(unmatched)}"
        return ""
