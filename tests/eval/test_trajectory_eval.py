"""Tests for pow3rmap.eval.trajectory: association, Umeyama and APE, checked against evo 1.38.

The parity tests perturb the real TUM fr1/rpy ground truth (subsampling, stamp jitter, noise, a
random Sim(3), dropped poses), write the estimate to a file and compare our numbers with evo's
Python API and with the ``evo_ape`` executable on the very same files.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pow3rmap.errors import TrajectoryError
from pow3rmap.eval.trajectory import ApeResult, ape, associate, umeyama
from pow3rmap.io.trajectory import Trajectory, read_tum, write_tum
from pow3rmap.testing import SHARED_DATA

DATA = SHARED_DATA
TUM_GT = DATA / "tum_fr1_rpy_first30" / "groundtruth.txt"
needs_data = pytest.mark.skipif(not TUM_GT.is_file(), reason=f"shared test data not found at {DATA}")

ALIGN_FLAGS = {"sim3": ["-as"], "se3": ["-a"], "none": []}


def _traj(stamps, positions=None) -> Trajectory:
    stamps = np.asarray(stamps, dtype=np.float64)
    n = stamps.size
    if positions is None:
        positions = np.zeros((n, 3))
    return Trajectory(stamps, positions, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


def _perturb(gt: Trajectory, seed: int, step: int, jitter: float, shuffle: bool = False) -> Trajectory:
    """Estimate from GT: every `step`-th pose, ~10% dropped, stamp jitter in ±`jitter` s,
    3 cm noise, then a random Sim(3) with scale in [0.5, 2]."""
    rng = np.random.default_rng(seed)
    keep = np.arange(0, len(gt), step)
    keep = keep[rng.random(keep.size) > 0.1]
    stamps = gt.stamps[keep] + rng.uniform(-jitter, jitter, keep.size)
    noisy = gt.positions[keep] + rng.normal(0.0, 0.03, (keep.size, 3))
    R = Rotation.random(random_state=seed)
    s = rng.uniform(0.5, 2.0)
    t = rng.normal(0.0, 2.0, 3)
    positions = s * R.apply(noisy) + t
    quats = (R * Rotation.from_quat(gt.quats_xyzw[keep])).as_quat()
    if shuffle:
        order = rng.permutation(keep.size)
        stamps, positions, quats = stamps[order], positions[order], quats[order]
    return Trajectory(stamps, positions, quats)


# Each scenario returns (reference file, estimate file, offset passed to ape/evo).
def _scenario(name: str, seed: int, tmp_path: Path) -> tuple[Path, Path, float]:
    gt = read_tum(TUM_GT)
    ref_path = TUM_GT
    offset = 0.0
    if name == "sparse-est":  # the estimate is shorter and drives the association
        est = _perturb(gt, seed, step=3, jitter=0.0049)
    elif name == "dense-est":  # the reference is shorter and drives it
        ref_path = tmp_path / "ref_sparse.txt"
        write_tum(ref_path, gt.select(np.arange(0, len(gt), 4)))
        est = _perturb(gt, seed, step=1, jitter=0.0049)
    elif name == "offset":  # estimate clock 0.25 s ahead, corrected with offset = -0.25
        est = _perturb(gt, seed, step=3, jitter=0.004)
        est = Trajectory(est.stamps + 0.25, est.positions, est.quats_xyzw)
        offset = -0.25
    elif name == "unsorted-dense-est":  # the longer (partner) stamps unsorted: linear search path
        ref_path = tmp_path / "ref_sparse.txt"
        write_tum(ref_path, gt.select(np.arange(0, len(gt), 5)))
        est = _perturb(gt, seed, step=1, jitter=0.0049, shuffle=True)
    else:
        raise AssertionError(name)
    est_path = tmp_path / "est.txt"
    write_tum(est_path, est)
    return ref_path, est_path, offset


def _evo_api_ape(ref_path: Path, est_path: Path, align: str, offset: float) -> dict:
    """Run evo's own pipeline (as evo_ape does) on two TUM files."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(ref_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01, offset_2=offset)
    scale = 1.0
    if align != "none":
        _, _, scale = est.align(ref, correct_scale=align == "sim3")
    metric = metrics.APE(metrics.PoseRelation.translation_part)
    metric.process_data((ref, est))
    stats = metric.get_all_statistics()
    pairs = {"matched": ref.num_poses, "ref_stamps": ref.timestamps, "est_stamps": est.timestamps}
    return stats | pairs | {"scale": scale}


