"""pow3rmap/io/checked_write.py: Open3D's writers fail with an OSError, quietly, and leave nothing (issue 40).

The full disk is a file size limit (RLIMIT_FSIZE, soft, raised back at once; SIGXFSZ ignored): writes past it fail
as on a full disk, for Open3D's C++ writers too, without root.
"""

import contextlib
import errno
import os
import resource
import signal

import numpy as np
import pytest

from pow3rmap.io import checked_write as cw
from pow3rmap.io.ply import write_point_cloud


@contextlib.contextmanager
def file_size_limit(limit: int):
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)


def _cloud(n=100_000):
    rng = np.random.default_rng(0)
    return rng.random((n, 3), dtype=np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)


@pytest.mark.parametrize("name", ["cloud.ply", "cloud.pcd"])
def test_a_cloud_that_does_not_fit_raises_without_a_line_printed_and_leaves_nothing(tmp_path, capfd, name):
    # Open3D 0.20 returned True here for the PLY, after RPly printed one line per failed buffer (135 for these
    # 1.5 MB), and left a truncated file; the PCD writer returned False and printed two warnings on stdout.
    points, colours = _cloud()
    with file_size_limit(100_000), pytest.raises(OSError) as info:
        write_point_cloud(tmp_path / name, points, colours)
    assert info.value.filename == str(tmp_path / name)  # the target, not the temporary file
    printed = capfd.readouterr()
    assert printed.err == "" and printed.out == ""
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary


def test_a_mesh_that_does_not_fit_raises_without_a_line_printed_and_leaves_nothing(tmp_path, capfd):
    import open3d as o3d

    from pow3rmap.mapping.tsdf import write_mesh

    mesh = o3d.t.geometry.TriangleMesh.create_sphere(1.0, 100)
    with file_size_limit(100_000), pytest.raises(OSError, match="RPly: Failed writing"):
        write_mesh(tmp_path / "mesh.ply", mesh)
    assert capfd.readouterr().err == ""
    assert list(tmp_path.iterdir()) == []


def test_no_room_for_the_file_fails_before_open3d_is_called(tmp_path, monkeypatch):
    monkeypatch.setattr(cw, "free_bytes", lambda path: 1000)
    called = []
    with pytest.raises(OSError) as info:
        cw.checked_write(lambda: called.append(1) or True, tmp_path / "x.ply", need=1_500_000)
    assert info.value.errno == errno.ENOSPC and not called
    assert "needs about 1.5 MB" in str(info.value)


def test_what_else_is_printed_meanwhile_is_passed_on(tmp_path, capfd):
    (tmp_path / "x.txt").write_text("done")

    def write():
        os.write(2, b"a note from the library\n")
        return True

    cw.checked_write(write, tmp_path / "x.txt")
    assert capfd.readouterr().err == "a note from the library\n"


def test_complete_file_reads_the_header_of_each_format(tmp_path):
    import open3d as o3d

    from pow3rmap.mapping.tsdf import mesh_bytes, write_mesh

    points, colours = _cloud(1000)
    for name in ("c.ply", "c.pcd"):
        write_point_cloud(tmp_path / name, points, colours)
    mesh = o3d.t.geometry.TriangleMesh.create_sphere(1.0, 20)
    write_mesh(tmp_path / "m.ply", mesh)
    for name in ("c.ply", "c.pcd", "m.ply"):
        path = tmp_path / name
        assert cw.complete_file(path), name
        data = path.read_bytes()
        path.write_bytes(data[:-1])  # one byte short: a write cut off by a full disk
        assert not cw.complete_file(path), name
    # The estimate the free-space check uses: the mesh's arrays and its triangles, within the header's bytes.
    assert 0 < len(data) - mesh_bytes(mesh) < 1000
