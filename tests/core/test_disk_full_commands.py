"""Issue 40 for the commands beside `run`: `export`, `eval reference` and `eval panel` check their output folder
before any work, and a full disk is one line naming the file and the space left, with nothing half-written and
what was complete kept. The full disk: `pow3rmap.testing.small_disk`, or a file size limit for a panel's runs."""

import errno
import json

import pytest

from pow3rmap.cli import main
from pow3rmap.testing import BUNDLED_SAMPLE, full_disk_env, small_disk


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("export") / "run"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(run), "--max-frames", "3", "--no-mesh"]) == 0
    return run


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pow3rmap: error: "), err
    return err[0]


def test_export_to_a_full_disk_is_one_line_and_leaves_nothing(run_dir, tmp_path, capsys, monkeypatch):
    small_disk(monkeypatch, tmp_path, 100_000)  # the cloud of 3 frames takes about 0.6 MB
    target = tmp_path / "cloud.ply"
    assert main(["-q", "export", str(run_dir), "--pcd", str(target)]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"pow3rmap: error: {target}: cannot write it (No space left on device: it needs about ")
    assert "free on its disk)" in line
    assert list(tmp_path.iterdir()) == []


def test_export_keeps_the_mesh_written_before_a_cloud_that_does_not_fit(run_dir, tmp_path, capsys, monkeypatch):
    import pow3rmap.mapping.export as export

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export, "export_point_cloud", full_disk)
    assert main(["-q", "export", str(run_dir), "--mesh", str(tmp_path / "m.ply"), "--pcd", str(tmp_path / "c.ply")]) == 2
    assert f"{tmp_path / 'c.ply'}: cannot write it (No space left on device; " in _one_error_line(capsys)
    assert [p.name for p in tmp_path.iterdir()] == ["m.ply"]


@pytest.mark.parametrize("target, words", [("missing/c.ply", "the folder to write it in does not exist"),
                                            ("/proc/c.ply", "cannot write in its folder")])
def test_export_refuses_a_folder_it_cannot_write_before_any_work(run_dir, tmp_path, capsys, monkeypatch, target,
                                                                 words):
    import pow3rmap.mapping.store as store

    monkeypatch.setattr(store.MapSnapshot, "load", lambda path: pytest.fail("the map was read"))
    path = target if target.startswith("/") else str(tmp_path / target)
    assert main(["-q", "export", str(run_dir), "--pcd", path]) == 2
    assert words in _one_error_line(capsys)


def test_eval_reference_refuses_a_folder_it_cannot_write_before_reading_the_sequence(capsys, monkeypatch):
    import pow3rmap.io.datasets as datasets

    monkeypatch.setattr(datasets, "open_sequence", lambda *a, **k: pytest.fail("the sequence was read"))
    assert main(["-q", "eval", "reference", str(BUNDLED_SAMPLE), "--out", "/proc/x/ref.ply"]) == 2
    assert "/proc/x/ref.ply: cannot write in its folder" in _one_error_line(capsys)


def test_eval_reference_to_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, capsys, monkeypatch):
    small_disk(monkeypatch, tmp_path, 100_000)
    target = tmp_path / "refs" / "ref.ply"
    assert main(["-q", "eval", "reference", str(BUNDLED_SAMPLE), "--out", str(target)]) == 2
    assert f"{target}: cannot write it (No space left on device: it needs about " in _one_error_line(capsys)
    assert [p.name for p in tmp_path.rglob("*")] == ["refs"]  # the folder it made, empty


def test_a_panel_row_on_a_full_disk_names_the_file_keeps_its_small_files_and_runs_again(tmp_path, monkeypatch):
    from pow3rmap.eval.panel import run_panel

    panel = tmp_path / "p.yaml"
    panel.write_text(f"sequences:\n  - {{name: s, path: {BUNDLED_SAMPLE}, gt: trajectory.log, "
                     "set: [data.max_frames=5, tsdf.mesh_at_end=false]}\n")
    out = tmp_path / "out"
    for key, value in full_disk_env(600_000).items():  # the run's process: no file past 600 kB (the cloud: 818 kB)
        monkeypatch.setenv(key, value)
    (row,) = run_panel(panel, out)
    run = out / "runs" / "s"
    assert row.status == "failed" and row.error.startswith(f"pow3rmap: error: {run / 'pointcloud.ply'}: cannot write")
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml", "keyframes.txt", "map.npz", "summary.json",
                                                    "trajectory.txt"]
    assert set(json.loads((run / "summary.json").read_text())["output_errors"]) == {"pointcloud.ply"}
    monkeypatch.delenv("POW3RMAP_TEST_FILE_SIZE_LIMIT")
    (row,) = run_panel(panel, out)  # the run is not taken as finished: it runs again, on a disk with room
    assert row.status == "ok" and (run / "pointcloud.ply").is_file()


def test_panel_tables_on_a_full_disk_are_one_error_naming_the_table(tmp_path):
    import pow3rmap.eval.panel.report as report
    from pow3rmap.eval.panel import SequenceResult
    from pow3rmap.outputs import OutputError

    rows = [SequenceResult("s", "d", "failed", error="x")]
    markdown = report.markdown

    def full_disk(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    report.markdown = full_disk
    try:
        with pytest.raises(OutputError, match=r"results\.md: cannot write it \(No space left on device; "):
            report.write_tables(tmp_path, "p", rows)
    finally:
        report.markdown = markdown
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.csv", "results.json"]