def _assert_stats_match(ours: ApeResult, theirs: dict, tol: float) -> None:
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(ours, key) == pytest.approx(theirs[key], abs=tol), key
    assert ours.sse == pytest.approx(theirs["sse"], rel=1e-9, abs=tol)


# ----------------------------------------------------------------------------- parity with evo


@needs_data
@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
@pytest.mark.parametrize("scenario", ["sparse-est", "dense-est", "offset", "unsorted-dense-est"])
@pytest.mark.parametrize("seed", [0, 1])
def test_ape_matches_evo_api(tmp_path, scenario, seed, align):
    pytest.importorskip("evo", reason="evo is needed for the parity tests")
    ref_path, est_path, offset = _scenario(scenario, seed, tmp_path)
    ref, est = read_tum(ref_path), read_tum(est_path)

    ref_idx, est_idx = associate(ref, est, offset=offset)
    result = ape(ref, est, align=align, offset=offset)
    theirs = _evo_api_ape(ref_path, est_path, align, offset)

    # Same pairs, in the same order, down to the bit of every stamp.
    assert result.matched == theirs["matched"] == ref_idx.size
    np.testing.assert_array_equal(ref.stamps[ref_idx], theirs["ref_stamps"])
    np.testing.assert_array_equal(est.stamps[est_idx], theirs["est_stamps"])
    assert result.rmse == pytest.approx(theirs["rmse"], abs=1e-6)
    _assert_stats_match(result, theirs, tol=1e-9)
    assert result.scale == pytest.approx(theirs["scale"], rel=1e-9)
    if align == "none":
        assert result.rmse > 0.5  # the random Sim(3) is not undone
    else:
        assert result.rmse < 0.1


