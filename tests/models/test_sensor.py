"""The sensor predictor's keyframe pointmap keeps the depth, not its back-projection (issue 38): what it gives is
what a stored pointmap held, bit for bit, and what it holds is the frame's own depth and colour."""

from __future__ import annotations

import numpy as np
import torch

from pow3rmap.frames import Frame
from pow3rmap.geometry.camera import backproject_depth
from pow3rmap.models.sensor import SensorPredictor
from pow3rmap.geometry.depth_pointmap import DepthPointmap


def _frame() -> Frame:
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 6.0, (24, 32)).astype(np.float32)
    depth[rng.random((24, 32)) < 0.2] = 0  # holes
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    rgb = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    return Frame(index=0, timestamp=0.0, rgb=rgb, depth=depth, K=K)


def test_a_sensor_keyframe_gives_its_back_projection_and_holds_only_its_frame():
    frame = _frame()
    pm = SensorPredictor(torch.device("cpu"), depth_max=5.0).keyframe_pointmap(frame)
    assert isinstance(pm, DepthPointmap)
    depth = torch.from_numpy(frame.depth)
    assert torch.equal(pm.X, backproject_depth(depth, torch.from_numpy(frame.K).float()))  # bit for bit
    assert torch.equal(pm.C, ((depth > 0) & (depth <= 5.0)).float())  # beyond depth_max: no confidence
    assert pm.X.shape == (24, 32, 3) and pm.C.dtype == torch.float32
    held = pm.held()
    assert [t.data_ptr() for t in held] == [depth.data_ptr(), torch.from_numpy(frame.rgb).data_ptr()]
    assert sum(t.nbytes for t in held) == frame.depth.nbytes + frame.rgb.nbytes  # 7 B a pixel, the frame's own
