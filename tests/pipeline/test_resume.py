"""Resuming a finished run's map: the new session relocalises against it and continues in its world frame."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pow3rmap.geometry.umeyama import umeyama
from pow3rmap.testing import BUNDLED_SAMPLE, REPO, SHARED_DATA

KITCHEN = SHARED_DATA / "7scenes_redkitchen_first500"
TUM_RPY = SHARED_DATA / "tum_fr1_rpy_first30"


def _run(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "-q", "run", *map(str, args), "--no-mesh"], cwd=REPO,
                          capture_output=True, text=True, timeout=900)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def _posed_rows(path: Path, first_frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) kitchen frame numbers and (N, 3) positions of a run's posed rows (comments, i.e. marked frames,
    skipped); a 7-Scenes folder is stamped position / 30 s, and its first frame is ``first_frame``."""
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    frames = np.array([first_frame + round(float(r[0]) * 30) for r in rows])
    return frames, np.array([[float(v) for v in r[1:4]] for r in rows])


def _second_half(tmp_path: Path) -> Path:
    """Frames 250-499 of the kitchen as a sequence of their own (symbolic links, same 3DMatch layout)."""
    half = tmp_path / "kitchen_second_half"
    half.mkdir()
    os.symlink(KITCHEN / "camera-intrinsics.txt", half / "camera-intrinsics.txt")
    for i in range(250, 500):
        for ext in ("color.jpg", "depth.png", "pose.txt"):
            os.symlink(KITCHEN / f"frame-{i:06d}.{ext}", half / f"frame-{i:06d}.{ext}")
    return half


@pytest.mark.skipif(not KITCHEN.is_dir(), reason="needs ../shared/data/7scenes_redkitchen_first500")
def test_the_second_half_of_the_kitchen_continues_the_first_halfs_map(tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    _run(KITCHEN, "--max-frames", 125, "--stride", 2, "--out", first)  # frames 0-248
    _run(_second_half(tmp_path), "--stride", 2, "--resume", first, "--out", second)  # frames 250-498
    s1 = json.loads((first / "summary.json").read_text())
    s2 = json.loads((second / "summary.json").read_text())
    assert s2["resumed_keyframes"] == s1["keyframes"]
    assert s2["relocalised_at"] is not None and s2["relocalised_at"] <= 10  # the goal: within 10 frames
    assert s2["keyframes"] > s1["keyframes"]  # the written map holds both sessions
    kf_lines = [ln for ln in (second / "keyframes.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(kf_lines) == s2["keyframes"]
    # One rigid alignment of both sessions to the ground truth: the second session is in the first's world
    # frame. A single 500-frame run reads ~3 cm; resumed, the second half 4.6 cm at stride 1 (measured). 8 cm
    # bounds it with room for other CPUs; a second session in its own frame would be metres off.
    # The frames of the second session before it relocalised are lost, written as comments: only posed rows
    # are compared, each with the GT of its own frame (all 125 of the first session, at most 10 fewer of the
    # second's).
    (f1, p1), (f2, p2) = _posed_rows(first / "trajectory.txt", 0), _posed_rows(second / "trajectory.txt", 250)
    assert len(f1) == 125 and 125 - 10 <= len(f2) <= 125
    assert len(f2) == s2["posed_frames"]
    est = np.concatenate([p1, p2])
    gt = np.array([np.loadtxt(KITCHEN / f"frame-{i:06d}.pose.txt")[:3, 3] for i in np.concatenate([f1, f2])])
    R, t, _ = umeyama(est, gt, with_scale=False)
    err = np.linalg.norm(est @ R.T + t - gt, axis=1)
    assert np.sqrt(np.mean(err[len(f1):] ** 2)) < 0.08
    assert np.sqrt(np.mean(err ** 2)) < 0.08


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("oracle") / "run"
    _run(BUNDLED_SAMPLE, "--model", "oracle", "--max-frames", 4, "--out", out)
    return out


def test_a_map_of_another_front_end_is_refused_in_one_line(oracle_run, tmp_path):
    proc = _run(BUNDLED_SAMPLE, "--model", "sensor", "--resume", oracle_run, "--out", tmp_path / "x", check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert str(oracle_run / "map.npz") in line and "--model oracle" in line
    assert not (tmp_path / "x").exists()


def test_a_map_of_another_format_version_is_refused_in_one_line(oracle_run, tmp_path):
    with np.load(oracle_run / "map.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["format_version"] = np.int64(1)
    old = tmp_path / "old.npz"
    np.savez(old, **arrays)
    proc = _run(BUNDLED_SAMPLE, "--model", "oracle", "--map", old, "--out", tmp_path / "x", check=False)
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert str(old) in line and "version 1" in line


@pytest.mark.skipif(not TUM_RPY.is_dir(), reason="needs ../shared/data/tum_fr1_rpy_first30")
def test_a_session_elsewhere_stops_or_starts_a_new_map(tmp_path):
    living_room = tmp_path / "icl"
    _run(BUNDLED_SAMPLE, "--max-frames", 6, "--out", living_room)  # a map of the ICL living room
    proc = _run(TUM_RPY, "--max-frames", 8, "--resume", living_room, "--resume-window", 4, "--out",
                tmp_path / "stop", check=False)  # TUM's desk was never in it
    assert proc.returncode == 2 and "within resume.window = 4 frames" in proc.stderr
    assert not (tmp_path / "stop").exists()  # nothing of the new session is written
    _run(TUM_RPY, "--max-frames", 8, "--resume", living_room, "--resume-window", 4, "--set",
         "resume.on_fail=new_map", "--out", tmp_path / "new")
    s = json.loads((tmp_path / "new" / "summary.json").read_text())
    assert s["relocalised_at"] is None and s["keyframes"] > s["resumed_keyframes"] and s["frames"] == 8
    # No frame is posed: the 4 of the window are lost (the 4th starts the new map at a guessed pose, with no
    # edge to the resumed map), and the 4 tracked from it are in a part of the graph joined to nothing placed.
    assert s["posed_frames"] == 0 and s["frame_marks"] == {"lost": 4, "unverified": 0, "disconnected": 4}
    lines = (tmp_path / "new" / "trajectory.txt").read_text().splitlines()[1:]
    assert [ln.split()[1] for ln in lines] == ["lost"] * 4 + ["disconnected"] * 4
