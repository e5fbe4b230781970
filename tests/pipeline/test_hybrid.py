"""Hybrid mode (paper Sec. III-G): alternate frames tracked by ICP against the keyframe's canonical pointmap.

The oracle's two-view passes are exact, so the keyframes stay at the front end's sub-millimetre level;
the ICP frames carry ICP's own error on Kinect depth (fr1/rpy: fast hand-held rotation).
"""

import numpy as np
import pytest
import torch

from pow3rmap.cli import main
from pow3rmap.config import load_config
from pow3rmap.eval.trajectory import ape
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import Trajectory, read_tum
from pow3rmap.pipeline import Pipeline
from pow3rmap.geometry.lie import rigid_matrices
from pow3rmap.testing import SHARED_DATA
from pow3rmap.tracking import hybrid as hybrid_module
from pow3rmap.tracking.torch_icp import bilateral_filter

TUM = SHARED_DATA / "tum_fr1_rpy_first30"
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")


def _run(*sets):
    seq = open_sequence(TUM)
    pipeline = Pipeline(load_config(None, ["model.name=oracle", *sets]), torch.device("cpu"))
    for i in range(len(seq)):
        pipeline.step(seq[i])
    pipeline.finish()
    return pipeline


def _trajectory(pipeline, keyframes_only=False):
    res = pipeline.results
    if keyframes_only:
        kfs = list(pipeline.map)
        return Trajectory.from_matrices(np.array([k.timestamp for k in kfs]), rigid_matrices([k.T_WC for k in kfs]))
    return Trajectory.from_matrices(np.array([r.timestamp for r in res]), rigid_matrices(pipeline.poses()))


@pytest.fixture(scope="module")
def hybrid_run():
    """The hybrid run of fr1/rpy with the defaults (torch kernel; OpenCV's bilateral filter on the CPU)."""
    if not TUM.is_dir():
        pytest.skip("../shared/data/tum_fr1_rpy_first30 is not present")
    return _run("hybrid.enabled=true")


@needs_tum
def test_alternate_frames_are_tracked_by_icp_and_never_become_keyframes(hybrid_run):
    pipeline = hybrid_run
    counts = pipeline.hybrid.summary()
    icp = {r.index for r in pipeline.results if r.by_icp}
    # 30 frames: frame 0 starts the map, frames 2, 4, ..., 28 are ICP frames (14), the rest network passes.
    assert counts == {"icp_frames": 14, "icp_fallbacks": 0, "network_frames": 15}
    assert icp == set(range(2, 30, 2))
    assert not icp & {k.frame_index for k in pipeline.map}  # never keyframes
    assert not icp & {m.frame_index for m in pipeline.map.map_only}  # never add points
    gt = read_tum(TUM / "groundtruth.txt")
    # Keyframes come from exact passes: Sim3 ATE measured 0.10 mm (bound 3 mm as for the default mode).
    assert ape(gt, _trajectory(pipeline, keyframes_only=True), align="sim3", max_diff=0.02).rmse < 0.003
    # Every frame, SE3: the ICP frames' error on Kinect depth with the paper's settings (measured 2.05 cm
    # with the torch kernel, 1.97 cm with Open3D's; the sensor front end with these settings: 2.8 cm).
    assert ape(gt, _trajectory(pipeline), align="se3", max_diff=0.02).rmse < 0.03


@needs_tum
def test_the_torch_bilateral_filter_gives_the_opencv_run_within_a_tenth_of_a_millimetre(hybrid_run, monkeypatch):
    # On a GPU the normals' filter is the torch one (tracking/torch_icp.bilateral_filter), on the CPU OpenCV's;
    # forced here onto the CPU, the whole hybrid run must stay with the OpenCV run. The filters differ by ~1 µm
    # of depth, which moves the ICP frames by at most 0.013 mm and 0.0011° (measured; the network frames
    # by 0.0001 mm, through their motion prior). Bounds 0.1 mm and 0.01° per frame.
    monkeypatch.setattr(hybrid_module, "smooth_depth", lambda depth, diameter, sigma: bilateral_filter(
        torch.as_tensor(depth), diameter, sigma, diameter / 2.0 + 0.5))
    torch_run = _run("hybrid.enabled=true")
    assert torch_run.hybrid.summary() == hybrid_run.hybrid.summary()
    A, B = rigid_matrices(hybrid_run.poses()), rigid_matrices(torch_run.poses())
    dt = np.linalg.norm(A[:, :3, 3] - B[:, :3, 3], axis=1)
    cos = (np.einsum("nij,nij->n", A[:, :3, :3], B[:, :3, :3]) - 1.0) / 2.0  # trace(RaᵀRb) = Σ Ra∘Rb
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    assert dt.max() < 1e-4 and angle.max() < 0.01, (dt.max(), angle.max())


@needs_tum
def test_refused_icp_frames_fall_back_to_the_network_and_change_nothing():
    # An inlier floor above 100 % refuses every ICP result: each due frame takes its network pass, and
    # the run is then the default mode's, pose for pose.
    hybrid = _run("hybrid.enabled=true", "hybrid.icp.min_inlier_fraction=1.01", "hybrid.kernel=open3d")  # faster
    assert hybrid.hybrid.summary() == {"icp_frames": 0, "icp_fallbacks": 14, "network_frames": 29}
    default = _run()
    assert np.array_equal(np.stack(hybrid.poses()), np.stack(default.poses()))


def test_hybrid_without_a_network_is_rejected_at_start(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["-q", "run", "--model", "sensor", "--mode", "hybrid", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hybrid" in err[0] and "sensor" in err[0]
    assert not out.exists()
