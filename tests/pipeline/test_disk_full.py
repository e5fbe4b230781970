"""Issue 40: what can be checked is checked before the first frame, and a full disk at the end costs only the
files that did not fit: one line naming the first and the space left, the small files kept, nothing half-written.

The full disk is simulated without root: `shutil.disk_usage` reporting a small disk (the free-space checks then
refuse the large files, as on a real one), a writer that raises ENOSPC part-way, or, for the real writers of a
subprocess (Open3D's RPly included), a file size limit (`pow3rmap.testing.full_disk_env`).
"""

import errno
import json
import subprocess
import sys
from pathlib import Path

import pytest

from pow3rmap.cli import main
from pow3rmap.run_hooks import RunObservers
from pow3rmap.testing import BUNDLED_SAMPLE, REPO, full_disk_env, small_disk

SMALL = ("trajectory.txt", "keyframes.txt", "summary.json", "config.yaml")


def frames_seen(monkeypatch, capsys=None) -> tuple[list, list]:
    """The frames the run processes, recorded as they come, and (with ``capsys``) what stderr held before the
    first of them."""
    seen: list = []
    before: list = []
    on_step = RunObservers.on_step

    def recording(self, *args, **kwargs):
        if not seen and capsys is not None:
            before.append(capsys.readouterr().err)
        seen.append(args)
        return on_step(self, *args, **kwargs)

    monkeypatch.setattr(RunObservers, "on_step", recording)
    return seen, before


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(".*"))


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc")
def test_an_output_folder_that_cannot_be_made_is_one_line_before_the_first_frame(capsys, monkeypatch):
    seen, _ = frames_seen(monkeypatch)
    assert main(["run", str(BUNDLED_SAMPLE), "--out", "/proc/x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # As root: the staging folder cannot be made there; as a user: /proc is not writable.
    assert len(err) == 1 and err[0].startswith("pow3rmap: error: /proc"), err
    assert "cannot create the output folder" in err[0] or "not writable" in err[0]
    assert seen == [] and not Path("/proc/x").exists()


def test_a_run_that_fails_before_its_first_frame_leaves_no_staging_folder(tmp_path, capsys, monkeypatch):
    # The staging folder is made before the first frame; a run refused after that (here: no map to resume, a
    # parent folder made for it) takes it away again, with the parents it made.
    seen, _ = frames_seen(monkeypatch)
    out = tmp_path / "new" / "deeper" / "out"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(out), "--map", str(tmp_path / "none.npz")]) == 2
    assert "none.npz" in capsys.readouterr().err
    assert seen == [] and list(tmp_path.iterdir()) == []


def test_a_disk_with_3_mb_free_warns_before_the_first_frame_and_keeps_the_small_files(tmp_path, capsys,
                                                                                    monkeypatch):
    # The case: the sample's 40 frames need about 9.3 MB (measured 9.26); the disk has 3.0 MB.
    out = tmp_path / "out"
    small_disk(monkeypatch, tmp_path, 3_000_000)
    seen, before = frames_seen(monkeypatch, capsys)
    assert main(["run", str(BUNDLED_SAMPLE), "--out", str(out)]) == 2
    assert len(seen) == 40
    (warning,) = before[0].strip().splitlines()
    assert warning.startswith(f"WARNING pow3rmap.runner: {out.absolute()}: 3.0 MB free on its disk")
    assert "about 9.3 MB" in warning
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # no library lines, no traceback
    assert err[0].startswith(f"pow3rmap: error: {out.absolute() / 'pointcloud.ply'}: cannot write it "
                             "(No space left on device: it needs about 1.3 MB; "), err[0]
    assert "free on its disk); not written: pointcloud.ply, mesh.ply, surface.ply; in place: " in err[0]
    for name in (*SMALL, "map.npz"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in out.iterdir()) == sorted((*SMALL, "map.npz"))
    summary = _summary(out)
    assert set(summary["output_errors"]) == {"pointcloud.ply", "mesh.ply", "surface.ply"}
    assert "No space left on device" in summary["output_errors"]["pointcloud.ply"]
    assert summary["frames"] == 40 and "map_points" not in summary and "mesh_error" in summary
    assert _leftovers(tmp_path) == []


def test_a_writer_cut_off_part_way_leaves_no_half_file(tmp_path, capsys, monkeypatch):
    import pow3rmap.mapping.store as store

    def full_after_a_little(member, entries):  # map.npz's entry images: some bytes go out, then the disk is full
        member.write(b"\0" * 65536)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(store, "_write_entries", full_after_a_little)
    out = tmp_path / "out"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(out), "--max-frames", "3", "--no-mesh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{out.absolute() / 'map.npz'}: cannot write it (No space left on device; " in err[0]
    assert "not written: map.npz; in place: " in err[0]
    assert sorted(p.name for p in out.iterdir()) == sorted((*SMALL, "pointcloud.ply"))
    assert set(_summary(out)["output_errors"]) == {"map.npz"} and _summary(out)["map_points"] > 0
    assert _leftovers(tmp_path) == []


def test_open3d_on_a_full_disk_prints_nothing_and_leaves_nothing(tmp_path):
    # The real writers, in a process whose files cannot grow past 600 kB: map.npz (477 kB for 5 frames) fits,
    # pointcloud.ply (818 kB) and mesh.ply (3.2 MB) do not. Before issue 40: thousands of RPly lines, a traceback.
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "run", str(BUNDLED_SAMPLE), "--out", str(out),
                           "--max-frames", "5"], capture_output=True, text=True, cwd=REPO, timeout=600,
                          env=full_disk_env(600_000))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-3000:]
    assert lines[0].startswith(f"pow3rmap: error: {out / 'pointcloud.ply'}: cannot write it ("), lines[0]
    assert "not written: pointcloud.ply, mesh.ply, surface.ply" in lines[0]
    assert "RPly" not in proc.stdout and "Open3D" not in proc.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted((*SMALL, "map.npz"))
    assert _leftovers(tmp_path) == []
    assert _summary(out)["frames"] == 5


def test_an_output_that_fails_over_a_previous_run_does_not_leave_the_old_file(tmp_path, capsys, monkeypatch):
    # --overwrite: the previous run's pointcloud.ply would pass for this run's next to its new trajectory.
    import pow3rmap.runner as runner

    out = tmp_path / "out"
    args = ["-q", "run", str(BUNDLED_SAMPLE), "--out", str(out), "--max-frames", "3", "--no-mesh"]
    assert main(args) == 0

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(runner, "export_point_cloud", full_disk)
    assert main([*args, "--max-frames", "2", "--overwrite"]) == 2
    assert "pointcloud.ply: cannot write it (No space left on device; " in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == sorted((*SMALL, "map.npz"))
    assert _summary(out)["frames"] == 2
