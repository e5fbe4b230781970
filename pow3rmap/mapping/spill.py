"""Map entries spilled to disk: a memory-mapped file beside the run for entries still needed but rarely read.

A map-only entry is read by the map products at the end and by the viewers, never by the estimator. When the
entries held in memory pass ``map.spill_after_mb``, each new one is appended to one file and held as read-only
memory-mapped arrays of it instead: the operating system keeps those pages only while they are read, and the
products read the same bytes (the outputs are byte-identical to a run that spills nothing;
tests/mapping/test_spill.py). The file is deleted when the store is closed (the run's end), or when the
process exits.

A disk that fills up (or a spill folder that cannot be written) does not stop the run: the entry that did not fit
stays in memory, as do all after it (`SpillStore.refused`, summary.json's ``spill_refused``), the file is cut back
to the entries it holds whole, and one warning says so.
"""

from __future__ import annotations

import logging
import os
import tempfile
import weakref
from pathlib import Path

import numpy as np
import torch

from .keyframes import EntryImage

log = logging.getLogger(__name__)

_ALIGN = 4096  # each array starts on a page


class SpillStore:
    """An append-only file of entry arrays, read back through memory maps.

    Args:
        folder: where the file goes (beside the run's output folder); the system's temporary folder when None.
    """

    def __init__(self, folder: str | Path | None = None):
        self._size = 0
        self.entries = 0
        self.refused = 0  # entries held in memory instead: the disk was full
        self.error: str | None = None  # why spilling stopped
        self.path: Path | None = None
        self._file = None
        try:
            if folder is not None:
                Path(folder).mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(prefix=".pow3rmap-spill-", suffix=".bin", dir=folder)
        except OSError as exc:
            self._stop(exc, folder)
            return
        self.path = Path(name)
        self._file = os.fdopen(fd, "w+b", buffering=0)  # unbuffered: a failed write leaves nothing to flush later
        self._finalizer = weakref.finalize(self, _remove, self._file, self.path)

    @property
    def nbytes(self) -> int:
        """Bytes written to the file so far."""
        return self._size

    def spill(self, image: EntryImage) -> EntryImage:
        """``image``'s arrays appended to the file, returned as host tensors over read-only maps of it (a CUDA
        entry is copied to the host first: spilling is for memory the device cannot hold); ``image`` itself
        once the disk was found full."""
        if self.error is not None:
            self.refused += 1
            return image
        start = self._size
        arrays = [t.detach().cpu().numpy() for t in (image.depth_mm, image.conf, image.rgb)]
        try:
            mapped = [self._append(np.ascontiguousarray(a)) for a in arrays]
        except OSError as exc:  # no room: the entry stays in memory, and the file loses its half of it
            self._size = start
            self._truncate()
            self._stop(exc, self.path)
            self.refused += 1
            return image
        self.entries += 1
        return EntryImage(*(torch.from_numpy(m) for m in mapped), spilled=True)

    def close(self) -> None:
        """Delete the file (the maps already handed out stay readable until they are dropped, on POSIX)."""
        if self._file is not None:
            self._finalizer()

    def _stop(self, exc: OSError, where) -> None:
        self.error = f"{where}: {exc.strerror or exc}"
        log.warning("map spill stopped (%s): %d entries spilled so far; the entries after them stay in memory",
                    self.error, self.entries)

    def _truncate(self) -> None:
        try:
            self._file.truncate(self._size)
        except OSError:  # nothing more to give back
            pass

    def _append(self, array: np.ndarray) -> np.ndarray:
        offset = -(-self._size // _ALIGN) * _ALIGN
        self._file.seek(offset)
        data = memoryview(array.tobytes())
        while data:  # an unbuffered write may take part of it
            data = data[self._file.write(data):]
        self._size = offset + array.nbytes
        # Read-only on disk, writable as far as torch can tell ("c": copy on write); nothing writes to an entry.
        return np.memmap(self.path, dtype=array.dtype, mode="c", offset=offset, shape=array.shape)


def _remove(file, path: Path) -> None:
    file.close()
    path.unlink(missing_ok=True)