@needs_data
@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
def test_ape_matches_evo_ape_executable(tmp_path, align):
    exe = shutil.which("evo_ape")
    if exe is None:
        pytest.skip("the evo_ape executable is not installed")
    ref_path, est_path, _ = _scenario("sparse-est", 7, tmp_path)
    out = tmp_path / "res.zip"
    # A private HOME: evo keeps user settings in ~/.evo, which must not change the result.
    env = os.environ | {"HOME": str(tmp_path), "MPLBACKEND": "Agg"}
    cmd = [exe, "tum", str(ref_path), str(est_path), *ALIGN_FLAGS[align], "--save_results", str(out), "--no_warnings"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    with zipfile.ZipFile(out) as z:
        stats = json.loads(z.read("stats.json"))
        errors = np.load(io.BytesIO(z.read("error_array.npy")))
        stamps = np.load(io.BytesIO(z.read("timestamps.npy")))
        sim3 = np.load(io.BytesIO(z.read("alignment_transformation_sim3.npy"))) if align != "none" else None

    ref, est = read_tum(ref_path), read_tum(est_path)
    result = ape(ref, est, align=align)
    _, est_idx = associate(ref, est)
    assert result.matched == errors.size
    np.testing.assert_array_equal(est.stamps[est_idx], stamps)
    np.testing.assert_allclose(result.errors, errors, rtol=0, atol=1e-9)
    assert result.rmse == pytest.approx(stats["rmse"], abs=1e-6)
    _assert_stats_match(result, stats, tol=1e-9)
    if sim3 is not None:
        assert result.scale == pytest.approx(np.cbrt(np.linalg.det(sim3[:3, :3])), rel=1e-9)
        np.testing.assert_allclose(sim3[:3, :3], result.scale * result.rotation, atol=1e-9)
        np.testing.assert_allclose(sim3[:3, 3], result.translation, atol=1e-9)


# ----------------------------------------------------------------------------- association


def test_associate_ties_pick_the_earlier_stamp():
    ref = _traj([0.0, 0.5, 1.0, 1.5])
    est = _traj([0.25, 1.25])  # exactly half-way, in binary-exact numbers
    ref_idx, est_idx = associate(ref, est, max_diff=0.25)
    np.testing.assert_array_equal(ref_idx, [0, 2])
    np.testing.assert_array_equal(est_idx, [0, 1])


def test_associate_max_diff_is_inclusive_and_pairs_may_repeat():
    ref = _traj([0.0, 10.0, 20.0])
    est = _traj([0.25, -0.25, 9.0])  # shorter → drives; unsorted driver is fine
    ref_idx, est_idx = associate(ref, est, max_diff=0.25)
    np.testing.assert_array_equal(est_idx, [0, 1])
    np.testing.assert_array_equal(ref_idx, [0, 0])  # the same reference pose, twice


def test_associate_shorter_trajectory_drives():
    dense = _traj(np.arange(0.0, 1.0, 0.01))
    sparse = _traj([0.003, 0.5049, 0.9])
    # Sparse estimate: every estimate pose looks for its nearest reference stamp.
    ref_idx, est_idx = associate(dense, sparse)
    np.testing.assert_array_equal(est_idx, [0, 1, 2])
    np.testing.assert_array_equal(ref_idx, [0, 50, 90])
    # Sparse reference: the roles swap, the output order follows the reference.
    ref_idx, est_idx = associate(sparse, dense)
    np.testing.assert_array_equal(ref_idx, [0, 1, 2])
    np.testing.assert_array_equal(est_idx, [0, 50, 90])


def test_associate_equal_lengths_estimate_drives():
    ref = _traj([0.0, 0.01, 0.02])
    est = _traj([0.004, 0.0051, 0.5])
    ref_idx, est_idx = associate(ref, est)
    # est 0 → ref 0; est 1 → ref 1 (nearer); est 2 matches nothing.
    np.testing.assert_array_equal(est_idx, [0, 1])
    np.testing.assert_array_equal(ref_idx, [0, 1])


def test_associate_offset_is_added_to_the_estimate():
    ref = _traj([10.0, 11.0, 12.0])
    est = _traj([0.0, 1.0])
    ref_idx, est_idx = associate(ref, est, offset=10.0)
    np.testing.assert_array_equal(ref_idx, [0, 1])
    np.testing.assert_array_equal(est_idx, [0, 1])
    ref_idx, est_idx = associate(est, ref, offset=-10.0)  # also when the other one drives
    np.testing.assert_array_equal(ref_idx, [0, 1])
    np.testing.assert_array_equal(est_idx, [0, 1])


def test_associate_matches_evo_matching_on_random_stamps():
    sync = pytest.importorskip("evo.core.sync", reason="evo is needed for the parity tests")
    rng = np.random.default_rng(3)
    for trial in range(20):
        long_stamps = np.sort(rng.integers(0, 400, 150)) * 0.005  # duplicates and exact ties
        short_stamps = rng.integers(0, 400, 60) * 0.005 + rng.choice([0, 0.0025, 0.01], 60)
        if trial % 2:
            long_stamps = rng.permutation(long_stamps)
        ref_idx, est_idx = associate(_traj(long_stamps), _traj(short_stamps))
        evo_short, evo_long = sync.matching_time_indices(short_stamps, long_stamps, 0.01, 0.0)
        np.testing.assert_array_equal(est_idx, evo_short)
        np.testing.assert_array_equal(ref_idx, evo_long)


def test_associate_without_overlap_reports_both_time_spans():
    ref = _traj([100.0, 101.0, 102.0])
    est = _traj([0.0, 1.0])
    with pytest.raises(TrajectoryError, match="no matching timestamps") as info:
        associate(ref, est, ref_path="gt.txt", est_path="est.txt")
    message = str(info.value)
    assert "[100.000000, 102.000000]" in message and "[0.000000, 1.000000]" in message
    assert "gt.txt" in message and "est.txt" in message
    with pytest.raises(ValueError):
        associate(ref, est, max_diff=-1.0)


# ----------------------------------------------------------------------------- Umeyama


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(50, 3))
    R_true = Rotation.random(random_state=4).as_matrix()
    t_true = np.array([1.0, -2.0, 0.5])
    dst = 1.7 * src @ R_true.T + t_true
    R, t, s = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-12)
    assert s == pytest.approx(1.7, rel=1e-12)
    R, t, s = umeyama(src, dst, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(R, R_true, atol=1e-12)


def test_umeyama_reflection_gives_a_rotation_like_evo():
    geometry = pytest.importorskip("evo.core.geometry", reason="evo is needed for the parity tests")
    rng = np.random.default_rng(5)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0]) + rng.normal(0, 0.01, (30, 3))  # a mirror image
    for with_scale in (True, False):
        R, t, s = umeyama(src, dst, with_scale)
        assert np.linalg.det(R) == pytest.approx(1.0)
        R_evo, t_evo, s_evo = geometry.umeyama_alignment(src.T, dst.T, with_scale)
        np.testing.assert_allclose(R, R_evo, atol=1e-12)
        np.testing.assert_allclose(t, t_evo, atol=1e-12)
        assert s == pytest.approx(s_evo, rel=1e-12)


