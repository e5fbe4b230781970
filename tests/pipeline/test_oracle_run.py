"""The two-view front end end to end with the oracle predictor on real TUM frames.

The oracle's pointmaps are exact, so what remains is the estimator's own error: matching, the scale
site, the Sim(3) solve and keyframe fusion. fr1/rpy: 30 frames of fast hand-held rotation.
"""

import json
import shutil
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


@pytest.mark.parametrize("gt", ["none", "elsewhere"])
def test_oracle_without_gt_for_any_frame_is_one_line(tmp_path, capsys, gt):
    # The bundled sample without its trajectory.log (no GT at all), or with one that covers other frames.
    sample = tmp_path / "sample"
    shutil.copytree(Path(__file__).resolve().parents[2] / "pow3rmap" / "data" / "sample_icl_livingroom1", sample)
    log = sample / "trajectory.log"
    if gt == "none":
        log.unlink()
    else:  # the same poses, renumbered as frames 100-104 (the sample has 0-39)
        lines = log.read_text().splitlines()
        log.write_text("\n".join(f"{int(l.split()[0]) + 100} {int(l.split()[1]) + 100} {l.split()[2]}"
                                 if n % 5 == 0 else l for n, l in enumerate(lines)) + "\n")
    assert main(["-q", "run", str(sample), "--model", "oracle", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    expected = "has no ground truth" if gt == "none" else "has a ground-truth pose for none of its frames"
    assert "needs ground-truth poses" in err and expected in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_oracle_skips_the_frames_before_the_gt_starts(tmp_path, capsys):
    # As on full TUM sequences, whose mocap starts a few milliseconds after the first image: here the GT
    # file begins between frames 2 and 3, so frames 0-2 have no pose. They are passed over with one
    # warning and counted; the rest runs at the exact oracle's accuracy (bound as above).
    seq = tmp_path / "seq"
    shutil.copytree(TUM, seq)
    stamps = [float(line.split()[0]) for line in (seq / "rgb.txt").read_text().splitlines()
              if line and not line.startswith("#")]
    lines = (seq / "groundtruth.txt").read_text().splitlines()
    start = (stamps[2] + stamps[3]) / 2
    (seq / "groundtruth.txt").write_text("\n".join(l for l in lines if l.startswith("#") or float(l.split()[0]) > start))
    out = tmp_path / "out"
    assert main(["run", str(seq), "--model", "oracle", "--out", str(out)]) == 0  # warnings on
    assert capsys.readouterr().err.count("3 of 30 frames have no ground-truth pose") == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_without_gt"] == 3 and summary["frames"] == 27 and summary["lost_frames"] == 0
    traj = read_tum(out / "trajectory.txt")
    assert traj.stamps[0] == pytest.approx(stamps[3], abs=1e-6)
    assert ape(read_tum(seq / "groundtruth.txt"), traj, align="se3", max_diff=0.02).rmse < 0.003
