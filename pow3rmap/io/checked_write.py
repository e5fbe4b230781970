"""Open3D's file writers, made to fail as a Python writer does: with an `OSError`, quietly.

Open3D's ``write_point_cloud`` and ``write_triangle_mesh`` do not raise. On a full disk its PLY writer (RPly)
prints a line to the C stderr for every buffer it fails to write (2,260 lines for the bundled sample's outputs),
and the call may still return True: Open3D 0.20 did, under a file size limit, with a truncated file
(tests/io/test_checked_write.py). `checked_write` runs one such call with file descriptor 2 sent to a file, and
raises `OSError` when it returned False, when RPly printed a failure, or when the binary PLY or PCD it wrote is
shorter than its header says; anything else printed meanwhile is passed on to stderr, and Open3D's own warnings
are off meanwhile. Before the call, a
write that the disk has no room for is refused outright (``ENOSPC``), so the usual full disk costs neither the
time nor the messages.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterator

from ..outputs import free_bytes, human_bytes

# Bytes of each PLY scalar type, by both of its names.
_PLY_SIZES = {**dict.fromkeys(("char", "int8", "uchar", "uint8"), 1),
              **dict.fromkeys(("short", "int16", "ushort", "uint16"), 2),
              **dict.fromkeys(("int", "int32", "uint", "uint32", "float", "float32"), 4),
              **dict.fromkeys(("double", "float64"), 8)}


def checked_write(write: Callable[[], bool], path: str | Path, need: int = 0,
                  target: str | Path | None = None) -> None:
    """Run ``write`` (an Open3D call that writes ``path`` and returns whether it did) so that a failure raises.

    Args:
        need: about how many bytes the file takes; less free space than that fails before ``write`` runs.
        target: the file ``path`` becomes (a temporary name's final one), for the error.

    Raises:
        OSError: ``ENOSPC`` ("No space left on device") when the disk is short of ``need`` or was found full
            after a failed write, else ``EIO`` with what the writer printed.
    """
    import open3d as o3d

    path = Path(path)
    name = str(target if target is not None else path)
    free = free_bytes(path.parent)
    if free is not None and free < need:
        raise OSError(errno.ENOSPC, f"No space left on device: it needs about {human_bytes(need)}", name)
    # Open3D's own warnings ("Write PCD failed") go to the C stdout: below errors, none is printed.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), captured_stderr() as printed:
        ok = write()
    failures = [line for line in printed if line.startswith("RPly")]
    others = [line for line in printed if not line.startswith("RPly")]
    if others:
        print("\n".join(others), file=sys.stderr)
    if ok and not failures and complete_file(path):
        return
    free = free_bytes(path.parent)
    if free is not None and free < max(need, 1 << 20):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), name)
    said = f": {failures[0]}" if failures else ""
    raise OSError(errno.EIO, f"Open3D could not write the file{said}", name)


@contextlib.contextmanager
def captured_stderr() -> Iterator[list[str]]:
    """Send file descriptor 2 (what C libraries print to stderr) to a temporary file meanwhile; the list yielded
    holds its lines afterwards. A file that cannot be made (a full temporary folder) becomes /dev/null."""
    lines: list[str] = []
    sys.stderr.flush()
    try:
        sink = tempfile.TemporaryFile()
    except OSError:
        sink = open(os.devnull, "w+b")
    with sink:
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all (closed by a daemon): nothing to keep quiet
            yield lines
            return
        try:
            os.dup2(sink.fileno(), 2)
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines += sink.read().decode("utf-8", errors="replace").splitlines()


def complete_file(path: Path) -> bool:
    """Whether a binary PLY or PCD file is as long as its header says (True for other files, and for ASCII
    ones, which are not checked)."""
    suffix = path.suffix.lower()
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            if suffix == ".ply":
                expected = _ply_size(head, f)
            elif suffix == ".pcd":
                expected = _pcd_size(head)
            else:
                return True
    except (OSError, ValueError, IndexError):
        return False
    return expected is None or os.path.getsize(path) == expected


def _ply_size(head: bytes, f) -> int | None:
    """The size a binary PLY with this header has (a list property counted from the element's first list)."""
    end = head.index(b"end_header\n") + len(b"end_header\n")
    lines = head[:end].decode("ascii").splitlines()
    if not any(line.startswith("format binary") for line in lines):
        return None
    elements: list[tuple[int, int, list[tuple[int, int]]]] = []  # (count, fixed bytes, [(count size, item size)])
    for words in (line.split() for line in lines):
        if words[:1] == ["element"]:
            elements.append((int(words[2]), 0, []))
        elif words[:2] == ["property", "list"]:
            elements[-1][2].append((_PLY_SIZES[words[2]], _PLY_SIZES[words[3]]))
        elif words[:1] == ["property"]:
            count, fixed, lists = elements[-1]
            elements[-1] = (count, fixed + _PLY_SIZES[words[1]], lists)
    size = end
    for count, fixed, lists in elements:
        row = fixed
        for count_size, item_size in lists:  # Open3D writes polygons of one size (triangles): read the first
            f.seek(size + fixed)
            row += count_size + item_size * int.from_bytes(f.read(count_size), "little")
        size += count * row
    return size


def _pcd_size(head: bytes) -> int | None:
    """The size a binary PCD with this header has."""
    end = head.index(b"\nDATA ")
    data_line_end = head.index(b"\n", end + 1) + 1
    fields = dict(line.split(None, 1) for line in head[:end].decode("ascii").splitlines() if line and line[0] != "#")
    if head[end + 6:data_line_end].strip() != b"binary":
        return None
    sizes, counts = [int(s) for s in fields["SIZE"].split()], [int(c) for c in fields["COUNT"].split()]
    return data_line_end + int(fields["POINTS"]) * sum(s * c for s, c in zip(sizes, counts))
