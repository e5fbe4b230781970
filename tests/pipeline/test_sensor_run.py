"""End-to-end runs of the sensor front end on real data, scored against ground truth."""

import json
from pathlib import Path

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.eval.trajectory import ape
from pow3rmap.io.trajectory import read_open3d_log, read_tum
from pow3rmap.testing import SHARED_DATA

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "pow3rmap" / "data" / "sample_icl_livingroom1"
DATA = SHARED_DATA
TUM = DATA / "tum_fr1_rpy_first30"
ICL = DATA / "icl_nuim_livingroom1_clean_first100"
needs_shared = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is not present (fresh clone)")

OUTPUTS = ("trajectory.txt", "keyframes.txt", "pointcloud.ply", "mesh.ply", "surface.ply", "map.npz", "summary.json",
           "config.yaml")


def _run(tmp_path, *args):
    out = tmp_path / "out"
    assert main(["-q", "run", *args, "--out", str(out)]) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_bundled_sample_end_to_end(tmp_path, capsys):
    out, summary = _run(tmp_path, str(SAMPLE))
    assert "outputs in" in capsys.readouterr().out
    for name in OUTPUTS:
        assert (out / name).is_file(), name
    assert not list(tmp_path.glob(".out.partial-*"))  # the staging folder is gone
    for key in ("frames", "keyframes", "lost_frames", "wall_s", "fps", "stage_ms", "model", "device", "version"):
        assert key in summary
    assert_documented(summary)
    # What the backend's "auto" settings became: sensor depth is metric, so keyframe scales are held.
    assert summary["backend"]["resolved"]["scale"] == "fixed"
    assert summary["frames"] == 40 and summary["lost_frames"] == 0 and summary["model"] == "sensor"
    # The feature check's counters: every keyframe after the first was a suspect frame (its ICP overlap fell
    # below keyframes.min_overlap), so at least one check ran; on clean synthetic frames none is rejected.
    tracking = summary["tracking"]
    assert tracking["feature_checks"] >= summary["keyframes"] - 1 >= 1
    assert tracking["rejected"] == 0
    est = read_tum(out / "trajectory.txt")
    assert len(est) == 40
    assert np.allclose(est.stamps, np.arange(40) / 30.0)  # ICL has no stamps: index / 30 s
    # GT exists for frames 0-4 only; clean synthetic depth, so ICP is exact to well under 1 mm there.
    gt = read_open3d_log(SAMPLE / "trajectory.log")
    assert ape(gt, est, align="se3").rmse < 0.001
    # Open3D's own estimate (1-2 mm from GT) over all 40 frames: drift over 1 m of motion stays < 1 cm.
    ref = read_open3d_log(SAMPLE / "reference_open3d_estimate.log")
    assert ape(ref, est, align="se3").rmse < 0.01
    kfs = read_tum(out / "keyframes.txt")
    assert 1 <= len(kfs) == summary["keyframes"] < 40


def test_point_cloud_is_coloured_and_in_the_world_frame(tmp_path):
    import open3d as o3d

    out, summary = _run(tmp_path, str(SAMPLE), "--max-frames", "5")
    pcd = o3d.t.io.read_point_cloud(str(out / "pointcloud.ply"))
    pts = pcd.point.positions.numpy()
    assert len(pts) == summary["map_points"] > 10000
    assert "colors" in pcd.point
    # The living room is seen at 0.9-2.7 m (dataset README): every point lies within that of the origin camera.
    dist = np.linalg.norm(pts, axis=1)
    assert dist.min() > 0.5 and np.percentile(dist, 99) < 3.5


def test_point_cloud_colours_are_the_image_pixels_through_two_other_readers(tmp_path):
    # One keyframe, no voxel averaging: every point is one pixel of frame 0 (the world frame), so its colour must
    # be that pixel's, exactly, whichever reader opens the file. Open3D's legacy reader (what most scripts call)
    # turns uchar into /255 floats; plyfile (an independent parser) reads the raw properties.
    import open3d as o3d
    import plyfile

    from pow3rmap.io.datasets import open_sequence

    out, _ = _run(tmp_path, str(SAMPLE), "--max-frames", "1", "--set", "map.voxel_size=0")
    frame = open_sequence(SAMPLE)[0]
    vertex = plyfile.PlyData.read(str(out / "pointcloud.ply"))["vertex"]
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "red", "green", "blue"]
    assert all(vertex[c].dtype == np.uint8 for c in ("red", "green", "blue"))
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float64)
    rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1)
    u = np.rint(frame.K[0, 0] * xyz[:, 0] / xyz[:, 2] + frame.K[0, 2]).astype(int)
    v = np.rint(frame.K[1, 1] * xyz[:, 1] / xyz[:, 2] + frame.K[1, 2]).astype(int)
    np.testing.assert_array_equal(rgb, frame.rgb[v, u])
    assert rgb.mean() > 40  # a lit living room, not a black cloud
    legacy = o3d.io.read_point_cloud(str(out / "pointcloud.ply"))
    np.testing.assert_allclose(np.asarray(legacy.points), xyz, atol=1e-6)  # float32 coordinates
    np.testing.assert_array_equal(np.rint(np.asarray(legacy.colors) * 255).astype(np.uint8), rgb)


