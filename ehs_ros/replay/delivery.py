"""What the replay delivered, topic by topic, and the pacing that makes it deliver (no ROS).

A publisher's history (KEEP_LAST ``depth``) holds the last ``depth`` messages until every
matched reliable reader has acknowledged them; a player that publishes faster than a reader
acknowledges (``rate:=0``, a slow or busy subscriber) overwrites messages the reader never
got, and DDS says nothing. So for each played topic :class:`TopicDelivery` counts the
messages published since the last acknowledgement, and once they fill the history
(``batch``) the node waits for the acknowledgements (rclpy ``Publisher.wait_for_all_acked``)
before it publishes more: nothing is overwritten unacknowledged. What the node cannot
confirm is counted, never hidden:

- ``acknowledged``: a reliable topic whose matched subscribers all acknowledged the batch;
- ``not_acknowledged``: the wait timed out (after the first timeout a topic is no longer
  waited for: its later batches are checked without waiting), a loss;
- ``unmatched``: published while no subscriber was matched (nobody could get them), a loss
  under ``strict``;
- ``unconfirmed``: a best-effort topic (no acknowledgements exist), reported, not a loss;
- ``skipped``: a topic of the bag that was not played (type not installed, not CDR), a loss;
  ``unreadable``: best effort, the messages of a damaged or missing bag file, a loss;
  ``replaced``: the bag's /clock when ``clock`` publishes it from the bag time, not a loss.

:meth:`DeliveryLedger.final_line` is the replay's last line; :meth:`DeliveryLedger.losses`
decides the exit status with ``strict``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from collections.abc import Callable

DEFAULT_BATCH = 10          # a KEEP_LAST history of unknown depth: rosbag2's default depth
KEEP_ALL_BATCH = 1000       # KEEP_ALL never overwrites: acknowledgements only confirm
DELIVERY_DEPTH = 1000       # history kept for a reliable volatile topic (see delivery_depth)
DELIVERY_HISTORY_BYTES = 16 << 20   # ... at most about this much memory per topic


def delivery_depth(depth: int, durability: str, average_message_bytes: float) -> int:
    """The publisher history to keep for a reliable topic replayed with ``depth``.

    A wait for acknowledgements takes a DDS round trip (heartbeat, acknack: milliseconds);
    with a history of 10 the replay would wait every 10 messages, which at 1 kHz is about as
    long as the 10 messages' schedule, so it would fall behind it. A volatile topic's history
    depth is not part of QoS matching and no late joiner sees it, so it is raised to
    DELIVERY_DEPTH (bounded by DELIVERY_HISTORY_BYTES of the bag's average message size): the
    wait then comes every ~1000 messages, when their acknowledgements are long in. A
    transient_local topic keeps its depth (it is what a late joiner gets)."""
    if durability != "volatile":
        return depth
    fits = int(DELIVERY_HISTORY_BYTES / max(1.0, average_message_bytes))
    return max(depth, min(DELIVERY_DEPTH, fits))


@dataclass
class TopicDelivery:
    """The accounting of one played topic (see the module docstring)."""

    name: str
    reliable: bool
    batch: int = DEFAULT_BATCH
    published: int = 0
    pending: int = 0            # published since the last check
    acknowledged: int = 0
    not_acknowledged: int = 0
    unmatched: int = 0
    unconfirmed: int = 0
    timed_out: bool = False
    matched_at_start: int = 0   # subscriptions matched when the pending batch began

    @property
    def batch_starts(self) -> bool:
        """True before the first message of a batch: give :meth:`start_batch` the matched
        subscriptions (a batch counts as delivered only if they were matched all along)."""
        return self.pending == 0

    def start_batch(self, matched: int) -> None:
        self.matched_at_start = matched

    def __post_init__(self) -> None:
        self.batch = max(1, int(self.batch))

    def note_published(self) -> bool:
        """One message published; True when the batch is full: call :meth:`settle` before
        the next one (a history full of unacknowledged messages would overwrite one)."""
        self.published += 1
        self.pending += 1
        return self.pending >= self.batch

    def settle(self, matched: int, wait_for_acks: Callable[[float], bool], timeout_s: float) -> None:
        """Account the pending messages: ``matched`` subscriptions now; ``wait_for_acks(t)``
        waits at most ``t`` s for every reliable reader's acknowledgement (True: all acked)."""
        n, self.pending = self.pending, 0
        if not n:
            return
        if matched <= 0 or self.matched_at_start <= 0:
            # (a subscriber matched within the batch got only its later messages: counted
            # as not delivered, never as delivered)
            self.unmatched += n
        elif not self.reliable:
            self.unconfirmed += n
        elif wait_for_acks(0.0 if self.timed_out else timeout_s):
            self.acknowledged += n
        else:
            self.not_acknowledged += n
            self.timed_out = True


@dataclass
class DeliveryLedger:
    """Every played topic's :class:`TopicDelivery`, and the topics not played."""

    topics: dict[str, TopicDelivery] = field(default_factory=dict)
    skipped: dict[str, tuple[int, str]] = field(default_factory=dict)    # topic -> (messages, why)
    replaced: dict[str, int] = field(default_factory=dict)               # topic -> messages
    unreadable: dict[str, int | None] = field(default_factory=dict)      # bag file -> messages (None: unknown)

    def add_topic(self, name: str, reliable: bool, depth: int, keep_all: bool = False) -> TopicDelivery:
        delivery = TopicDelivery(name, reliable, KEEP_ALL_BATCH if keep_all else (depth or DEFAULT_BATCH))
        self.topics[name] = delivery
        return delivery

    def skip(self, name: str, messages: int, why: str) -> None:
        self.skipped[name] = (messages, why)

    def replace(self, name: str, messages: int) -> None:
        self.replaced[name] = messages

    def _sum(self, attribute: str) -> int:
        return sum(getattr(t, attribute) for t in self.topics.values())

    @property
    def published(self) -> int:
        return self._sum("published")

    def losses(self, strict: bool) -> int:
        """Messages known not delivered: skipped and not acknowledged; with ``strict`` also
        those published while no subscriber was matched."""
        lost = sum(n for n, _ in self.skipped.values()) + self._sum("not_acknowledged")
        lost += sum(1 if n is None else n for n in self.unreadable.values())   # unknown: at least one
        return lost + (self._sum("unmatched") if strict else 0)

    def final_line(self, played_topics: int, seconds: float, stopped: bool = False) -> str:
        """The replay's last line: what was played and everything not delivered, by topic."""
        line = (f"played {self.published} messages of {played_topics} topics in {seconds:.3f} s"
                + (" (stopped)" if stopped else ""))
        parts = []
        for attribute, what in (("not_acknowledged", "NOT ACKNOWLEDGED by a matched subscriber "
                                                     "(lost to it)"),
                                ("unmatched", "published while no subscriber was matched")):
            by_topic = {t.name: getattr(t, attribute) for t in self.topics.values() if getattr(t, attribute)}
            if by_topic:
                parts.append(f"{sum(by_topic.values())} {what} ({_by_topic(by_topic)})")
        if self.unreadable:
            known = sum(n or 0 for n in self.unreadable.values())
            parts.append(f"{known}{'+' if None in self.unreadable.values() else ''} UNREADABLE in the bag ("
                         + ", ".join(f"{f}: {'an unknown number' if n is None else n}"
                                     for f, n in sorted(self.unreadable.items())) + ")")
        if self.skipped:
            parts.append(f"{sum(n for n, _ in self.skipped.values())} NOT PLAYED ("
                         + ", ".join(f"{t}: {n}, {why}" for t, (n, why) in sorted(self.skipped.items())) + ")")
        acknowledged = self._sum("acknowledged")
        unconfirmed = self._sum("unconfirmed")
        confirmed = [f"{acknowledged} acknowledged by every matched subscriber"] if acknowledged else []
        if unconfirmed:
            confirmed.append(f"{unconfirmed} best-effort (no acknowledgement exists)")
        if self.replaced:
            confirmed.append(f"{sum(self.replaced.values())} of the bag's {', '.join(sorted(self.replaced))} "
                             "replaced by clock:=")
        line += ": " + "; ".join(confirmed) if confirmed else ""
        if parts:
            line += "; NOT DELIVERED: " + "; ".join(parts)
        return line


def _by_topic(counts: dict[str, int]) -> str:
    return ", ".join(f"{name}: {n}" for name, n in sorted(counts.items()))
