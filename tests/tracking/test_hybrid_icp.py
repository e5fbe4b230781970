"""The hybrid mode's ICP frames (tracking/hybrid.py): host reads of a steady-state frame, and where the normals'
bilateral filter runs. Frames: the bundled ICL-NUIM sample (always present)."""

import cv2
import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.geometry.camera import backproject_depth
from pow3rmap.io.datasets import open_sequence
from pow3rmap.mapping.keyframes import Keyframe
from pow3rmap.testing import BUNDLED_SAMPLE, CUDA, DEVICES, count_host_reads
from pow3rmap.tracking.hybrid import HybridIcp, smooth_depth
from pow3rmap.types import Pointmap


def _keyframe(frame, device):
    depth = torch.from_numpy(frame.depth).to(device)
    X = backproject_depth(depth, torch.as_tensor(frame.K, dtype=torch.float32, device=device))
    pm = Pointmap(X.float(), (depth > 0).float(), torch.from_numpy(frame.rgb).to(device))
    return Keyframe(frame.index, frame.timestamp, np.eye(4), frame.K, pm, frame)


@pytest.mark.parametrize("device", DEVICES)
def test_a_steady_state_icp_frame_reads_the_device_once(device):
    # Once the keyframe's target pyramid is cached, an ICP frame is: upload the depth, filter it, build
    # its pyramid, 13 Gauss-Newton steps, one read of the verdict (issue 19: <= 2 per tracked frame).
    seq = open_sequence(BUNDLED_SAMPLE)
    icp = HybridIcp(load_config(None, ["model.name=oracle", "hybrid.enabled=true"]).hybrid, torch.device(device))
    keyframe = _keyframe(seq[0], device)
    assert icp.track(seq[1], keyframe, np.eye(4)).ok  # builds and caches the target
    with count_host_reads() as reads:
        r = icp.track(seq[2], keyframe, np.eye(4))
    assert r.ok and r.inlier_fraction > 0.5
    assert reads.total() <= 1, dict(reads)


def test_on_the_cpu_the_filter_is_opencv_bit_for_bit():
    # CPU runs keep their bytes: the host array and a CPU tensor both go to cv2.bilateralFilter.
    d = open_sequence(BUNDLED_SAMPLE)[0].depth
    ref = cv2.bilateralFilter(d, 5, 0.05, 3.0)
    assert np.array_equal(smooth_depth(d, 5, 0.05).numpy(), ref)
    assert np.array_equal(smooth_depth(torch.from_numpy(d), 5, 0.05).numpy(), ref)


@CUDA
def test_on_a_gpu_the_filter_runs_there_within_micrometres_of_opencv():
    # The bounds of tests/tracking/test_torch_icp.py (OpenCV's tabulated weights): median 1 µm, max 10 µm.
    d = open_sequence(BUNDLED_SAMPLE)[0].depth
    out = smooth_depth(torch.from_numpy(d).to("cuda"), 5, 0.05)
    assert out.device.type == "cuda"
    err = np.abs(out.cpu().numpy() - cv2.bilateralFilter(d, 5, 0.05, 3.0))
    assert np.median(err) < 1e-6 and err.max() < 1e-5