def test_stride_and_max_frames(tmp_path):
    out, summary = _run(tmp_path, str(SAMPLE), "--stride", "2", "--max-frames", "7")
    est = read_tum(out / "trajectory.txt")
    assert summary["frames"] == 7
    assert np.allclose(est.stamps, np.arange(0, 14, 2) / 30.0)


def test_overwrite_replaces_a_previous_run(tmp_path):
    out, _ = _run(tmp_path, str(SAMPLE), "--max-frames", "3")
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "4", "--overwrite"]) == 0
    assert json.loads((out / "summary.json").read_text())["frames"] == 4


def test_broken_depth_mid_sequence_is_skipped_and_counted(tmp_path):
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(SAMPLE, seq)
    (seq / "depth" / "00003.png").write_bytes(b"not a png")
    out, summary = _run(tmp_path, str(seq), "--max-frames", "8")
    assert summary["skipped_frames"] == 1 and summary["frames"] == 7
    assert len(read_tum(out / "trajectory.txt")) == 7


def test_sequence_without_valid_depth_is_an_error_and_writes_nothing(tmp_path, capsys):
    import cv2
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(SAMPLE, seq)
    for path in (seq / "depth").glob("*.png"):
        cv2.imwrite(str(path), np.zeros((480, 640), np.uint16))
    out = tmp_path / "out"
    assert main(["-q", "run", str(seq), "--out", str(out), "--max-frames", "4"]) == 2
    assert "no frame of the sequence has valid depth" in capsys.readouterr().err
    assert not out.exists()


@needs_shared
@pytest.mark.parametrize("stride, tolerance", [(1, 0.02), (2, 0.035)])
def test_tum_fr1_rpy_against_mocap(tmp_path, stride, tolerance):
    # Real Kinect data, fast hand-held rotation (66 deg in 1 s). Tolerances: 2 cm at stride 1 (measured
    # 1.2 cm) and, at the paper's stride 2, the 3.5 cm that ORB-SLAM3 reaches on fr1/rpy (measured 1.1 cm).
    out, summary = _run(tmp_path, str(TUM), "--stride", str(stride))
    assert summary["frames"] == 30 // stride and summary["lost_frames"] == 0
    gt = read_tum(TUM / "groundtruth.txt")
    result = ape(gt, read_tum(out / "trajectory.txt"), align="se3", max_diff=0.02)
    assert result.matched == 30 // stride
    assert result.rmse < tolerance


@needs_shared
def test_icl_first100_against_open3d_reference(tmp_path):
    # Clean synthetic depth, 2.4 cm per frame over 100 frames (about 2.4 m): the reference is Open3D's own
    # estimate, itself 1-2 mm from GT; 1 cm allows for drift of both over the whole path (measured 4 mm).
    out, summary = _run(tmp_path, str(ICL), "--calib", str(SAMPLE / "calibration.yaml"))
    assert summary["frames"] == 100 and summary["lost_frames"] == 0
    ref = read_open3d_log(ICL / "trajectory_open3d_estimated_211.log")
    assert ape(ref, read_tum(out / "trajectory.txt"), align="se3").rmse < 0.01
    # The true GT covers frames 0-4 only (dataset README); clean depth makes ICP exact there (< 1 mm).
    gt = read_open3d_log(ICL / "trajectory_gt_frames0-4.log")
    result = ape(gt, read_tum(out / "trajectory.txt"), align="se3")
    assert result.matched == 5 and result.rmse < 0.001


