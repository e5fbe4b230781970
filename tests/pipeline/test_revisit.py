"""Revisits reuse the map (pow3rmap/pipeline/revisit.py): a camera that goes back over what it mapped tracks
against the keyframes there instead of making new ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.errors import ConfigError
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.datasets.pingpong import PingPong
from pow3rmap.pipeline import Pipeline
from pow3rmap.runner import sensor_noise_of
from pow3rmap.testing import BUNDLED_SAMPLE, SHARED_DATA

KITCHEN = SHARED_DATA / "7scenes_redkitchen_first500"


def _ping_pong(seq, round_trips: int, *overrides: str) -> tuple[Pipeline, PingPong, int]:
    frames = PingPong(seq, round_trips)
    # The sensor's noise model from the sequence's calibration, as `pow3rmap run` takes it (the sample's is noise-free).
    pipeline = Pipeline(sensor_noise_of(load_config(None, ["model.name=sensor", *overrides]), seq), torch.device("cpu"))
    after_first_pass = 0
    for read in frames.reads():
        pipeline.process(read)
        if read.position == len(seq) - 1:
            after_first_pass = len(pipeline.map)
    pipeline.finish()
    return pipeline, frames, after_first_pass


def _replay_distances(pipeline: Pipeline, frames: PingPong, n: int) -> np.ndarray:
    """(M,) metres between each replayed frame's camera centre and that of its first play."""
    P = np.stack(pipeline.poses())[:, :3, 3]
    return np.array([np.linalg.norm(P[p] - P[frames.source_position(p)]) for p in range(n, len(frames))])


def test_going_back_over_the_bundled_sample_makes_no_keyframe():
    # 40 frames forward, back, forward, back: the first pass makes 2 keyframes, and with revisits the three others
    # make none (measured: 2 at the end, 3 revisits); without, the backward passes make 3 more. A replayed frame
    # is tracked against the keyframes it was tracked against the first time: measured 0.9 mm from its first
    # pose at most (2.5 mm without revisits); 3 mm leaves room for the ICP's convergence on another CPU.
    seq = open_sequence(BUNDLED_SAMPLE)
    pipeline, frames, first = _ping_pong(seq, 2)
    assert first == 2 and len(pipeline.map) == first and pipeline.stats.revisits >= 1
    assert pipeline.stats.lost_frames == 0 and _replay_distances(pipeline, frames, len(seq)).max() < 0.003
    never, _, _ = _ping_pong(seq, 2, "keyframes.revisit=never")
    assert never.stats.revisits == 0 and len(never.map) > first


@pytest.mark.skipif(not KITCHEN.is_dir(), reason="../shared/data/7scenes_redkitchen_first500 is not present")
def test_a_kitchen_round_trip_at_stride_8_keeps_its_keyframes_and_its_accuracy():
    # 63 frames of the kitchen at stride 8 (~4 Hz of hand-held motion), forward and back: measured 20 keyframes after
    # the forward pass and 22 at the end with revisits (17 of them; 40 keyframes without), all-frame ATE 3.79 cm
    # (3.82 without; over two round trips 3.79 against 4.26, 22 against 79 keyframes). Bounds: at most 1.25× the
    # first pass's keyframes, ATE within 4.5 cm, nothing lost.
    seq = open_sequence(KITCHEN, stride=8)
    pipeline, frames, first = _ping_pong(seq, 1)
    assert len(pipeline.map) <= 1.25 * first and pipeline.stats.revisits >= 5 and pipeline.stats.lost_frames == 0
    P, G = np.stack(pipeline.poses())[:, :3, 3], frames.gt_poses[:, :3, 3]
    from pow3rmap.geometry.umeyama import umeyama

    R, t, _ = umeyama(P, G, with_scale=False)
    assert np.sqrt(np.mean(np.sum((P @ R.T + t - G) ** 2, axis=1))) < 0.045


def test_two_view_front_ends_do_not_reuse_keyframes_yet():
    with pytest.raises(ConfigError, match="keyframes.revisit: reuse needs the sensor front end"):
        Pipeline(load_config(None, ["model.name=oracle", "keyframes.revisit=reuse"]), torch.device("cpu"))
    assert not Pipeline(load_config(None, ["model.name=oracle"]), torch.device("cpu")).revisit.enabled
