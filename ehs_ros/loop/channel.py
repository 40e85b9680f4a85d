"""The in-process channel of the composed loop: nodes in one process hand messages to each other.

Plain Python, no ROS; the idea of rclcpp's intra-process communication. Topics are keyed by
name (the resolved ROS name). A publication is handed, as the same object (here the message's
serialized CDR bytes), to every reader of its topic:

- *sinks* (``subscribe(..., sink=True)``, the recorder) are called at once, inside
  :meth:`Channel.publish`, in the order of publication (the recorder's sink holds what it is
  handed and writes it in batches, ehs_ros.nodes.recorder.Recorder.make_sink);
- *readers* (the plant's command input, the controller's measurement inputs) are queued and
  called by :meth:`Channel.dispatch`, first in first out. A reader that publishes (the
  controller answering a sample, the plant publishing the next one) only queues, so the loop
  runs iteratively, never by recursion, and the caller of ``dispatch`` (one callback of the
  process's executor) bounds how long it runs before the executor serves anything else
  (timers, services, parameters).

Nothing is dropped: the queue is unbounded (in lockstep it holds a handful of messages: each
step waits for its answer). The channel counts what it delivered per topic.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any
from collections.abc import Callable, Sequence

Reader = Callable[[Any], None]


class ChannelTopic:
    """One topic of a :class:`Channel`: its sinks, readers and counts (read-only outside)."""

    __slots__ = ("name", "sinks", "readers", "gated", "publishers", "published", "subscription_count")

    def __init__(self, name: str) -> None:
        self.name = name
        self.sinks: list[Reader] = []
        self.readers: list[Reader] = []
        self.gated: list[tuple[Callable[[], bool], Reader]] = []   # (when, reader)
        self.publishers = 0
        self.published = 0
        self.subscription_count = 0     # sinks + readers (kept by the channel)


class Channel:
    """See the module docstring. ``wake`` is called when a message is queued while the queue
    is empty and no :meth:`dispatch` runs (e.g. to trigger the executor's guard condition that
    calls ``dispatch``); a ``dispatch`` that returns True must be called again."""

    def __init__(self, wake: Callable[[], None] | None = None) -> None:
        self._topics: dict[str, ChannelTopic] = {}
        self._anonymous: dict[str, Callable[[Any], None]] = {}     # publish(name, message)
        self._queue: deque[tuple[Sequence[Reader], Any]] = deque()
        self._wake = wake
        self._dispatching = False
        self.delivered = 0

    def set_wake(self, wake: Callable[[], None] | None) -> None:
        self._wake = wake

    def topic(self, name: str) -> ChannelTopic:
        """The topic ``name`` (created empty if it does not exist)."""
        return self._topic(name)

    def _topic(self, name: str) -> ChannelTopic:
        topic = self._topics.get(name)
        if topic is None:
            topic = self._topics[name] = ChannelTopic(name)
        return topic

    # ------------------------------------------------------------------ graph
    def add_publisher(self, name: str, encode: Callable[[Any], Any] | None = None) -> Callable[[Any], None]:
        """Declare a publisher on ``name``; returns its publish function, which hands
        ``encode(message)`` (the message itself without ``encode``, or if it is ``bytes``
        already: a serialized message) to the topic's sinks and readers: one call per
        publication on the hot path (what :meth:`publish` does)."""
        topic = self._topic(name)
        topic.publishers += 1
        return self._publish_function(topic, encode)

    def _publish_function(self, topic: ChannelTopic, encode: Callable[[Any], Any] | None) -> Callable[[Any], None]:
        sinks, readers, gated, queue = topic.sinks, topic.readers, topic.gated, self._queue

        def publish(message: Any) -> None:
            if encode is not None and type(message) is not bytes:
                message = encode(message)
            topic.published += 1
            for sink in sinks:
                sink(message)
            if readers:
                queue.append((readers, message))
                if len(queue) == 1 and not self._dispatching and self._wake is not None:
                    self._wake()
            for when, reader in gated:
                if when():
                    queue.append(((reader,), message))
                    if len(queue) == 1 and not self._dispatching and self._wake is not None:
                        self._wake()

        return publish

    def subscribe(self, name: str, reader: Reader, *, sink: bool = False,
                  when: Callable[[], bool] | None = None) -> None:
        """Add a sink or a reader of ``name``. A reader ``when`` is given for is handed a
        publication only if ``when()`` is true at that publication (checked then, not
        queued otherwise: e.g. an input its node ignores in its current settings); it is
        queued after the topic's other readers."""
        topic = self._topic(name)
        if when is not None and not sink:
            topic.gated.append((when, reader))
        else:
            (topic.sinks if sink else topic.readers).append(reader)
        topic.subscription_count = len(topic.sinks) + len(topic.readers) + len(topic.gated)

    def unsubscribe(self, name: str, reader: Reader) -> None:
        topic = self._topics.get(name)
        if topic is not None:
            for group in (topic.sinks, topic.readers):
                if reader in group:
                    group.remove(reader)
            topic.gated[:] = [entry for entry in topic.gated if entry[1] != reader]
            topic.subscription_count = len(topic.sinks) + len(topic.readers) + len(topic.gated)

    def publisher_count(self, name: str) -> int:
        topic = self._topics.get(name)
        return 0 if topic is None else topic.publishers

    def subscription_count(self, name: str) -> int:
        topic = self._topics.get(name)
        return 0 if topic is None else topic.subscription_count

    def published(self, name: str) -> int:
        topic = self._topics.get(name)
        return 0 if topic is None else topic.published

    def topics(self) -> list[str]:
        return sorted(self._topics)

    # ------------------------------------------------------------------ messages
    def publish(self, name: str, message: Any) -> None:
        """Publish ``message`` on ``name`` without a declared publisher."""
        publish = self._anonymous.get(name)
        if publish is None:
            publish = self._anonymous[name] = self._publish_function(self._topic(name), None)
        publish(message)

    @property
    def pending(self) -> int:
        """Queued deliveries (messages waiting for their readers)."""
        return len(self._queue)

    def dispatch(self, budget_s: float = 0.005) -> bool:
        """Deliver queued messages, first in first out, for about ``budget_s`` of wall time
        (at least one). True if messages are still queued (call again)."""
        queue = self._queue
        popleft = queue.popleft
        deadline = time.monotonic() + budget_s
        count = 0
        self._dispatching = True
        try:
            while queue:
                readers, message = popleft()
                for reader in readers:
                    reader(message)
                count += 1
                if not count & 63 and time.monotonic() >= deadline:
                    break
        finally:
            self._dispatching = False
            self.delivered += count
        return bool(queue)
