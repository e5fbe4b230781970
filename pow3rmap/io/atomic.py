"""Atomic file output: readers see either the old file or the whole new one, never half of it."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[str]:
    """Yield a temporary file name beside ``path``; on success it replaces ``path``, else it is removed.

    The temporary file lives in the target's folder (same file system, so the rename is atomic) and
    ends in ``suffix``, for writers that pick the format by extension (Open3D, NumPy). It is made
    0644 before the rename: mkstemp creates 0600 files, and outputs are meant to be shared.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
