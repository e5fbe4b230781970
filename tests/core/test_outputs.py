"""pow3rmap/outputs.py and run_outputs.py: the outputs' size estimate, the staging folder, and the files of a run
kept one by one (issue 40)."""

import errno
import json
import os

import pytest

from pow3rmap import run_outputs
from pow3rmap.outputs import OutputError, estimated_output_bytes, human_bytes, make_staging, staging_dir
from pow3rmap.run_outputs import StagedOutputs

# Measured: every file of the complete runs the estimate was fitted to (sensor model, 384×512).
SAMPLE = {"frames": 40, "all": 9_257_810, "no_mesh": 3_242_336}
KITCHEN = {"frames": 500, "all": 73_883_783, "no_mesh": 49_755_727}


@pytest.mark.parametrize("run", [SAMPLE, KITCHEN], ids=["sample", "kitchen"])
def test_the_estimate_fits_the_runs_it_was_measured_on(run):
    with_mesh = estimated_output_bytes(run["frames"], 384, 512, mesh=True)
    assert abs(with_mesh / run["all"] - 1) < 0.01
    without = estimated_output_bytes(run["frames"], 384, 512, mesh=False)
    assert run["no_mesh"] <= without <= 1.3 * run["no_mesh"]  # high rather than low: it only warns
    assert estimated_output_bytes(run["frames"], 384, 512, mesh=False, resumed_map_bytes=10**6) == without + 10**6


def test_human_bytes():
    assert [human_bytes(n) for n in (0, 999, 1_500, 3_000_000, 1_250_000_000, None)] == [
        "0 B", "999 B", "2 kB", "3.0 MB", "1.25 GB", "an unknown amount"]


def test_a_staging_folder_that_cannot_be_made_leaves_nothing_behind(tmp_path, monkeypatch):
    out = tmp_path / "a" / "b" / "out"
    real_mkdir = os.mkdir

    def refuse_the_last(path, *args, **kwargs):  # the parents can be made, the staging folder not
        if ".partial-" in str(path):
            raise OSError(errno.EROFS, "Read-only file system")
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", refuse_the_last)
    with pytest.raises(OutputError, match="cannot create the output folder .Read-only file system."):
        make_staging(out)
    assert list(tmp_path.iterdir()) == []


def test_a_summary_that_failed_first_is_replaced_by_the_final_one(tmp_path, monkeypatch):
    out = tmp_path / "out"
    files = StagedOutputs(out, make_staging(out))
    atomic_path, calls = run_outputs.atomic_path, []

    def full_once(path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return atomic_path(path, *args, **kwargs)

    monkeypatch.setattr(run_outputs, "atomic_path", full_once)
    assert not files.write_summary({"frames": 1}, pending=("map.npz",))
    assert files.error() is not None and "summary.json" in files.failed
    assert files.write_summary({"frames": 1})
    files.move_in()
    files.discard()
    assert files.error() is None and not staging_dir(out).exists()
    assert json.loads((out / "summary.json").read_text()) == {"frames": 1}


def test_the_first_summary_lists_the_products_as_pending(tmp_path):
    out = tmp_path / "out"
    files = StagedOutputs(out, make_staging(out))
    assert files.write_summary({"frames": 1}, pending=("map.npz", "pointcloud.ply"))
    summary = json.loads((files.staging / "summary.json").read_text())
    assert summary["output_errors"] == {"map.npz": run_outputs.PENDING, "pointcloud.ply": run_outputs.PENDING}
    files.discard()
