"""`pow3rmap eval reference` and `pow3rmap eval geometry` on a real run of the bundled sample."""

import json

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.testing import BUNDLED_SAMPLE


@pytest.fixture(scope="module")
def run_and_reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("geo")
    run = tmp / "run"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(run), "--max-frames", "5"]) == 0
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
