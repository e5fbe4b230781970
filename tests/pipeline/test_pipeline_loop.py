"""`Pipeline.run` is the one loop: a library caller gets the runner's skip policy and counts."""

import dataclasses

import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.errors import ImageReadError
from pow3rmap.frames import FrameRead
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import NO_GT, SKIPPED, Pipeline
from pow3rmap.testing import BUNDLED_SAMPLE

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def frames():
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=5)  # GT exists for these five frames
    return [seq[i] for i in range(len(seq))]


class Flaky:
    """A frame source whose frame ``bad`` cannot be read (as a corrupt PNG in a dataset)."""

    def __init__(self, frames, bad):
        self.frames, self.bad = frames, bad

    def reads(self):
        for i, frame in enumerate(self.frames):
            yield FrameRead(i, None, ImageReadError("not a PNG", f"frame-{i}.png")) if i == self.bad else FrameRead(i, frame)


def test_unreadable_and_empty_frames_are_skipped_counted_and_reported(frames):
    source = list(frames)
    source[4] = dataclasses.replace(frames[4], depth=np.zeros_like(frames[4].depth))  # no valid depth at all
    pipeline = Pipeline(load_config(overrides=["model.name=sensor"]), CPU)
    seen = []
    results = pipeline.run(Flaky(source, bad=2), seen.append)
    assert seen[2].status == SKIPPED and seen[4].status == SKIPPED
    assert [o.position for o in seen] == list(range(5))
    assert pipeline.stats.skipped_frames == 2 and len(results) == 3
    assert [r.index for r in results] == [frames[i].index for i in (0, 1, 3)]
    assert seen[0].new_keyframe is pipeline.map.keyframes[0]  # the first frame starts the map
    assert all(o.result is None and o.frame is None for o in (seen[2], seen[4]))


def test_the_oracle_passes_over_frames_without_ground_truth(frames):
    source = list(frames)
    source[3] = dataclasses.replace(frames[3], pose_gt=None)
    pipeline = Pipeline(load_config(overrides=["model.name=oracle"]), CPU)
    seen = []
    pipeline.run(source, seen.append)
    assert seen[3].status == NO_GT and pipeline.stats.frames_without_gt == 1
    assert len(pipeline.results) == 4 and pipeline.stats.skipped_frames == 0
    # Exact oracle on clean synthetic depth: the frames around the gap are still placed within 1 mm of GT.
    for r in pipeline.results:
        gt = next(f.pose_gt for f in frames if f.index == r.index)
        err = np.linalg.inv(gt) @ frames[0].pose_gt @ r.T_WC
        assert np.linalg.norm(err[:3, 3]) < 1e-3


def test_ctrl_c_before_the_first_frame_is_an_interrupt_with_nothing_written(tmp_path, monkeypatch):
    # Not the 'no frame has valid depth' error of a sequence without depth: the user stopped it, and the CLI
    # reports 'interrupted' (exit 130) for a KeyboardInterrupt.
    from pow3rmap.runner import run_sequence

    def interrupted(self, read):
        raise KeyboardInterrupt

    monkeypatch.setattr(Pipeline, "process", interrupted)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_sequence(load_config(None, ["model.name=sensor"]), seq=str(BUNDLED_SAMPLE), out=str(out))
    assert not out.exists() or not any(out.iterdir())
