"""pow3rmap/mapping/spill.py: map-only entries spilled to a memory-mapped file give the same outputs, byte for byte."""

import errno
import json
import logging

import numpy as np
import torch

from pow3rmap.cli import main
from pow3rmap.mapping.keyframes import EntryImage
from pow3rmap.mapping.spill import SpillStore
from pow3rmap.testing import BUNDLED_SAMPLE


def test_a_spilled_entry_reads_back_the_same_bytes_and_the_file_goes_with_the_store(tmp_path):
    rng = np.random.default_rng(1)
    image = EntryImage(torch.from_numpy(rng.integers(0, 30000, (48, 64), dtype=np.int16)),
                       torch.from_numpy(rng.uniform(0, 9, (48, 64)).astype(np.float16)),
                       torch.from_numpy(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)))
    store = SpillStore(tmp_path)
    spilled = [store.spill(image) for _ in range(3)]
    assert store.path.parent == tmp_path and store.entries == 3 and spilled[2].spilled and not image.spilled
    # The file holds the three entries' bytes (48×64 pixels × (2 + 2 + 3) B) and at most a page of alignment per array;
    # the store reports what the file takes on disk.
    data = 3 * 48 * 64 * 7
    assert store.path.stat().st_size == store.nbytes
    assert data <= store.nbytes <= data + 3 * 3 * 4096
    for s in spilled:
        assert all(torch.equal(a, b) for a, b in ((s.depth_mm, image.depth_mm), (s.conf, image.conf), (s.rgb, image.rgb)))
    store.close()
    assert not store.path.exists()
    assert torch.equal(spilled[0].rgb, image.rgb)  # maps handed out stay readable after the file is gone


def test_a_run_that_spills_every_map_only_entry_writes_the_same_files(tmp_path):
    for name, sets in (("memory", []), ("spilled", ["--set", "map.spill_after_mb=0", "--set",
                                                    f"map.spill_dir={tmp_path / 'spill'}"])):
        assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(tmp_path / name), *sets]) == 0
    summary = json.loads((tmp_path / "spilled" / "summary.json").read_text())
    assert summary["spilled_entries"] == summary["map_only_entries"] >= 2
    assert json.loads((tmp_path / "memory" / "summary.json").read_text())["spilled_entries"] == 0
    for name in ("pointcloud.ply", "mesh.ply", "surface.ply", "trajectory.txt", "keyframes.txt"):
        assert (tmp_path / "spilled" / name).read_bytes() == (tmp_path / "memory" / name).read_bytes(), name
    with np.load(tmp_path / "spilled" / "map.npz") as a, np.load(tmp_path / "memory" / "map.npz") as b:
        assert set(a.files) == set(b.files)
        for key in a.files:  # config_yaml holds the spill settings themselves
            assert key == "config_yaml" or np.array_equal(a[key], b[key]), key
    assert list((tmp_path / "spill").iterdir()) == []  # the spill file is gone with the run


def _image(seed=1):
    rng = np.random.default_rng(seed)
    return EntryImage(torch.from_numpy(rng.integers(0, 30000, (48, 64), dtype=np.int16)),
                      torch.from_numpy(rng.uniform(0, 9, (48, 64)).astype(np.float16)),
                      torch.from_numpy(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)))


class _DiskFullAfter:
    """The spill file on a disk that fills up after ``limit`` bytes: a write takes what fits, then ENOSPC."""

    def __init__(self, file, limit):
        self.file, self.limit = file, limit

    def write(self, data):
        room = self.limit - self.file.tell()
        if room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.file.write(data[:room])

    def __getattr__(self, name):
        return getattr(self.file, name)


def test_a_full_disk_stops_the_spill_once_and_keeps_the_entries_in_memory(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="pow3rmap")  # whatever level an earlier CLI call left
    image = _image()
    store = SpillStore(tmp_path)
    first = store.spill(image)
    one_entry = store.nbytes
    store._file = _DiskFullAfter(store._file, one_entry + 5000)  # the second entry's depth fits, its colour not
    second, third = store.spill(_image(2)), store.spill(_image(3))
    assert first.spilled and not second.spilled and not third.spilled  # held in memory: the images themselves
    assert store.entries == 1 and store.refused == 2 and store.nbytes == one_entry
    assert store.path.stat().st_size == one_entry  # cut back: no half entry in the file
    assert torch.equal(first.rgb, image.rgb)  # what was spilled before still reads back
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "No space left on device" in warnings[0].getMessage()  # once, not per entry
    store.close()
    assert not store.path.exists()


def test_a_spill_folder_that_cannot_be_made_keeps_every_entry_in_memory(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="pow3rmap")
    (tmp_path / "file").write_text("x")
    store = SpillStore(tmp_path / "file" / "spill")
    image = _image()
    assert store.spill(image) is image and store.refused == 1 and store.entries == 0
    assert len([r for r in caplog.records if r.levelname == "WARNING"]) == 1
    store.close()


def test_a_run_whose_spill_cannot_be_written_finishes_with_the_same_files(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(tmp_path / "memory"), "--max-frames", "20"]) == 0
    assert main(["run", str(BUNDLED_SAMPLE), "--out", str(tmp_path / "refused"), "--max-frames", "20",
                 "--set", "map.spill_after_mb=0", "--set", f"map.spill_dir={tmp_path / 'file' / 'spill'}"]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("WARNING")]
    assert len(warnings) == 1 and "map spill stopped" in warnings[0], warnings
    summary = json.loads((tmp_path / "refused" / "summary.json").read_text())
    assert summary["spilled_entries"] == 0 and summary["spill_refused"] == summary["map_only_entries"] >= 1
    for name in ("pointcloud.ply", "mesh.ply", "trajectory.txt"):
        assert (tmp_path / "refused" / name).read_bytes() == (tmp_path / "memory" / name).read_bytes(), name
