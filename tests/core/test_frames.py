"""`Frame.on`: a frame's images uploaded once per device, and never shared with a replaced frame."""

import dataclasses

import numpy as np
import torch

from pow3rmap.testing import synthetic_frames

CPU = torch.device("cpu")


def test_uploads_are_made_once_and_hold_the_frames_values():
    frame = synthetic_frames(1)[0]
    first = frame.on(CPU)
    assert frame.on(CPU) is first  # every consumer of the frame shares one upload
    assert np.array_equal(first.depth.numpy(), frame.depth) and np.array_equal(first.rgb.numpy(), frame.rgb)
    assert first.K.dtype == torch.float64 and np.array_equal(first.K.numpy(), frame.K)


def test_a_replaced_frame_uploads_its_own_images():
    frame = synthetic_frames(1)[0]
    frame.on(CPU)
    holes = dataclasses.replace(frame, depth=np.zeros_like(frame.depth))
    assert float(holes.on(CPU).depth.abs().sum()) == 0.0  # not the original frame's cached depth
