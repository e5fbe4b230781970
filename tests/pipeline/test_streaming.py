"""A run's frames arrive through the read-ahead queue: SIGTERM stops it like Ctrl-C, --realtime drops frames it
cannot keep up with and counts them, and the default plays every frame (outputs unchanged)."""

import json
import signal
import subprocess
import sys

import pytest

from pow3rmap.testing import REPO, SHARED_DATA, held_run_env, wait_for_file

TUM_RPY = SHARED_DATA / "tum_fr1_rpy_first30"
needs_tum = pytest.mark.skipif(not TUM_RPY.is_dir(), reason="needs ../shared/data/tum_fr1_rpy_first30")


@needs_tum
def test_sigterm_writes_the_processed_frames_and_exits_143(tmp_path):
    out, event = tmp_path / "run", tmp_path / "held"
    proc = subprocess.Popen([sys.executable, "-m", "pow3rmap", "-q", "run", str(TUM_RPY), "--model", "oracle",
                             "--no-mesh", "--out", str(out)], cwd=REPO, stderr=subprocess.PIPE, text=True,
                            env=held_run_env(event, after=3))
    try:
        wait_for_file(event, proc)  # 3 frames processed; the run waits inside its frame loop
        proc.send_signal(signal.SIGTERM)  # what docker stop, SLURM and Ray send
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["frames"] == 3
    lines = [ln for ln in (out / "trajectory.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(lines) == summary["frames"]


@needs_tum
def test_realtime_drops_what_tracking_cannot_keep_up_with_and_counts_it(tmp_path):
    # The oracle tracks at ~5 FPS on a CPU, the recording plays at its camera's 30 Hz: most frames must go.
    out = tmp_path / "rt"
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "-q", "run", str(TUM_RPY), "--model", "oracle",
                           "--no-mesh", "--realtime", "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dropped_frames"] > 0
    assert summary["frames"] + summary["dropped_frames"] + summary["skipped_frames"] == 30
    stamps = [float(ln.split()[0]) for ln in (out / "trajectory.txt").read_text().splitlines()
              if ln and not ln.startswith("#")]
    assert len(stamps) == summary["frames"] and stamps == sorted(stamps)
    # Never more than 8 frames dropped in a row (plus the queue's depth): at 30 Hz no gap above ~0.45 s.
    assert max(b - a for a, b in zip(stamps, stamps[1:])) < 13 / 30 + 0.02
