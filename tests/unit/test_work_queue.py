"""The service worker's queue (`shared.service._WorkQueue`): FIFO, bounded, and no wake-up is ever lost."""

from __future__ import annotations

import queue
import threading
import time

import pytest

from shared.service import _WorkQueue


def test_fifo_bounded_and_empty():
    q = _WorkQueue(3)
    for i in range(3):
        q.put_nowait(i)
    assert q.full() and q.qsize() == 3
    with pytest.raises(queue.Full):
        q.put_nowait(3)
    assert [q.get(timeout=0.0) for _ in range(3)] == [0, 1, 2]
    assert q.empty()
    with pytest.raises(queue.Empty):
        q.get_nowait()
    t = time.monotonic()
    with pytest.raises(queue.Empty):
        q.get(timeout=0.05)
    assert time.monotonic() - t >= 0.04  # it waited, it did not spin out at once


def test_a_sleeping_worker_wakes_for_an_item():
    q = _WorkQueue(10)
    threading.Timer(0.05, q.put_nowait, args=("x",)).start()
    t = time.monotonic()
    assert q.get(timeout=5.0) == "x"
    assert time.monotonic() - t < 2.0


def test_many_producers_one_consumer_lose_nothing():
    """Producers put while the worker alternates between taking and sleeping: every item arrives, in order."""
    q = _WorkQueue(1_000_000)
    n, producers = 20_000, 4

    def produce(p: int) -> None:
        for i in range(n):
            q.put_nowait((p, i))
            if i % 500 == 0:
                time.sleep(0.001)  # let the worker run dry and sleep now and then

    threads = [threading.Thread(target=produce, args=(p,)) for p in range(producers)]
    for th in threads:
        th.start()
    got: dict[int, list[int]] = {p: [] for p in range(producers)}
    end = time.monotonic() + 60
    while sum(map(len, got.values())) < n * producers and time.monotonic() < end:
        try:
            p, i = q.get(timeout=0.5)
        except queue.Empty:
            continue
        got[p].append(i)
    for th in threads:
        th.join()
    assert all(got[p] == list(range(n)) for p in range(producers))
