"""Reading frames ahead of the tracker, on one background thread, into a bounded queue.

Decoding, undistortion and resizing (OpenCV, which releases the GIL) then overlap with tracking instead of
adding to it. The queue is bounded, so memory does not grow when the reader is faster than the tracker.

Two policies when the queue is full:

- ``block`` (recordings, folders): the reader waits; every frame is processed, in order.
- ``realtime`` (live cameras that go on producing frames whatever the tracker does): the oldest queued frame
  is dropped for the new one, so the tracker works on recent frames. At most ``max_consecutive_drops`` frames
  are dropped in a row; then the reader waits for the tracker once, so a slow tracker still sees a frame every
  so often instead of none. Dropped frames are counted (``dropped``).

Items are passed through unchanged (`pow3rmap.io.datasets.FrameRead`), read errors included; an exception
raised by the reader itself (a recording that stops being readable) is re-raised in the consumer.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Generic, Literal, TypeVar

T = TypeVar("T")

_END = object()  # the reader is done


class _Failure:
    def __init__(self, error: BaseException):
        self.error = error


class Prefetcher(Generic[T]):
    """Iterate ``items`` through a background reader (see the module docstring). Use as a context manager, or
    call `close` when done early, so the reader stops."""

    def __init__(self, items: Iterable[T], depth: int = 4, policy: Literal["block", "realtime"] = "block",
                 max_consecutive_drops: int = 8):
        if depth < 1:
            raise ValueError(f"prefetch depth must be >= 1, got {depth}")
        self.dropped = 0
        self._policy = policy
        self._max_drops = max_consecutive_drops
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(iter(items),), name="pow3rmap-reader", daemon=True)
        self._thread.start()

    def _read(self, items: Iterator[T]) -> None:
        consecutive = 0
        try:
            for item in items:
                if self._stop.is_set():
                    return
                if self._policy == "realtime" and consecutive < self._max_drops:
                    dropped_before = self.dropped
                    if not self._put_realtime(item):
                        return
                    consecutive = consecutive + 1 if self.dropped > dropped_before else 0
                else:
                    if not self._put_blocking(item):
                        return
                    consecutive = 0
            self._put_blocking(_END)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which re-raises it
            self._put_blocking(_Failure(exc))

    def _put_blocking(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _put_realtime(self, item) -> bool:
        """Queue ``item`` now, dropping the oldest queued one if the queue is full."""
        while not self._stop.is_set():
            try:
                self._queue.put_nowait(item)
                return True
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass
        return False

    def __iter__(self) -> Iterator[T]:
        while True:
            item = self._queue.get()
            if item is _END:
                return
            if isinstance(item, _Failure):
                raise item.error
            yield item

    def close(self) -> None:
        """Stop the reader (it finishes the item it is reading) and wait for it."""
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._queue.get_nowait()  # make room, so a blocked put sees the stop flag
            except queue.Empty:
                pass
            self._thread.join(timeout=0.05)

    def __enter__(self) -> "Prefetcher[T]":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def paced(reads: Iterable, clock=None, sleep=None) -> Iterator:
    """``reads`` (`FrameRead` items) released at their frames' time stamps' pace, as a camera would deliver them
    (a recording or folder played with ``--realtime``). Items without a frame pass at once."""
    import time

    clock = clock or time.monotonic
    sleep = sleep or time.sleep
    start = first = None
    for read in reads:
        frame = getattr(read, "frame", None)
        if frame is not None:
            if start is None:
                start, first = clock(), frame.timestamp
            wait = (frame.timestamp - first) - (clock() - start)
            if wait > 0:
                sleep(wait)
        yield read
