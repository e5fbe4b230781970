"""Rerun recordings of runs (optional extra ``viewer``): written during a run and from a finished one.

Checked with rerun's own tools (``rerun rrd verify`` loads and interprets every chunk; ``rrd print``
lists the entities), so no display server is needed.
"""

import subprocess
import sys

import pytest

from pow3rmap.cli import main
from pow3rmap.testing import BUNDLED_SAMPLE

rr = pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is not installed")


def _rrd(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rerun", "rrd", *args], capture_output=True, text=True, timeout=300)


def test_a_run_records_cameras_keyframes_and_the_final_map(tmp_path):
    rrd = tmp_path / "run.rrd"
    out = tmp_path / "out"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(out), "--max-frames", "12", "--record", str(rrd)]) == 0
    assert _rrd("verify", str(rrd)).returncode == 0
    listing = _rrd("print", str(rrd)).stdout
    for entity in ("world/camera", "world/camera/image", "world/path", "world/keyframes/0", "world/final/map",
                   "world/final/trajectory"):
        assert entity in listing, entity


def test_a_finished_run_can_be_recorded_afterwards(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(out), "--max-frames", "6"]) == 0
    rrd = tmp_path / "view.rrd"
    assert main(["view", str(out), "--out", str(rrd)]) == 0
    assert "map points" in capsys.readouterr().out
    assert _rrd("verify", str(rrd)).returncode == 0
    assert "world/final/map" in _rrd("print", str(rrd)).stdout
