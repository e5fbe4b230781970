"""The backend's one background thread (``backend.mode: thread``): it runs the solves asked of it, one at a time,
and hands a failure back to the caller's thread."""

from __future__ import annotations

import threading
from typing import Callable


class SolveWorker:
    """One background thread running the solves asked for with `request`, one at a time.

    ``lock`` is the backend's pose lock: the worker's condition shares it, so a request, the hand-over of the
    pending window and the solve's write-back never interleave. ``run(window)`` solves over ``window`` (a set
    of keyframes, None = all); a failure in it is kept and re-raised by `wait` on the caller's thread.
    """

    def __init__(self, lock: threading.Lock, run: Callable[[set[int] | None], None]):
        self._run = run
        self._wake = threading.Condition(lock)
        self._window: set[int] | None = set()  # keyframes the pending solve frees; None = all (global)
        self._pending = False
        self._stop = False
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="pow3rmap-backend", daemon=True)
        self._thread.start()

    def request(self, window: set[int] | None) -> None:
        """Solve over ``window`` next, merged with any window still pending."""
        with self._wake:
            self._window = None if window is None or self._window is None else self._window | window
            self._pending = True
            self._wake.notify_all()

    def wait(self) -> None:
        """Block until no solve is pending or running, or one has failed."""
        with self._wake:
            while self._pending and self.error is None:
                self._wake.wait()

    def stop(self) -> None:
        """End the thread once the pending solve is done."""
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        self._thread.join()

    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._pending and not self._stop:
                    self._wake.wait()
                if self._stop and not self._pending:
                    return
                window, self._window = self._window, set()
            try:
                self._run(window)
            except BaseException as exc:  # handed to the front end by wait(): a bug must not hang the run
                self.error = exc
            with self._wake:
                self._pending = False
                self._wake.notify_all()