def test_ctrl_c_keeps_what_was_processed(tmp_path, monkeypatch):
    from pow3rmap.pipeline import Pipeline

    real_step = Pipeline.step

    def step(self, frame):
        if frame.index == 5:
            raise KeyboardInterrupt  # what SIGINT raises in the main thread
        return real_step(self, frame)

    monkeypatch.setattr(Pipeline, "step", step)
    out = tmp_path / "out"
    assert main(["-q", "run", str(SAMPLE), "--out", str(out)]) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["frames"] == 5
    assert len(read_tum(out / "trajectory.txt")) == 5
    for name in OUTPUTS:
        assert (out / name).is_file(), name


def test_a_crash_after_some_frames_keeps_them_and_still_surfaces(tmp_path, monkeypatch):
    # A bug at frame 7 (here a planted RuntimeError): the seven frames before it are written, the run is
    # marked interrupted with the error, and the exception still reaches the caller (it is a bug, not
    # bad input, so it must not be swallowed).
    from pow3rmap.pipeline import Pipeline

    real_step = Pipeline.step

    def step(self, frame):
        if frame.index == 7:
            raise RuntimeError("planted failure")
        return real_step(self, frame)

    monkeypatch.setattr(Pipeline, "step", step)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="planted failure"):
        main(["-q", "run", str(SAMPLE), "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["frames"] == 7
    assert summary["error"] == "RuntimeError: planted failure"
    assert len(read_tum(out / "trajectory.txt")) == 7
    for name in OUTPUTS:
        assert (out / name).is_file(), name


def test_the_progress_bar_counts_map_points():
    # The count shown as pts: keyframe and map-only pixels above map.conf_threshold, kept as frames arrive.
    import torch

    from pow3rmap.config import load_config
    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.pipeline import Pipeline
    from pow3rmap.runner import _short

    seq = open_sequence(SAMPLE, max_frames=12)
    pipeline = Pipeline(load_config(), torch.device("cpu"))
    for i in range(len(seq)):
        pipeline.step(seq[i])
    expected = sum(int((k.pointmap.C > 0.5).sum()) for k in pipeline.map) + sum(
        int((m.pointmap.C > 0.5).sum()) for m in pipeline.map.map_only)
    assert pipeline.map_points == expected > 100_000  # one 512×384 keyframe is ~196k pixels
    assert (_short(950), _short(196_608), _short(2_400_000)) == ("950", "197k", "2.4M")


def _without_timings(summary: dict) -> dict:
    """summary.json less what measures time (it differs run to run by nature)."""
    # joins_waited and join_wait_ms: whether the deferred keyframe work was done when the tracker reached a join
    # depends on the scheduler (what the work computed does not: the files are compared in full).
    timed = ("wall_s", "fps", "stage_ms", "keyframe_ms_median", "keyframe_ms_p95", "keyframe_ms_max", "solve_ms",
             "output_s", "joins_waited", "join_wait_ms")
    out = {k: v for k, v in summary.items() if k not in timed}
    if "backend" in out:
        out["backend"] = _without_timings(out["backend"])
    return out


def test_two_runs_give_byte_identical_outputs(tmp_path):
    # runtime.deterministic (the default) runs Open3D's CPU kernels on one thread: its threaded ICP sums in a
    # varying order, which made two runs differ by ~1e-7 m. Every file must now be the same, byte for byte,
    # and summary.json in everything but its timings.
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        assert main(["-q", "run", str(SAMPLE), "--out", str(out)]) == 0
    for name in OUTPUTS:
        if name != "summary.json":
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    load = lambda d: _without_timings(json.loads((d / "summary.json").read_text()))  # noqa: E731
    assert load(a) == load(b)


def documented_summary_keys() -> set[str]:
    """The key names docs/map.md's `summary.json` section lists (each in backticks)."""
    import re

    text = (REPO / "docs" / "map.md").read_text()
    section = text.split("## `summary.json`", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"`([a-z_0-9]+)`", section))


def assert_documented(summary: dict) -> None:
    """Every key a run wrote, and every key of its backend/tracking/hybrid counters, is in docs/map.md (the user's
    reference; the stage names under stage_ms and output_s and the marks of frame_marks are values, not keys)."""
    documented = documented_summary_keys()
    written = set(summary)
    for section in ("backend", "tracking", "hybrid"):
        written |= set(summary.get(section) or {})
    assert written - documented == set(), "summary.json keys missing from docs/map.md"


@needs_shared
def test_summary_keys_of_a_hybrid_oracle_run_are_documented(tmp_path):
    _, summary = _run(tmp_path, str(TUM), "--model", "oracle", "--mode", "hybrid", "--max-frames", "6", "--no-mesh")
    assert summary["hybrid"]["icp_frames"] >= 2
    assert_documented(summary)
