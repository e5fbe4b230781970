"""`pow3rmap eval reference` and `pow3rmap eval geometry` on a real run of the bundled sample."""

import json

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.testing import BUNDLED_SAMPLE

LOW_NOISE_TRACKING = ["--set", "icp.source_stride=1", "--set", "icp.converged=0"]


@pytest.fixture(scope="module")
def run_and_reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("geo")
    run = tmp / "run"
    # These tests measure the geometry tool. Its alignment from 5 GT poses on a 3.5 cm line leaves the rotation
    # about that line to the tracking noise, which it amplifies about 100-fold at the map (0.06 mm of noise: a
    # 1.06 cm Chamfer; the default icp.source_stride's 0.11 mm: 5.6 cm). So the run tracks with every pixel and
    # iteration, which keeps that noise at its floor on clean synthetic depth.
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(run), "--max-frames", "5",
                 *LOW_NOISE_TRACKING]) == 0
    ref = tmp / "ref.ply"
    # GT exists for frames 0-4 only; every 2nd of them. Clean synthetic depth = exact geometry.
    assert main(["-q", "eval", "reference", str(BUNDLED_SAMPLE), "--out", str(ref), "--every", "2"]) == 0
    return run, ref


def test_sensor_map_matches_the_clean_depth_reference(run_and_reference, tmp_path, capsys):
    run, ref = run_and_reference
    capsys.readouterr()
    args = ["eval", "geometry", "--est", str(run / "pointcloud.ply"), "--ref", str(ref), "--est-traj",
            str(run / "trajectory.txt"), "--gt-traj", str(BUNDLED_SAMPLE / "trajectory.log"), "--json",
            "--error-cloud", str(tmp_path / "err.ply"), "--topview", str(tmp_path / "top.png")]
    assert main(args) == 0
    d = json.loads(capsys.readouterr().out)
    # The map is the same clean depth at poses within 0.1 mm of GT, voxel-downsampled at 1 cm, against a
    # 200k-point subsample of the 580k-point reference: nearest-neighbour distances are set by those two
    # samplings (about half a voxel each way), so the Chamfer distance must stay below 1.5 cm (measured
    # 1.06 cm) and almost every point is within 5 cm (F-score > 0.99).
    assert d["chamfer"] < 0.015 and d["fscore"] > 0.99
    assert abs(d["alignment_scale"] - 1) < 0.01  # metric map, metric GT
    assert (tmp_path / "err.ply").stat().st_size > 0
    assert (tmp_path / "top.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_shifted_map_is_measured_at_its_shift(run_and_reference, tmp_path, capsys):
    import open3d as o3d

    run, ref = run_and_reference
    pcd = o3d.t.io.read_point_cloud(str(ref))
    pts = pcd.point.positions.numpy() + np.array([0.0, 0.0, 0.10], np.float32)  # 10 cm off
    shifted = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
    o3d.t.io.write_point_cloud(str(tmp_path / "shifted.ply"), shifted)
    capsys.readouterr()
    assert main(["eval", "geometry", "--est", str(tmp_path / "shifted.ply"), "--ref", str(ref), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    # A rigid 10 cm shift of the reference itself: surfaces are not all perpendicular to z, so the NN
    # distance is at most 10 cm and well above the 5 cm threshold for most of the room's points.
    assert 0.02 < d["accuracy"] <= 0.1001 and d["fscore"] < 0.9


@pytest.mark.parametrize("case", ["missing", "traj_alone"])
def test_bad_geometry_input_is_one_line(run_and_reference, tmp_path, capsys, case):
    run, ref = run_and_reference
    args = ["eval", "geometry", "--ref", str(ref)]
    if case == "missing":
        args += ["--est", str(tmp_path / "nope.ply")]
    else:
        args += ["--est", str(run / "pointcloud.ply"), "--est-traj", str(run / "trajectory.txt")]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pow3rmap: error:") and "\n" not in err


def test_reference_without_gt_is_an_error(tmp_path, capsys):
    seq = tmp_path / "seq"
    import shutil

    shutil.copytree(BUNDLED_SAMPLE, seq)
    (seq / "trajectory.log").unlink()
    assert main(["eval", "reference", str(seq), "--out", str(tmp_path / "r.ply")]) == 2
    assert not (tmp_path / "r.ply").exists()


def test_align_se3_undoes_a_known_rigid_offset_and_none_does_not(run_and_reference, tmp_path, capsys):
    # The run's map and trajectory moved together by a known rigid motion (40° about a tilted axis, 1.5 m):
    # --align se3 must find that motion from the trajectories (scale exactly 1) and score the map as at the
    # GT pose, within 1 mm of the Chamfer of the unmoved map with se3; --align none leaves it 1.5 m away.
    from scipy.spatial.transform import Rotation

    from pow3rmap.eval.geometry import read_cloud, write_cloud
    from pow3rmap.io.trajectory import Trajectory, read_trajectory, write_tum

    run, ref = run_and_reference
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec(np.deg2rad(40) * np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])).as_matrix()
    G[:3, 3] = [1.0, -0.5, 1.0]
    points, colours = read_cloud(run / "pointcloud.ply")
    write_cloud(tmp_path / "moved.ply", points @ G[:3, :3].T + G[:3, 3], colours)
    traj = read_trajectory(run / "trajectory.txt")
    write_tum(tmp_path / "moved.txt", Trajectory.from_matrices(traj.stamps, G @ traj.matrices()))

    def chamfer(cloud, est_traj, align):
        capsys.readouterr()
        assert main(["eval", "geometry", "--est", str(cloud), "--ref", str(ref), "--est-traj", str(est_traj),
                     "--gt-traj", str(BUNDLED_SAMPLE / "trajectory.log"), "--align", align, "--json"]) == 0
        return json.loads(capsys.readouterr().out)

    unmoved = chamfer(run / "pointcloud.ply", run / "trajectory.txt", "se3")
    moved = chamfer(tmp_path / "moved.ply", tmp_path / "moved.txt", "se3")
    assert moved["alignment"] == "se3" and moved["alignment_scale"] == 1.0
    assert abs(moved["chamfer"] - unmoved["chamfer"]) < 0.001 and moved["chamfer"] < 0.015
    none = chamfer(tmp_path / "moved.ply", tmp_path / "moved.txt", "none")
    assert none["alignment"] == "none" and none["chamfer"] > 0.5


def test_sim3_warns_when_the_trajectory_cannot_fix_the_scale(run_and_reference, tmp_path, capsys):
    # The run's 5 poses (a few centimetres of motion) with 1 cm of noise on each position: a Sim(3) then takes
    # its scale from an extent not much larger than the ATE, and says so; with the exact poses it does not.
    from pow3rmap.io.trajectory import Trajectory, read_trajectory, write_tum

    run, ref = run_and_reference
    traj = read_trajectory(run / "trajectory.txt")
    T = traj.matrices().copy()
    T[:, :3, 3] += 0.01 * np.random.default_rng(0).standard_normal((len(T), 3))
    write_tum(tmp_path / "noisy.txt", Trajectory.from_matrices(traj.stamps, T))
    for est_traj, warned in ((tmp_path / "noisy.txt", True), (run / "trajectory.txt", False)):
        capsys.readouterr()
        assert main(["eval", "geometry", "--est", str(run / "pointcloud.ply"), "--ref", str(ref), "--est-traj",
                     str(est_traj), "--gt-traj", str(BUNDLED_SAMPLE / "trajectory.log")]) == 0
        err = capsys.readouterr().err
        assert ("fixes the map's scale only to about" in err and "--align se3" in err) == warned, err


def test_refine_undoes_a_map_tilt_that_the_trajectory_alignment_keeps(run_and_reference, tmp_path, capsys):
    # The map alone turned by 3° about its centroid (its trajectory left as it was: as when a trajectory's
    # alignment is off by a few degrees, which the kitchen's is): the trajectory alignment keeps the tilt, and
    # --refine's ICP finds it again (the reported rotation within 0.3° of 3°) and scores the map within 1 mm
    # of the untilted one.
    from scipy.spatial.transform import Rotation

    from pow3rmap.eval.geometry import read_cloud, write_cloud

    run, ref = run_and_reference
    points, colours = read_cloud(run / "pointcloud.ply")
    c = points.mean(axis=0)
    R = Rotation.from_rotvec(np.deg2rad(3.0) * np.array([1.0, 0.0, 0.0])).as_matrix()
    write_cloud(tmp_path / "tilted.ply", (points - c) @ R.T + c, colours)

    def score(cloud, *extra):
        capsys.readouterr()
        assert main(["eval", "geometry", "--est", str(cloud), "--ref", str(ref), "--est-traj",
                     str(run / "trajectory.txt"), "--gt-traj", str(BUNDLED_SAMPLE / "trajectory.log"), "--align", "se3",
                     "--json", *extra]) == 0
        return json.loads(capsys.readouterr().out)

    straight, tilted = score(run / "pointcloud.ply"), score(tmp_path / "tilted.ply")
    refined, straight_refined = score(tmp_path / "tilted.ply", "--refine"), score(run / "pointcloud.ply", "--refine")
    assert tilted["chamfer"] > straight["chamfer"] + 0.01
    # Refined, the tilted map scores as the refined straight one (measured 0.35 cm both): ICP also takes out
    # what the 5-pose trajectory alignment leaves (the straight map reads 1.06 cm without it).
    assert abs(refined["chamfer"] - straight_refined["chamfer"]) < 0.001
    assert refined["chamfer"] < straight["chamfer"]
    assert refined["refine_rotation_deg"] == pytest.approx(3.0, abs=0.3)


def test_a_runs_keyframes_txt_aligns_by_its_all_frame_trajectory(run_and_reference, capsys):
    run, ref = run_and_reference
    assert main(["eval", "geometry", "--est", str(run / "pointcloud.ply"), "--ref", str(ref), "--est-traj",
                 str(run / "keyframes.txt"), "--gt-traj", str(BUNDLED_SAMPLE / "trajectory.log"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["alignment_trajectory"] == str(run / "trajectory.txt")
