"""Frames whose pose nothing verified (`Pipeline.frame_marks`) are not written as though they were tracked: they
are ``# <mark> <row>`` comments of trajectory.txt, which TUM readers skip, and summary.json counts them.

Data: TUM fr1/rpy from ../shared (skipped with a reason when absent), with frames 8-15 dropped: frame 16 is
blurred and has too few feature matches with its keyframe, so the sensor front end loses it by itself
(tests/tracking/test_sensor_tracking.py, the same gap).
"""

import dataclasses
import json
import os

import pytest
import torch

from pow3rmap.cli import main
from pow3rmap.config import load_config
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import read_tum
from pow3rmap.pipeline import (LOST, MARK_DISCONNECTED, MARK_LOST, MARK_UNVERIFIED, RELOCALISED, Pipeline)
from pow3rmap.testing import SHARED_DATA

TUM = SHARED_DATA / "tum_fr1_rpy_first30"
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
CPU = torch.device("cpu")
GAP = list(range(0, 8)) + list(range(16, 30))  # 22 frames, 8 of them before the gap


def _run(indices, *sets) -> Pipeline:
    seq = open_sequence(TUM)
    pipeline = Pipeline(load_config(None, list(sets)), CPU)
    for i in indices:
        pipeline.step(seq[i])
    pipeline.finish()
    return pipeline


@pytest.fixture(scope="module")
def gap_run():
    return _run(GAP)


@needs_tum
def test_frames_after_a_gap_are_lost_then_disconnected(gap_run):
    marks, results = gap_run.frame_marks(), gap_run.results
    assert len(marks) == len(results) == 22  # one mark per processed frame
    assert marks[:8] == [""] * 8  # frames 0-7: tracked from the first keyframe (no loss before the gap)
    # Frames 16-18 are lost (keyframes.reinit_after_lost = 3); the third starts a keyframe at the last pose,
    # with no consecutive edge. Measured: 3 lost, none relocalised.
    assert [r.status for r in results[8:11]] == [LOST] * 3 and results[10].keyframe
    assert marks[8:11] == [MARK_LOST] * 3
    # Frames 19-29 are tracked from that keyframe, and no loop edge joins its part of the graph to keyframe 0
    # (measured: retrieval finds no candidate old enough in 22 frames): all 11 sit at a guessed world pose.
    assert all(r.reference >= results[10].reference for r in results[11:])
    assert marks[11:] == [MARK_DISCONNECTED] * 11


@needs_tum
def test_without_a_backend_nothing_is_disconnected():
    pipeline = _run(GAP, "backend.enabled=false")
    marks = pipeline.frame_marks()
    # No graph to judge the re-anchored part by: only the lost frames are marked (the same 3 as with it).
    assert marks.count(MARK_LOST) == pipeline.stats.lost_frames == 3
    assert MARK_DISCONNECTED not in marks and marks.count("") == 22 - 3


@needs_tum
def test_a_relocalised_frame_and_those_after_it_are_posed():
    # Frames 0-29, then 2-9 again: frame 30 is lost by itself and relocalised against the early keyframes
    # (tests/tracking/test_sensor_tracking.py); its relocalisation edges join it to keyframe 0, so no frame
    # of the 38 is marked.
    pipeline = _run(list(range(0, 30)) + list(range(2, 10)))
    assert pipeline.results[30].status == RELOCALISED
    assert pipeline.frame_marks() == [""] * 38


@needs_tum
def test_unverified_comes_after_lost_and_before_disconnected(gap_run, monkeypatch):
    # The tracker does not set `verified` yet: set it on a posed (0), a lost (8) and a disconnected frame (15).
    results = list(gap_run.results)
    for n in (0, 8, 15):
        results[n] = dataclasses.replace(results[n], verified=False)
    monkeypatch.setattr(gap_run, "results", results)
    marks = gap_run.frame_marks()
    assert (marks[0], marks[8], marks[15]) == (MARK_UNVERIFIED, MARK_LOST, MARK_UNVERIFIED)
    assert marks.count(MARK_UNVERIFIED) == 2 and marks.count(MARK_LOST) == 3  # nothing else changed


@needs_tum
def test_a_resumed_maps_keyframes_count_as_joined_to_keyframe_0(gap_run, monkeypatch):
    # Were keyframes 0-2 a resumed map's (held where their session put them), the part that starts at
    # keyframe 2 is anchored there: the 11 frames tracked from it are posed; the lost frames stay lost.
    monkeypatch.setattr(gap_run.stats, "resumed_keyframes", gap_run.results[10].reference + 1)
    assert gap_run.frame_marks() == [""] * 8 + [MARK_LOST] * 3 + [""] * 11


def _gap_sequence(path):
    """A TUM folder of frames 0-7 and 16-29 of fr1/rpy (its lists filtered, images and GT linked)."""
    path.mkdir()
    for name in ("rgb", "depth"):
        rows = [ln for ln in (TUM / f"{name}.txt").read_text().splitlines() if ln and not ln.startswith("#")]
        (path / f"{name}.txt").write_text("".join(rows[i] + "\n" for i in GAP))
        os.symlink(TUM / name, path / name)
    os.symlink(TUM / "groundtruth.txt", path / "groundtruth.txt")
    return path


@needs_tum
def test_a_run_writes_lost_frames_as_comments_that_evo_skips(tmp_path):
    from evo.tools import file_interface

    out = tmp_path / "out"
    assert main(["-q", "run", str(_gap_sequence(tmp_path / "gap")), "--no-mesh", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    lines = (out / "trajectory.txt").read_text().splitlines()[1:]  # after the column header
    # Every processed frame keeps its line, in time order; the 3 lost frames and the 11 after the re-anchored
    # keyframe (see test_frames_after_a_gap_are_lost_then_disconnected) are comments.
    assert len(lines) == summary["frames"] == 22
    stamps = [float(ln.split()[-8]) for ln in lines]
    assert stamps == sorted(stamps)
    assert [ln.split()[1] for ln in lines[8:11]] == ["lost"] * 3 and lines[8].startswith("# lost 1305031230.")
    assert all(ln.startswith("# disconnected ") for ln in lines[11:])
    assert summary["lost_frames"] == 3
    assert summary["posed_frames"] == 8  # frames 0-7
    assert summary["frame_marks"] == {"lost": 3, "unverified": 0, "disconnected": 11}
    evo = file_interface.read_tum_trajectory_file(str(out / "trajectory.txt"))  # a reader other than ours
    ours = read_tum(out / "trajectory.txt")
    assert evo.num_poses == len(ours) == 8
    assert evo.timestamps.tolist() == ours.stamps.tolist() == stamps[:8]
    # keyframes.txt: the re-anchored keyframe (and any after it) sits at a guessed pose: a comment there too.
    kf_lines = (out / "keyframes.txt").read_text().splitlines()[1:]
    assert len(kf_lines) == summary["keyframes"] and kf_lines[-1].startswith("# disconnected ")
    assert len(read_tum(out / "keyframes.txt")) == sum(not ln.startswith("#") for ln in kf_lines) >= 1
