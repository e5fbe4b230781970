"""The two-view front end end to end with the oracle predictor on real TUM frames.

The oracle's pointmaps are exact, so what remains is the estimator's own error: matching, the scale
site, the Sim(3) solve and keyframe fusion. fr1/rpy: 30 frames of fast hand-held rotation.
"""

import json
from pathlib import Path

import pytest

from pow3rmap.cli import main
from pow3rmap.eval.trajectory import ape
from pow3rmap.io.trajectory import read_tum
from pow3rmap.testing import SHARED_DATA

DATA = SHARED_DATA
TUM = DATA / "tum_fr1_rpy_first30"
pytestmark = pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")


def _run(tmp_path, *sets):
    out = tmp_path / "out"
    args = ["-q", "run", str(TUM), "--model", "oracle", "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    gt = read_tum(TUM / "groundtruth.txt")
    summary = json.loads((out / "summary.json").read_text())
    return summary, gt, read_tum(out / "keyframes.txt"), read_tum(out / "trajectory.txt")


def test_exact_oracle_gives_sub_millimetre_trajectories(tmp_path):
    summary, gt, kfs, traj = _run(tmp_path)
    assert summary["lost_frames"] == 0 and summary["keyframes"] >= 2
    assert summary["keyframe_edges"] == summary["keyframes"] - 1  # each new keyframe joins the previous one
    # Issue bound: keyframe ATE (Sim3) <= 3 mm. Measured 0.12 mm: the remaining error is GT itself
    # (mocap/image time offsets of up to 20 ms at ~60 deg/s) and float32 matching.
    assert ape(gt, kfs, align="sim3", max_diff=0.02).rmse < 0.003
    # Every frame, rigid alignment, no scale fitted: metric because the depth is metric. Measured 0.65 mm.
    assert ape(gt, traj, align="se3", max_diff=0.02).rmse < 0.003


def test_scale_site_restores_metric_scale(tmp_path):
    # An unknown global scale of 0.3 on every prediction: the scale site undoes it per pass, so the
    # unscaled (SE3) error stays at the exact oracle's level (measured 0.65 mm) ...
    _, gt, _, traj = _run(tmp_path, "oracle.global_scale=0.3")
    assert ape(gt, traj, align="se3", max_diff=0.02).rmse < 0.003
    # ... and without the site the trajectory keeps the 0.3 scale: Sim3 alignment must scale it by 1/0.3.
    _, gt, _, traj = _run(tmp_path / "off", "oracle.global_scale=0.3", "sites.scale=false", "sites.anchor=false")
    off = ape(gt, traj, align="sim3", max_diff=0.02)
    assert abs(off.scale - 1 / 0.3) < 0.1 and off.rmse < 0.003


def test_perturbed_oracle_degrades_gracefully(tmp_path):
    # 2 % per-pass scale error (removed by the scale site), 1 mm point noise, 1 % outliers at 0.5 m and
    # 10 % zero-confidence holes: tracking must hold (no lost frame, keyframes at a normal rate) and stay
    # within 3 mm over this 9 cm, 66 deg path (measured 0.65 mm, the exact oracle's level: Huber and the
    # matching gates absorb these). Heavier per-pixel noise breaks the ray-convergence test of matching,
    # which assumes the smooth pointmaps a network produces (5 mm white noise loses frames).
    summary, gt, _, traj = _run(tmp_path, "oracle.scale_error=0.02", "oracle.point_noise=0.001",
                                "oracle.outlier_fraction=0.01", "oracle.hole_fraction=0.1", "oracle.seed=1")
    assert summary["lost_frames"] == 0 and summary["keyframes"] < 10
    assert ape(gt, traj, align="se3", max_diff=0.02).rmse < 0.003


def test_oracle_needs_gt_for_every_frame(tmp_path, capsys):
    sample = Path(__file__).resolve().parents[2] / "pow3rmap" / "data" / "sample_icl_livingroom1"
    assert main(["-q", "run", str(sample), "--model", "oracle", "--out", str(tmp_path / "o")]) == 2
    assert "needs a ground-truth pose for every frame" in capsys.readouterr().err
