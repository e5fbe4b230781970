"""StageTimer: wall-clock stage times, and device synchronisation at stage boundaries only under runtime.profile."""

import time

import pytest
import torch

import pow3rmap.pipeline.loop
from pow3rmap.config import load_config
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import Pipeline
from pow3rmap.testing import BUNDLED_SAMPLE
from pow3rmap.timing import StageTimer

CPU = torch.device("cpu")


def test_stage_timer_syncs_at_both_boundaries_only_when_given_a_sync():
    events = []
    timer = StageTimer(sync=lambda: events.append("sync"))
    with timer("a"):
        events.append("work")
    with pytest.raises(RuntimeError):
        with timer("b"):
            raise RuntimeError("a failing stage is still closed and timed")
    assert events == ["sync", "work", "sync", "sync", "sync"]
    assert dict(timer.counts) == {"a": 1, "b": 1}

    plain = StageTimer()
    outer = time.perf_counter()
    with plain("a"):
        time.sleep(0.02)
    outer_ms = 1000.0 * (time.perf_counter() - outer)
    assert plain.sync is None and plain.counts["a"] == 1
    # Milliseconds, of the stage only: a 20 ms sleep is at least 20 ms, and no more than the span around it
    # (bounds that hold however busy the machine is: no time limit of its own).
    assert 20.0 <= plain.means_ms()["a"] <= outer_ms


@pytest.fixture(scope="module")
def frames():
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=4)
    return [seq[i] for i in range(len(seq))]


@pytest.mark.parametrize("profile", [False, True])
def test_pipeline_syncs_the_device_only_under_profile(frames, monkeypatch, profile):
    """Without runtime.profile a run never waits for the device (the per-frame path has no host-device sync); with
    it, every timed stage does, so its milliseconds include the device's work. The call goes through
    pow3rmap.device.synchronize (the module that names CUDA)."""
    calls = []
    monkeypatch.setattr(pow3rmap.pipeline.loop, "synchronize", lambda device: calls.append(device))
    cfg = load_config(overrides=["model.name=sensor", f"runtime.profile={str(profile).lower()}"])
    pipeline = Pipeline(cfg, CPU)
    pipeline.run(frames)
    stages = sum(pipeline.timer.counts.values()) + sum(pipeline.backend.timer.counts.values())
    assert pipeline.timer.counts["track"] >= 3 and pipeline.backend.timer.counts["describe"] >= 1
    if profile:
        assert len(calls) >= stages  # at least the stage's end waits, or its time would stop before the device
    else:
        assert calls == []
    assert all(d == CPU for d in calls)
