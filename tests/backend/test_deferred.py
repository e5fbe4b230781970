"""``backend.mode: deferred``: a keyframe's backend work on a background thread, joined where the pipeline says.

Its contract is that nothing depends on when the thread ran: the outputs are ``single`` mode's, bit for bit,
on real frames with loop closures and a relocalisation (the join before a lost frame is handled). The runner
itself (`DeferredWork`) is checked on its own: held writes wait for the join, a failure surfaces there.
"""

import sys
import threading

import numpy as np
import pytest

from pow3rmap.backend.deferred import SWITCH_INTERVAL_S, DeferredWork
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import FrameStatus, Pipeline
from pow3rmap.testing import SHARED_DATA, deterministic_run

KITCHEN = SHARED_DATA / "7scenes_redkitchen_first500"
needs_kitchen = pytest.mark.skipif(not KITCHEN.is_dir(), reason="../shared/data/7scenes_redkitchen_first500 is not present")


def test_held_writes_wait_for_the_join_and_run_on_the_callers_thread():
    work, log = DeferredWork(), []
    started, release = threading.Event(), threading.Event()

    def job():
        started.set()
        release.wait()
        work.hold(lambda: log.append(("write", threading.current_thread().name)))

    work.submit(job)
    assert started.wait(timeout=60)
    with pytest.raises(RuntimeError, match="still unjoined"):
        work.submit(job)  # one job at a time: the pipeline joins before it hands over the next keyframe
    assert log == []  # the job has not even finished: nothing is written
    release.set()
    work.join()
    assert log == [("write", threading.current_thread().name)]
    assert work.joins == 1
    work.join()  # no job: nothing happens
    assert work.joins == 1
    work.close()


def test_a_failure_in_the_job_is_raised_by_the_join_and_drops_its_writes():
    work, log = DeferredWork(), []

    def job():
        work.hold(lambda: log.append("write"))
        raise ValueError("singular in the job")

    work.submit(job)
    with pytest.raises(ValueError, match="singular in the job"):
        work.join()
    assert log == []
    work.submit(lambda: None)  # the runner goes on after a failure
    work.close()


def test_a_ctrl_c_while_joining_leaves_the_work_to_the_runs_finish(monkeypatch):
    # Ctrl-C arrives while the tracker waits at a join: the run's finish (close) must still apply the work's poses,
    # so the interrupted run writes what the backend computed. The wait itself is made to raise, as the signal
    # handler would raise in it.
    import concurrent.futures

    work, log, release = DeferredWork(), [], threading.Event()

    def job():
        release.wait()
        work.hold(lambda: log.append("write"))

    def interrupted(self, timeout=None):
        raise KeyboardInterrupt

    work.submit(job)
    with monkeypatch.context() as m:
        m.setattr(concurrent.futures.Future, "exception", interrupted)
        with pytest.raises(KeyboardInterrupt):
            work.join()
    assert log == [] and work.joins == 0
    release.set()
    work.close()
    assert log == ["write"] and work.joins == 1


def test_the_switch_interval_is_short_only_while_the_thread_exists():
    before = sys.getswitchinterval()
    work = DeferredWork()
    work.submit(lambda: None)
    assert sys.getswitchinterval() == pytest.approx(min(before, SWITCH_INTERVAL_S), rel=1e-9)
    work.close()
    assert sys.getswitchinterval() == pytest.approx(before, rel=1e-9)


def _run(frames, mode: str) -> Pipeline:
    return deterministic_run(frames, f"backend.mode={mode}")


@needs_kitchen
def test_deferred_work_gives_single_modes_poses_and_edges_bit_for_bit():
    # Every 8th kitchen frame (loops where the camera comes back), then a jump back to the start: that frame is
    # lost and relocalised, so the join before a lost frame is exercised too.
    seq = open_sequence(KITCHEN, stride=8)
    frames = [seq[i] for i in range(40)] + [seq[i] for i in (2, 3, 4)]
    single, deferred = _run(frames, "single"), _run(frames, "auto")
    s = deferred.backend.summary()
    assert s["mode"] == "deferred" and s["joins"] == len(deferred.map)
    assert single.backend.summary()["loop_edges"] >= 5 and single.stats.relocalisations == 1
    assert FrameStatus.RELOCALISED in [r.status for r in deferred.results]
    assert [(e.i, e.j, e.kind) for e in single.backend.graph.edges] == \
        [(e.i, e.j, e.kind) for e in deferred.backend.graph.edges]
    assert len(single.map) == len(deferred.map)
    for a, b in zip(single.map, deferred.map):
        assert np.array_equal(a.T_WC, b.T_WC)
    for a, b in zip(single.poses(), deferred.poses()):
        assert np.array_equal(a, b)
    assert [r.status for r in single.results] == [r.status for r in deferred.results]


@needs_kitchen
def test_deferred_work_gives_single_modes_poses_bit_for_bit_without_texture():
    # Flat grey: every feature check and loop verification registers geometrically (FPFH + RANSAC), on the tracker's
    # thread and on the deferred worker's, both seeding and drawing from Open3D's one process-wide generator (held
    # under geometry_pose's lock). A seed drawn from by the other thread would change poses from one run to another.
    from pow3rmap.eval.stress import grey_case

    frames = grey_case(open_sequence(KITCHEN), 8).frames[:40]
    single, deferred = _run(frames, "single"), _run(frames, "auto")
    assert deferred.backend.summary()["mode"] == "deferred"
    assert single.frontend.summary()["tracking"]["geometric_poses"] >= 1  # the geometric path ran
    assert [(e.i, e.j, e.kind) for e in single.backend.graph.edges] == \
        [(e.i, e.j, e.kind) for e in deferred.backend.graph.edges]
    for a, b in zip(single.poses(), deferred.poses()):
        assert np.array_equal(a, b)
