"""pow3rmap/io/datasets/pingpong.py: a sequence played forward, then backward, as one sequence."""

import numpy as np
import pytest

from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.datasets.pingpong import PingPong
from pow3rmap.testing import BUNDLED_SAMPLE


def test_a_ping_pong_plays_forward_then_backward_with_increasing_indices_and_time():
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=4)
    pp = PingPong(seq, 2)
    assert len(pp) == 16 and pp.passes == 4
    assert [pp.source_position(p) for p in range(16)] == [0, 1, 2, 3, 3, 2, 1, 0] * 2
    frames = [read.frame for read in pp.reads()]
    assert [f.index for f in frames] == list(range(16))
    stamps = np.array([f.timestamp for f in frames])
    assert np.all(np.diff(stamps) > 0) and stamps[1] - stamps[0] == pytest.approx(pp.frame_interval)
    # The same images: position 5 replays the sequence's frame 2.
    assert np.array_equal(frames[5].depth, seq[2].depth) and "(pass 2)" in frames[5].name
    with pytest.raises(IndexError):
        pp.source_position(16)
    with pytest.raises(ValueError, match="round_trips"):
        PingPong(seq, 0)