@pytest.mark.parametrize(
    "src",
    [
        np.array([[0.0, 0, 0], [1, 2, 3]]),  # fewer than 3 points
        np.tile([1.0, 2.0, 3.0], (10, 1)),  # all identical
        np.outer(np.linspace(0, 5, 20), [0.3, -1.0, 2.0]) + [1.0, 2.0, 3.0],  # collinear
    ],
    ids=["two-points", "identical", "collinear"],
)
def test_umeyama_degenerate_input(src):
    with pytest.raises(TrajectoryError, match="at least 3|identical or collinear"):
        umeyama(src, src + 1.0, with_scale=True)


def test_ape_degenerate_alignment_and_no_alignment():
    stamps = np.arange(10) * 0.1
    line = np.outer(np.arange(10.0), [1.0, 0.0, 0.0])  # a straight-line trajectory
    ref, est = _traj(stamps, line), _traj(stamps, line + [0.0, 0.1, 0.0])
    with pytest.raises(TrajectoryError, match="collinear"):
        ape(ref, est, align="se3")
    result = ape(ref, est, align="none")  # no rotation to determine: still fine
    assert result.rmse == pytest.approx(0.1) and result.matched == 10


# ----------------------------------------------------------------------------- result object


def test_ape_result_to_dict_is_json_serialisable():
    rng = np.random.default_rng(6)
    stamps = np.arange(20) * 0.1
    positions = rng.normal(size=(20, 3))
    result = ape(_traj(stamps, positions), _traj(stamps + 0.001, 2.0 * positions + 1.0), align="sim3")
    assert result.scale == pytest.approx(0.5)
    assert result.rmse == pytest.approx(0.0, abs=1e-12)
    d = json.loads(json.dumps(result.to_dict()))
    assert set(d) == {"align", "matched", "rmse", "mean", "median", "std", "min", "max", "sse", "scale"}
    assert d["align"] == "sim3" and d["matched"] == 20
    assert result.rotation.shape == (3, 3) and result.translation.shape == (3,)
    none = ape(_traj(stamps, positions), _traj(stamps, positions + [0.0, 0.0, 0.3]), align="none")
    assert none.scale == 1.0 and none.rmse == pytest.approx(0.3)
    np.testing.assert_array_equal(none.rotation, np.eye(3))
    with pytest.raises(ValueError, match="align"):
        ape(_traj(stamps, positions), _traj(stamps, positions), align="sim2")
