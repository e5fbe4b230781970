"""Tests for pow3rmap.eval.geometry and pow3rmap.eval.plots: known-answer geometry metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pow3rmap.errors import Pow3rmapError
from pow3rmap.eval.geometry import (
    GeometryError,
    GeometryResult,
    align_points,
    build_reference,
    evaluate_geometry,
    read_cloud,
    write_cloud,
)
from pow3rmap.eval.plots import error_colours, plot_trajectories_topview
from pow3rmap.eval.trajectory import ape
from pow3rmap.frames import Frame
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import Trajectory
from pow3rmap.testing import BUNDLED_SAMPLE

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Two parallel square planes z = 0 (reference) and z = D (estimate), 1 m × 1 m regular grids
# with spacing H. The estimate grid is also shifted in-plane by at most H/2 per axis, so every
# point's nearest neighbour on the other plane is at a distance in [D, sqrt(D² + H²/2)]:
# the tolerance from the sampling density is sqrt(D² + H²/2) − D ≈ H²/(4D) (0.31 mm here).
H = 0.005
D = 0.02
PLANE_TOL = float(np.sqrt(D**2 + H**2 / 2) - D)


def _plane(offset_xy=(0.0, 0.0), z=0.0, h=H) -> np.ndarray:
    g = np.arange(0.0, 1.0 + h / 2, h)
    x, y = np.meshgrid(g + offset_xy[0], g + offset_xy[1], indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def _traj(positions) -> Trajectory:
    positions = np.asarray(positions, dtype=np.float64)
    n = len(positions)
    return Trajectory(np.arange(n) / 30.0, positions, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


# --------------------------------------------------------------------------------------------
# evaluate_geometry


def test_identical_clouds_give_zero_distances_and_fscore_one():
    pts = np.random.default_rng(1).uniform(-1, 1, (5000, 3))
    r = evaluate_geometry(pts, pts.copy())
    assert isinstance(r, GeometryResult)
    assert r.accuracy == r.completion == r.chamfer == r.chamfer_rmse == 0.0
    assert r.precision == r.recall == r.fscore == 1.0
    assert r.samples_est == r.samples_ref == 5000
    d = r.to_dict()
    assert set(d) == {
        "accuracy", "completion", "chamfer", "chamfer_rmse", "precision", "recall", "fscore",
        "threshold", "samples_est", "samples_ref",
    }
    assert all(type(v) in (int, float) for v in d.values())


def test_parallel_planes_offset_along_normal():
    ref = _plane()
    est = _plane(offset_xy=(0.4 * H, -0.3 * H), z=D)
    r = evaluate_geometry(est, ref, threshold=D + 0.005)
    assert r.accuracy == pytest.approx(D, abs=PLANE_TOL)
    assert r.completion == pytest.approx(D, abs=PLANE_TOL)
    assert D <= r.accuracy and D <= r.completion
    assert r.chamfer == pytest.approx((r.accuracy + r.completion) / 2)
    assert r.chamfer_rmse == pytest.approx(D, abs=PLANE_TOL)
    assert r.precision == r.recall == r.fscore == 1.0
    below = evaluate_geometry(est, ref, threshold=D - 0.005)
    assert below.precision == below.recall == below.fscore == 0.0
    assert below.accuracy == r.accuracy  # the threshold does not change the distances


def test_parallel_planes_aligned_grids_are_exact():
    r = evaluate_geometry(_plane(z=D), _plane())
    assert r.accuracy == pytest.approx(D, abs=1e-12)
    assert r.completion == pytest.approx(D, abs=1e-12)


def test_chamfer_rmse_definition():
    # est: one point at distance 3 from the single ref point; ref → est also 3 → rmse 3.
    # Asymmetric case: est {0, 2} vs ref {0}: d_est = [0, 2], d_ref = [0];
    # chamfer_rmse = sqrt((mean([0, 4]) + mean([0])) / 2) = 1.
    r = evaluate_geometry(np.array([[0.0, 0, 0], [2.0, 0, 0]]), np.zeros((1, 3)), threshold=1.0)
    assert r.accuracy == pytest.approx(1.0)
    assert r.completion == 0.0
    assert r.chamfer == pytest.approx(0.5)
    assert r.chamfer_rmse == pytest.approx(1.0)
    assert r.precision == 0.5 and r.recall == 1.0
    assert r.fscore == pytest.approx(2 * 0.5 / 1.5)


def test_subsampling_is_deterministic_for_a_seed():
    rng = np.random.default_rng(2)
    est = rng.uniform(0, 1, (20_000, 3))
    ref = rng.uniform(0, 1, (30_000, 3))
    a = evaluate_geometry(est, ref, samples=5000, seed=7)
    b = evaluate_geometry(est, ref, samples=5000, seed=7)
    c = evaluate_geometry(est, ref, samples=5000, seed=8)
    assert a == b
    assert a.samples_est == a.samples_ref == 5000
    assert a.accuracy != c.accuracy
    full = evaluate_geometry(est[:100], ref[:200], samples=5000)
    assert (full.samples_est, full.samples_ref) == (100, 200)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("which", ["est", "ref"])
def test_non_finite_cloud_raises(bad, which):
    pts = np.random.default_rng(3).uniform(0, 1, (100, 3))
    broken = pts.copy()
    broken[17, 1] = bad
    args = (broken, pts) if which == "est" else (pts, broken)
    with pytest.raises(GeometryError, match="NaN/inf"):
        evaluate_geometry(*args)


@pytest.mark.parametrize("which", ["est", "ref"])
def test_empty_cloud_raises(which):
    pts = np.ones((10, 3))
    empty = np.zeros((0, 3))
    args = (empty, pts) if which == "est" else (pts, empty)
    with pytest.raises(GeometryError, match="empty") as info:
        evaluate_geometry(*args)
    assert isinstance(info.value, Pow3rmapError)


def test_error_message_names_the_file():
    with pytest.raises(GeometryError) as info:
        evaluate_geometry(np.zeros((0, 3)), np.ones((3, 3)), est_path="map.ply")
    assert "map.ply" in str(info.value)


def test_wrong_shape_and_bad_parameters():
    with pytest.raises(GeometryError, match="shape"):
        evaluate_geometry(np.ones((4, 2)), np.ones((4, 3)))
    with pytest.raises(ValueError):
        evaluate_geometry(np.ones((4, 3)), np.ones((4, 3)), threshold=0.0)
    with pytest.raises(ValueError):
        evaluate_geometry(np.ones((4, 3)), np.ones((4, 3)), samples=0)


# --------------------------------------------------------------------------------------------
# align_points


def test_align_points_recovers_known_sim3():
    rng = np.random.default_rng(4)
    cloud = rng.uniform(-2, 2, (1000, 3))
    R = Rotation.from_rotvec([0.3, -0.8, 0.5]).as_matrix()
    s, t = 1.7, np.array([0.5, -1.2, 2.0])

    class _Sim3:
        rotation, translation, scale = R, t, s

    est = ((cloud - t) @ R) / s  # inverse of p -> s R p + t
    np.testing.assert_allclose(align_points(est, _Sim3()), cloud, atol=1e-12)
    assert align_points(est.astype(np.float32), _Sim3()).dtype == np.float32


def test_align_points_with_ape_sim3_result():
    rng = np.random.default_rng(5)
    gt_pos = np.cumsum(rng.normal(0, 0.05, (40, 3)), axis=0)
    R = Rotation.from_rotvec([-0.2, 0.4, 1.1]).as_matrix()
    s, t = 0.6, np.array([1.0, 2.0, -0.5])
    est_pos = ((gt_pos - t) @ R) / s
    result = ape(_traj(gt_pos), _traj(est_pos), align="sim3")
    np.testing.assert_allclose(align_points(est_pos, result), gt_pos, atol=1e-9)
    cloud = rng.uniform(-1, 1, (500, 3))
    np.testing.assert_allclose(align_points(((cloud - t) @ R) / s, result), cloud, atol=1e-9)


# --------------------------------------------------------------------------------------------
# build_reference


@pytest.fixture(scope="module")
def sample_sequence():
    if not BUNDLED_SAMPLE.is_dir():
        pytest.skip(f"bundled sample not found at {BUNDLED_SAMPLE}")
    return open_sequence(BUNDLED_SAMPLE, max_frames=5)


def test_build_reference_on_bundled_sample(sample_sequence):
    seq = sample_sequence
    points, colours = build_reference(seq, every=2)
    assert points.dtype == np.float32 and colours.dtype == np.uint8
    assert points.shape == colours.shape and points.shape[1] == 3
    frames = [seq[i] for i in (0, 2, 4)]
    counts = [int(((f.depth > 0) & (f.depth <= 4.0)).sum()) for f in frames]
    assert points.shape[0] == sum(counts) > 100_000  # about 3 × 512 × 384 valid pixels
    assert np.isfinite(points).all()
    # Back in each frame's camera: the depth is the room's 0.9–2.7 m range (max 2.722 m).
    start = 0
    for frame, n in zip(frames, counts):
        block = points[start : start + n].astype(np.float64)
        start += n
        T = frame.pose_gt
        X_c = (block - T[:3, 3]) @ T[:3, :3]
        assert X_c[:, 2].min() >= 0.9 and X_c[:, 2].max() <= 2.75
        np.testing.assert_allclose(np.sort(X_c[:, 2]), np.sort(frame.depth[frame.depth > 0]), atol=1e-5)
    # The same geometry seen from frames 0, 2 and 4: the clouds overlap within a few millimetres.
    r = evaluate_geometry(points[: counts[0]], points[counts[0] + counts[1] :], samples=50_000, threshold=0.01)
    assert r.accuracy < 0.01


def test_build_reference_depth_max_culls(sample_sequence):
    points, _ = build_reference(sample_sequence, every=4, depth_max=1.5)
    T = sample_sequence[0].pose_gt
    n0 = int(((sample_sequence[0].depth > 0) & (sample_sequence[0].depth <= 1.5)).sum())
    X_c = (points[:n0].astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    assert 0 < n0 < points.shape[0]
    assert X_c[:, 2].max() <= 1.5 + 1e-5


def test_build_reference_skips_frames_without_gt():
    seq10 = open_sequence(BUNDLED_SAMPLE, max_frames=10)  # GT for frames 0–4 only
    seq5 = open_sequence(BUNDLED_SAMPLE, max_frames=5)
    a, _ = build_reference(seq10, every=2)  # frames 6 and 8 have no GT
    b, _ = build_reference(seq5, every=2)
    np.testing.assert_array_equal(a, b)


def test_build_reference_without_any_gt_raises():
    depth = np.ones((4, 6), np.float32)
    frame = Frame(0, 0.0, np.zeros((4, 6, 3), np.uint8), depth, np.eye(3), None, "f.png")
    with pytest.raises(GeometryError, match="no GT pose"):
        build_reference([frame, frame, frame], every=1)


# --------------------------------------------------------------------------------------------
# read_cloud / write_cloud


def test_cloud_round_trip(tmp_path):
    pts = np.random.default_rng(6).uniform(-1, 1, (300, 3)).astype(np.float32)
    col = np.random.default_rng(7).integers(0, 256, (300, 3), dtype=np.uint8)
    path = tmp_path / "cloud.ply"
    write_cloud(path, pts, col)
    got, got_col = read_cloud(path)
    np.testing.assert_allclose(got, pts, atol=1e-6)
    np.testing.assert_array_equal(got_col, col)


def test_read_cloud_missing_empty_unreadable(tmp_path):
    with pytest.raises(GeometryError, match="does not exist") as info:
        read_cloud(tmp_path / "nope.ply")
    assert "nope.ply" in str(info.value)
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(GeometryError) as info:
        read_cloud(empty)
    assert "empty.ply" in str(info.value)
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"this is not a ply file\n\x00\x01\x02")
    with pytest.raises(GeometryError) as info:
        read_cloud(garbage)
    assert "garbage.ply" in str(info.value)
    no_points = tmp_path / "zero.ply"
    no_points.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                         "property float y\nproperty float z\nend_header\n")
    with pytest.raises(GeometryError) as info:
        read_cloud(no_points)
    assert "zero.ply" in str(info.value)


# --------------------------------------------------------------------------------------------
# plots


def test_error_colours_shape_dtype_and_monotone():
    ref = np.zeros((1, 3))
    dist = np.linspace(0.0, 0.15, 16)
    est = np.stack([dist, np.zeros(16), np.zeros(16)], axis=1)
    col = error_colours(est, ref, cap=0.10)
    assert col.shape == (16, 3) and col.dtype == np.uint8
    # viridis: luminance strictly increases with the error up to the cap, constant beyond it.
    lum = col.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    below = dist <= 0.10
    assert np.all(np.diff(lum[below]) > 0)
    assert np.all(col[dist >= 0.10] == col[-1])
    assert not np.array_equal(col[0], col[-1])


def test_error_colours_rejects_bad_input():
    with pytest.raises(GeometryError):
        error_colours(np.full((3, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        error_colours(np.zeros((3, 3)), np.zeros((3, 3)), cap=0.0)


@pytest.mark.parametrize("with_gt", [True, False])
def test_topview_png_written(tmp_path, with_gt):
    s = np.linspace(0, 2 * np.pi, 50)
    gt = _traj(np.stack([np.cos(s), 0.01 * s, np.sin(s)], axis=1))
    est = _traj(gt.positions + 0.02)
    path = tmp_path / "sub" / "traj.png"
    out = plot_trajectories_topview(gt if with_gt else None, est, path, title="top view")
    assert Path(out) == path
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == PNG_SIGNATURE
    assert [p.name for p in path.parent.iterdir()] == ["traj.png"]  # no temp file left behind


def test_topview_single_pose(tmp_path):
    path = tmp_path / "one.png"
    plot_trajectories_topview(None, _traj([[0.0, 0.0, 0.0]]), path)
    assert path.read_bytes()[:8] == PNG_SIGNATURE


def _positions_trajectory(P: np.ndarray):
    from pow3rmap.io.trajectory import Trajectory

    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3, 3] = P
    return Trajectory.from_matrices(np.arange(len(P)) / 30.0, T)


def test_alignment_problem_flags_positions_that_cannot_fix_a_rotation():
    from pow3rmap.eval.geometry import alignment_problem
    from pow3rmap.eval.trajectory import ape

    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 60)
    # A 1 m loop with 5 mm noise: spread across its main direction ~0.35 m >> 3 x ATE.
    loop = np.stack([np.cos(t), np.sin(t), 0 * t], 1) * 0.5
    gt, est = _positions_trajectory(loop), _positions_trajectory(loop + rng.normal(0, 0.005, loop.shape))
    assert alignment_problem(gt, est, ape(gt, est, align="sim3")) == ""
    # A 10 cm line with 1 mm wobble and 5 mm noise: the rotation about the line is not determined.
    line = np.stack([t / 60, 0.001 * np.sin(5 * t), 0 * t], 1)
    gt, est = _positions_trajectory(line), _positions_trajectory(line + rng.normal(0, 0.005, line.shape))
    msg = alignment_problem(gt, est, ape(gt, est, align="sim3"))
    assert "cannot align the map" in msg and "mm" in msg
