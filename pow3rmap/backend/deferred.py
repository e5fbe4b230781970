"""``backend.mode: deferred``: a keyframe's backend work on the second core, joined where the code says.

`Backend.add_keyframe` hands keyframe k's work (its edges, loop closure and solve) to one background thread
and returns, so the front end goes on tracking the frames after k on its own core. The solve's poses are
held, not written. The pipeline *joins* (`DeferredWork.join`: wait for the work if it is not done, then
write its poses into the map) at points the code defines, not the scheduler:

- when a frame is about to become keyframe k+1 (before its world pose is composed from keyframe k's),
- before a lost frame is handled (relocalisation reads the backend's database and poses),
- when the run finishes.

Between two joins the front end reads nothing the work writes: frames are tracked relative to their
keyframe, and their world poses are recomposed from the final keyframe poses at the end. Every input of
the work is fixed when it starts (no keyframe is added before the join), so the outputs do not depend on
when the thread ran: they are those of ``single`` mode, byte for byte (tests/backend/test_deferred.py).
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable


# The interpreter's thread switch interval while deferred work exists (seconds; CPython's default is 0.005). Open3D's
# and torch's kernels release the GIL, but a thread returning from one waits for the GIL until the thread running
# Python gives it up, by default after 5 ms: the tracker, whose ICP steps are shorter than that, then waits longer than
# it computes; at 0.2 ms an ICP loop beside a busy Python thread runs nearly as fast as alone (docs/performance.md
# §Figures behind the code).
SWITCH_INTERVAL_S = 0.0002


class InlineWork:
    """``backend.mode: single`` and ``thread``: a keyframe's work runs at once on the caller's thread, and a solve's
    poses are written as soon as it has them. The same interface as `DeferredWork`."""

    def run(self, job: Callable[[], None]) -> None:
        job()

    def hold(self, write: Callable[[], None]) -> None:
        write()

    def join(self) -> None:
        """Nothing is ever pending."""

    def close(self) -> None:
        """No thread to end."""

    def summary(self) -> dict:
        return {}


class DeferredWork:
    """One background thread running one job at a time; `join` waits for it and then runs what it held back."""

    def __init__(self) -> None:
        self._pool: ThreadPoolExecutor | None = None  # started by the first job, ended by close
        self._switch_interval = sys.getswitchinterval()  # restored by close
        self._job: Future | None = None
        self._held: list[Callable[[], None]] = []  # the job's writes, applied by join on the caller's thread
        self.joins = 0  # joins that found a job (summary.json backend.joins)
        self.waited = 0  # of those, joins that had to wait for it
        self.wait_s = 0.0  # the caller's seconds spent waiting

    def run(self, job: Callable[[], None]) -> None:
        """Join the previous job, then start ``job`` on the thread."""
        self.join()
        self.submit(job)

    def submit(self, job: Callable[[], None]) -> None:
        """Run ``job`` on the thread; the previous job must have been joined."""
        if self._job is not None:
            raise RuntimeError("a deferred backend job is still unjoined")
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pow3rmap-backend")
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL_S))
        self._job = self._pool.submit(job)

    def hold(self, write: Callable[[], None]) -> None:
        """Keep ``write`` (called by the job) for the next `join` to run on the caller's thread."""
        self._held.append(write)

    def join(self) -> None:
        """Wait for the running job, if any, re-raise its failure, then apply its held writes in order."""
        job = self._job
        if job is None:
            return
        if not job.done():
            t0 = time.perf_counter()
            job.exception()  # waits; a Ctrl-C here leaves the job to the next join (the run's finish)
            self.waited += 1
            self.wait_s += time.perf_counter() - t0
        self._job = None
        self.joins += 1
        held, self._held = self._held, []
        job.result()  # a failure in the job is raised here, on the caller's thread
        for write in held:
            write()

    def summary(self) -> dict:
        """summary.json's joins, joins_waited and join_wait_ms."""
        return dict(joins=self.joins, joins_waited=self.waited, join_wait_ms=round(1e3 * self.wait_s, 3))

    def close(self) -> None:
        """Join, then end the thread (a later `submit` starts another)."""
        try:
            self.join()
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None
                sys.setswitchinterval(self._switch_interval)
