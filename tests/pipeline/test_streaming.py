"""A run's frames arrive through the read-ahead queue: SIGTERM stops it like Ctrl-C, --realtime drops frames it
cannot keep up with and counts them, and the default plays every frame (outputs unchanged)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pow3rmap.testing import REPO, SHARED_DATA

TUM_RPY = SHARED_DATA / "tum_fr1_rpy_first30"
needs_tum = pytest.mark.skipif(not TUM_RPY.is_dir(), reason="needs ../shared/data/tum_fr1_rpy_first30")


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


@needs_tum
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to time the signal")
def test_sigterm_writes_the_processed_frames_and_exits_143(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "pow3rmap", "-q", "run", str(TUM_RPY), "--model", "oracle",
                             "--no-mesh", "--out", str(out)], cwd=REPO, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    # CPU time, not wall time, so a loaded machine does not move the moment: ~3.5 s of CPU go to imports and
    # start-up, ~12 s to the 30 frames (measured on 2 cores), so at 6 s the run is inside its frame loop.
    while _cpu_seconds(proc.pid) < 6.0:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)  # what docker stop, SLURM and Ray send
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and 0 < summary["frames"] < 30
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
