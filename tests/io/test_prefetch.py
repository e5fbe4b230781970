"""The read-ahead queue: every item in order (block), bounded drops that are counted (realtime), a reader that
stops when asked, and recordings paced by their time stamps."""

import threading
import time
from types import SimpleNamespace

import pytest

from pow3rmap.io.prefetch import Prefetcher, paced


def test_block_policy_keeps_every_item_in_order():
    with Prefetcher(range(1000), depth=3) as p:
        assert list(p) == list(range(1000))
    assert p.dropped == 0


def test_the_reader_runs_ahead_on_its_own_thread():
    names = []

    def items():
        for i in range(5):
            names.append(threading.current_thread().name)
            yield i

    with Prefetcher(items(), depth=8) as p:
        assert list(p) == [0, 1, 2, 3, 4]
    assert set(names) == {"pow3rmap-reader"}


def test_a_failing_reader_raises_in_the_consumer_after_the_items_before_it():
    def items():
        yield 1
        yield 2
        raise OSError("recording truncated")

    got = []
    with pytest.raises(OSError, match="truncated"):
        for x in Prefetcher(items(), depth=2):
            got.append(x)
    assert got == [1, 2]


def test_realtime_drops_the_oldest_counts_them_and_never_more_than_the_bound_in_a_row():
    def camera():  # 200 frames, as fast as the reader thread runs: faster than the tracker on any machine
        yield from range(200)

    got = []
    with Prefetcher(camera(), depth=2, policy="realtime", max_consecutive_drops=5) as p:
        for x in p:
            time.sleep(0.004)  # a tracker slower than the camera
            got.append(x)
    assert p.dropped > 0 and len(got) + p.dropped == 200  # every frame is either processed or counted
    assert got == sorted(got) and got[-1] == 199  # in order, and the newest is never the one dropped
    # Between two processed frames at most the bound (5) dropped in a row, plus the queue's depth - 1 it
    # held when its oldest item was taken over (a gap of index differences, so +1).
    assert max(b - a for a, b in zip(got, got[1:])) <= 5 + 2


def test_close_stops_an_endless_reader():
    def endless():
        i = 0
        while True:
            yield i
            i += 1

    p = Prefetcher(endless(), depth=2)
    assert next(iter(p)) == 0
    p.close()
    assert not p._thread.is_alive()


def test_paced_releases_frames_at_their_time_stamps():
    now = [100.0]
    slept = []

    def sleep(s):
        slept.append(round(s, 6))
        now[0] += s

    reads = [SimpleNamespace(frame=SimpleNamespace(timestamp=t)) for t in (5.0, 5.5, 5.5, 7.0)]
    reads.insert(2, SimpleNamespace(frame=None))  # an unreadable frame passes at once
    assert list(paced(reads, clock=lambda: now[0], sleep=sleep)) == reads
    assert slept == [0.5, 1.5]  # 5.0 at once, 5.5 after 0.5 s, the second 5.5 at once, 7.0 after 1.5 s more
