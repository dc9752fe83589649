"""The plant's lockstep log batches reach the ground's log once each and in order, a lost one sent again on request
(`ground.node.BatchOrder`, `sim_hil.node.LockstepLog`): Zenoh lost one under load (docs/bus.md)."""

from __future__ import annotations

from types import SimpleNamespace

from hypothesis import given, settings
from hypothesis import strategies as st

from craterhaul.bus import KEPT_LOG_BATCHES
from ground.node import BatchOrder
from sim_hil.node import LockstepLog


def test_a_batch_after_a_gap_waits_and_the_resend_releases_both_in_order():
    order = BatchOrder()
    assert order.take(0, b"0") == [b"0"] and order.missing is None
    assert order.take(2, b"2") == [] and order.missing == 1  # 1 was lost: ask from 1
    assert order.take(3, b"3") == []
    assert order.take(1, b"1") == [b"1", b"2", b"3"] and order.missing is None
    assert order.take(2, b"2") == [] and order.duplicates == 1  # the resend's copy of one already taken
    assert order.take(None, b"x") == [b"x"]  # not numbered (an older plant): as it comes


def test_a_gap_given_up_takes_the_waiting_batches_from_the_first():
    order = BatchOrder()
    order.take(0, b"0")
    order.take(3, b"3")
    order.take(4, b"4")
    assert order.skip_gap() == [b"3", b"4"] and order.next == 5 and order.missing is None
    assert order.skip_gap() == []


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_losses_duplicates_and_reordering_give_every_batch_once_in_order(data):
    count = data.draw(st.integers(1, 30))
    arrivals = data.draw(st.permutations(list(range(count))))
    arrivals += data.draw(st.lists(st.integers(0, count - 1), max_size=10))  # resends overlapping
    order = BatchOrder()
    taken = [int(batch) for number in arrivals for batch in order.take(number, str(number).encode())]
    assert taken == list(range(count)) and order.missing is None


class RecordingBus:
    def __init__(self) -> None:
        self.topics = SimpleNamespace(lockstep_log=lambda: "log")
        self.puts: list[tuple[bytes, bytes]] = []

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self.puts.append((payload, attachment))


def _log_of(batches: int) -> tuple[RecordingBus, LockstepLog]:
    """A plant's log that has sent `batches` batches of one truth each."""
    bus = RecordingBus()
    log = LockstepLog(bus)
    for frame in range(batches):
        log.add("truth", str(frame).encode())
        log.flush()
    return bus, log


def test_the_plant_numbers_its_batches_and_sends_them_again_from_the_one_asked_for():
    bus, log = _log_of(4)
    assert [attachment for _, attachment in bus.puts] == [b"0", b"1", b"2", b"3"]
    first_puts = list(bus.puts)
    bus.puts.clear()
    log.resend(2)
    assert bus.puts == first_puts[2:] and log.resent == 2
    log.flush()  # nothing recorded since: no batch, no number used
    assert log.sequence == 4


def test_the_plant_keeps_a_window_of_batches_and_resends_what_it_still_has():
    bus, log = _log_of(KEPT_LOG_BATCHES + 5)
    bus.puts.clear()
    log.resend(0)
    assert [int(attachment) for _, attachment in bus.puts] == list(range(5, KEPT_LOG_BATCHES + 5))


def test_requests_that_piled_up_are_served_as_one_resend_from_the_earliest():
    bus, log = _log_of(6)
    bus.puts.clear()
    queued = [SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda text=text: text)) for text in (b"4", b"x", b"2")]
    requests = SimpleNamespace(try_recv=lambda: queued.pop(0) if queued else None)
    log.serve(requests)
    assert [int(attachment) for _, attachment in bus.puts] == [2, 3, 4, 5]  # once each, not the 4 and 5 twice
