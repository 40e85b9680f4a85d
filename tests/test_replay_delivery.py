"""ehs_ros.replay.delivery without DDS: when the replay waits for acknowledgements, and how
every message it did not deliver is counted in its final line and exit status."""

from __future__ import annotations

from ehs_ros.replay.delivery import DeliveryLedger, TopicDelivery


class FakeAcks:
    """wait_for_all_acked: answers in turn; records the timeouts asked for."""

    def __init__(self, *answers: bool) -> None:
        self.answers = list(answers)
        self.timeouts: list[float] = []

    def __call__(self, timeout_s: float) -> bool:
        self.timeouts.append(timeout_s)
        return self.answers.pop(0)


def publish(delivery: TopicDelivery, n: int, matched: int, acks: FakeAcks, timeout_s: float = 5.0) -> int:
    """``n`` messages as the node publishes them; returns how often it waited for acks."""
    waits = 0
    for _ in range(n):
        if delivery.batch_starts:
            delivery.start_batch(matched)
        if delivery.note_published():
            delivery.settle(matched, acks, timeout_s)
            waits += 1
    return waits


def test_a_reliable_topic_waits_for_acks_each_time_its_history_is_full() -> None:
    """Depth 10: a wait after every 10th message, so no unacknowledged message is ever
    overwritten; then all are counted acknowledged and the line says so."""
    ledger = DeliveryLedger()
    delivery = ledger.add_topic("/js", reliable=True, depth=10)
    acks = FakeAcks(*[True] * 100)
    assert publish(delivery, 95, matched=1, acks=acks) == 9
    delivery.settle(1, acks, 5.0)                       # the end: the last 5
    assert delivery.acknowledged == 95 and delivery.pending == 0
    assert acks.timeouts == [5.0] * 10
    assert ledger.losses(strict=True) == 0
    line = ledger.final_line(1, 1.5)
    assert line == "played 95 messages of 1 topics in 1.500 s: 95 acknowledged by every matched subscriber"


def test_a_timeout_is_a_loss_and_later_batches_are_checked_without_waiting() -> None:
    ledger = DeliveryLedger()
    delivery = ledger.add_topic("/js", reliable=True, depth=10)
    acks = FakeAcks(True, False, False, True)
    publish(delivery, 40, matched=1, acks=acks)
    assert acks.timeouts == [5.0, 5.0, 0.0, 0.0]
    assert (delivery.acknowledged, delivery.not_acknowledged) == (20, 20)
    assert ledger.losses(strict=False) == 20
    assert "NOT DELIVERED: 20 NOT ACKNOWLEDGED by a matched subscriber (lost to it) (/js: 20)" in \
        ledger.final_line(1, 1.0)


def test_unmatched_best_effort_skipped_and_replaced_messages_are_each_counted() -> None:
    ledger = DeliveryLedger()
    alone = ledger.add_topic("/alone", reliable=True, depth=10)
    late = ledger.add_topic("/late", reliable=True, depth=10)
    best = ledger.add_topic("/best", reliable=False, depth=10)
    keep_all = ledger.add_topic("/all", reliable=True, depth=10, keep_all=True)
    assert keep_all.batch > 10                          # KEEP_ALL overwrites nothing
    acks = FakeAcks(*[True] * 10)
    publish(alone, 12, matched=0, acks=acks)
    alone.settle(0, acks, 5.0)
    late.start_batch(0)                                 # matched within the batch: not delivered
    for _ in range(10):
        late.note_published()
    late.settle(1, acks, 5.0)
    publish(best, 7, matched=1, acks=acks)
    best.settle(1, acks, 5.0)
    assert acks.answers == [True] * 10                  # never waited for those
    ledger.skip("/gauge", 20, "type acme_msgs/msg/Gauge not installed")
    ledger.replace("/clock", 30)
    assert (alone.unmatched, late.unmatched, best.unconfirmed) == (12, 10, 7)
    assert ledger.losses(strict=False) == 20            # not played
    assert ledger.losses(strict=True) == 20 + 22        # and published with nobody matched
    line = ledger.final_line(3, 2.0, stopped=True)
    assert line.startswith("played 29 messages of 3 topics in 2.000 s (stopped): 7 best-effort "
                           "(no acknowledgement exists); 30 of the bag's /clock replaced by clock:=")
    assert "22 published while no subscriber was matched (/alone: 12, /late: 10)" in line
    assert "20 NOT PLAYED (/gauge: 20, type acme_msgs/msg/Gauge not installed)" in line
    assert "\n" not in line


def test_a_volatile_reliable_topic_keeps_a_deeper_history_bounded_in_bytes() -> None:
    from ehs_ros.replay.delivery import DELIVERY_DEPTH, DELIVERY_HISTORY_BYTES, delivery_depth

    assert delivery_depth(10, "volatile", 120.0) == DELIVERY_DEPTH
    assert delivery_depth(10, "transient_local", 120.0) == 10          # what a late joiner gets
    assert delivery_depth(10, "volatile", 4 << 20) == 10               # 4 MiB images: not 1000 of them
    assert delivery_depth(10, "volatile", DELIVERY_HISTORY_BYTES / 100) == 100
    assert delivery_depth(5000, "volatile", 120.0) == 5000             # never less than asked for


def test_unreadable_messages_of_a_damaged_bag_are_a_loss_known_or_not() -> None:
    ledger = DeliveryLedger()
    ledger.unreadable.update({"run_0.mcap": 120, "run_1.mcap": None})
    assert ledger.losses(strict=False) == 121                 # the unknown count: at least one
    assert "120+ UNREADABLE in the bag (run_0.mcap: 120, run_1.mcap: an unknown number)" in \
        ledger.final_line(0, 0.1)
