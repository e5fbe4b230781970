"""Map-only keyframes (paper Sec. III-F) densify the map and never change the trajectory."""

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.mapping.store import MAP_ONLY, MapSnapshot
from pow3rmap.testing import BUNDLED_SAMPLE, SHARED_DATA

TUM = SHARED_DATA / "tum_fr1_rpy_first30"


def _run(out, *sets, seq=TUM, model="oracle"):
    args = ["-q", "run", str(seq), "--model", model, "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    return MapSnapshot.load(out / "map.npz")


@pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
def test_trajectories_identical_with_and_without_map_only_keyframes(tmp_path):
    with_mo = _run(tmp_path / "with", "keyframes.map_only=true")
    without = _run(tmp_path / "without", "keyframes.map_only=false")
    for name in ("trajectory.txt", "keyframes.txt"):
        assert (tmp_path / "with" / name).read_bytes() == (tmp_path / "without" / name).read_bytes(), name
    extra = with_mo.kind == MAP_ONLY
    assert extra.sum() >= 1 and not (without.kind == MAP_ONLY).any()
    # Their world pose is recomposed from the keyframe's final pose.
    for i in np.flatnonzero(extra):
        assert np.allclose(with_mo.T_WC[i], with_mo.T_WC[with_mo.parent[i]] @ with_mo.T_parent[i])
    # At least 5 input frames between two of them (frame indices of consecutive map-only entries).
    assert np.all(np.diff(with_mo.frame_index[extra]) >= 5)
    # They add points to the map: the union under one threshold is larger.
    n_with = len(with_mo.world_points(conf_threshold=0.5, depth_max=10)[0])
    n_without = len(without.world_points(conf_threshold=0.5, depth_max=10)[0])
    assert n_with > n_without


@pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
def test_map_only_cap(tmp_path):
    snap = _run(tmp_path / "capped", "keyframes.map_only_max=1")
    assert (snap.kind == MAP_ONLY).sum() == 1


# -- the sensor front end's map-only frames --------------------------------------------------------------

ICL100 = SHARED_DATA / "icl_nuim_livingroom1_clean_first100"


def _clean_reference(seq_dir, log_name: str, every: int) -> np.ndarray:
    """Clean depth of every ``every``-th frame at the poses of a .log trajectory, in the first frame's camera
    (the run's world frame), so the map needs no alignment: its gauge is the same first frame."""
    import dataclasses

    from pow3rmap.eval.geometry import build_reference
    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.io.trajectory import read_open3d_log_matrices

    calib = None if (seq_dir / "calibration.yaml").is_file() else PRESET_DIR / "calib" / "augmented_icl_nuim.yaml"
    seq = open_sequence(seq_dir, format="icl", calib=calib)
    _, poses = read_open3d_log_matrices(seq_dir / log_name)
    T0_inv = np.linalg.inv(poses[0])
    frames = [dataclasses.replace(seq[i], pose_gt=T0_inv @ poses[seq[i].index]) for i in range(0, len(seq), every)]
    return build_reference(frames, every=1, depth_max=10.0)[0]  # clean depth: nothing to cull (ICL ends at 2.7 m)


def _completion(run_dir, reference) -> float:
    from pow3rmap.eval.geometry import evaluate_geometry, read_cloud

    return evaluate_geometry(read_cloud(run_dir / "pointcloud.ply")[0], reference).completion


def _sensor_run(out, seq, *sets):
    args = ["-q", "run", str(seq), "--out", str(out)]
    if seq == ICL100:
        args += ["--calib", str(PRESET_DIR / "calib" / "augmented_icl_nuim.yaml")]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    return MapSnapshot.load(out / "map.npz")


def test_sensor_runs_of_the_bundled_demo_keep_map_only_frames_that_complete_the_map(tmp_path):
    # The bundled 40 clean frames make 2 keyframes; frames that see what their keyframe does not (ICP overlap
    # 0.75-0.9) are kept for the map, one every 5 frames at most.
    with_mo = _sensor_run(tmp_path / "with", BUNDLED_SAMPLE)
    without = _sensor_run(tmp_path / "without", BUNDLED_SAMPLE, "keyframes.map_only=false")
    # The map only: the trajectory is the same, byte for byte (runs are deterministic on the CPU).
    for name in ("trajectory.txt", "keyframes.txt"):
        assert (tmp_path / "with" / name).read_bytes() == (tmp_path / "without" / name).read_bytes(), name
    # Two (three before map-only candidates that an earlier entry already sees were culled: keyframes.map_only_seen).
    assert (with_mo.kind == MAP_ONLY).sum() >= 2 and not (without.kind == MAP_ONLY).any()
    reference = _clean_reference(BUNDLED_SAMPLE, "reference_open3d_estimate.log", every=4)
    c_with, c_without = _completion(tmp_path / "with", reference), _completion(tmp_path / "without", reference)
    # Measured 4.4 → 4.1 mm (6 %, with two map-only entries as with three): the two keyframes already see most of
    # this short clip; 2 % leaves room for the subsampling of the two clouds.
    assert c_with < 0.98 * c_without


@pytest.mark.skipif(not ICL100.is_dir(), reason="../shared/data/icl_nuim_livingroom1_clean_first100 is not present")
def test_sensor_map_only_frames_cover_a_fast_clean_sweep(tmp_path):
    # 100 frames of clean ICL-NUIM depth, 2.4 cm per frame: 2 keyframes. Measured completion against the clean
    # depth of every 5th frame: 19.9 mm from the keyframes alone, 4.4 mm with the map-only frames (the issue's
    # goal is 6 mm; Chamfer 12.3 → 5.0 mm, goal 7 mm).
    _sensor_run(tmp_path / "with", ICL100)
    _sensor_run(tmp_path / "without", ICL100, "keyframes.map_only=false")
    reference = _clean_reference(ICL100, "trajectory_open3d_estimated_211.log", every=5)
    c_with, c_without = _completion(tmp_path / "with", reference), _completion(tmp_path / "without", reference)
    print("C", c_with, c_without); assert c_with < 0.006 and c_with < 0.5 * c_without
