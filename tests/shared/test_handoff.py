"""HandoffQueue: what a Zenoh callback hands its sample to (bounded, never blocks, drops the oldest)."""

from __future__ import annotations

import threading
import time

import pytest

from occdiff.shared.handoff import HandoffClosed, HandoffQueue


def test_a_full_queue_drops_the_oldest_and_counts_it():
    dropped: list[int] = []
    q: HandoffQueue[int] = HandoffQueue(3, name="replies", on_drop=dropped.append)
    assert [q.put(i) for i in range(5)] == [True, True, True, False, False]
    assert (q.received, q.dropped, len(q)) == (5, 2, 3)
    assert dropped == [0, 1]
    assert q.drain() == [2, 3, 4] and len(q) == 0
    assert "dropped=2" in repr(q)


def test_put_never_blocks_whatever_the_consumer_does():
    q: HandoffQueue[bytes] = HandoffQueue(8)
    t0 = time.monotonic()
    for i in range(50_000):  # nobody takes anything
        q.put(b"%d" % i)
    assert time.monotonic() - t0 < 5.0
    assert q.dropped == 50_000 - 8 and q.drain(2) == [b"49992", b"49993"] and len(q) == 6


def test_get_waits_then_times_out_and_close_ends_it():
    wake = threading.Event()
    q: HandoffQueue[str] = HandoffQueue(2, wake=wake)
    with pytest.raises(TimeoutError):
        q.get(timeout=0.01)
    threading.Timer(0.05, q.put, args=("late",)).start()
    assert q.get(timeout=5) == "late" and wake.is_set()
    q.put("left")
    q.close()
    assert q.closed and not q.put("after close") and q.received == 2
    assert q.get() == "left"  # what was queued before close still comes out
    with pytest.raises(HandoffClosed):
        q.get()


def test_a_consumer_sees_every_item_it_keeps_up_with():
    q: HandoffQueue[int] = HandoffQueue(1024)
    seen: list[int] = []

    def consume() -> None:
        while True:
            try:
                seen.append(q.get(timeout=5))
            except HandoffClosed:
                return

    t = threading.Thread(target=consume)
    t.start()
    for i in range(500):
        q.put(i)
    q.close()
    t.join(5)
    assert seen == list(range(500)) and q.dropped == 0


def test_bad_capacity():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="maxsize"):
            HandoffQueue(bad)  # type: ignore[arg-type]
