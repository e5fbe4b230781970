"""The files a run writes, and the check an output folder must pass before anything runs.

Shared by the runner (which writes them) and the evaluation panel (which reads and re-runs them), so the
list is named once.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import Pow3rmapError

OUTPUT_FILES = ("trajectory.txt", "keyframes.txt", "pointcloud.ply", "map.npz", "summary.json", "config.yaml")
MESH_FILES = ("mesh.ply", "surface.ply")  # written unless tsdf.mesh_at_end is off (``--no-mesh``)


class OutputError(Pow3rmapError):
    """The output folder cannot be used."""


def check_output_dir(out: Path, overwrite: bool) -> None:
    """Refuse an output path that is a file, not writable, or holds a previous run (unless overwrite)."""
    if out.exists() and not out.is_dir():
        raise OutputError("the output path exists and is not a folder", out)
    if out.is_dir():
        previous = [name for name in OUTPUT_FILES + MESH_FILES if (out / name).exists()]
        if previous and not overwrite:
            raise OutputError(f"holds a previous run ({', '.join(previous)}); pass --overwrite to replace it", out)
    parent = out if out.is_dir() else existing_parent(out)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError("the output folder is not writable", parent)


def existing_parent(path: Path) -> Path:
    """The nearest existing ancestor of ``path`` (a folder), for write checks before it is created."""
    path = path.absolute()
    while not path.exists():
        path = path.parent
    if not path.is_dir():
        raise OutputError("a parent of the output path is a file", path)
    return path


# ------------------------------------------------------------------------------------------------
# The staging folder: outputs are written there, then moved in complete


def staging_dir(out: Path) -> Path:
    """The hidden folder beside ``out`` that a run writes its outputs into before moving them in."""
    out = out.absolute()
    return out.parent / f".{out.name}.partial-{os.getpid()}"


def make_staging(out: Path) -> Path:
    """Create ``out``'s staging folder (and ``out``'s missing parents); returns it.

    Called before the first frame, it is the check that the output folder can be written at all (``--out
    /proc/x``): a folder that cannot be made is one `OutputError` naming ``out``, and nothing is left behind.
    """
    staging = staging_dir(out)
    missing = missing_parents(out)
    try:
        staging.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        remove_staging(out, missing)
        raise OutputError(f"cannot create the output folder ({exc.strerror or exc})", out) from None
    return staging


def missing_parents(out: Path) -> list[Path]:
    """The folders above ``out`` that do not exist yet, innermost first (`make_staging` makes them)."""
    parent = out.absolute().parent
    return [p for p in [parent, *parent.parents] if not p.exists()]


def remove_staging(out: Path, parents: list[Path] = ()) -> None:
    """Delete ``out``'s staging folder, with whatever it holds, and the empty ``parents`` (innermost first) that
    `make_staging` created for it."""
    shutil.rmtree(staging_dir(out), ignore_errors=True)
    for p in parents:
        try:
            p.rmdir()
        except OSError:  # not empty, or not made by us: stays
            break


# ------------------------------------------------------------------------------------------------
# Disk space

# What a run writes, measured on complete runs of the sensor model at 384×512 (in MB = 1e6 B):
#   bundled sample, 40 frames:  map.npz 1.94, pointcloud.ply 1.29, mesh.ply 4.66, surface.ply 1.36, text 0.01: 9.26
#   kitchen, 500 frames:        map.npz 35.2, pointcloud.ply 14.5, mesh.ply 18.7, surface.ply 5.45, text 0.09: 73.9
# map.npz grows with the entries kept (about one frame in eight, 2.8 B a pixel compressed), the clouds and the
# mesh with the area seen, so with the frames more slowly. Lines through both runs, per frame pixel (N·H·W):
#   without the mesh (map.npz, pointcloud.ply, text): 0.52 B·N·H·W  sample 4.09 MB (3.24 written), kitchen 51.1 (49.8)
#   the mesh and its surface cloud:     3.6 MB + 0.20 B·N·H·W   sample 5.17 MB (6.02 written), kitchen 23.3 (24.1)
# so the whole estimate is 3.6 MB + 0.72 B·N·H·W (sample 9.26 MB, kitchen 74.4 MB: both within 1 %); a long
# session that revisits places writes less than the line says, which only makes the warning early.
BYTES_PER_FRAME_PIXEL = 0.52
MESH_BYTES, MESH_BYTES_PER_FRAME_PIXEL = 3.6e6, 0.20


def estimated_output_bytes(frames: int, height: int, width: int, mesh: bool, resumed_map_bytes: int = 0) -> int:
    """What a run of ``frames`` frames of ``height`` × ``width`` writes, by the measured lines above (a resumed
    map's entries go into map.npz again: ``resumed_map_bytes``, its file's size)."""
    pixels = frames * height * width
    total = BYTES_PER_FRAME_PIXEL * pixels + resumed_map_bytes
    if mesh:
        total += MESH_BYTES + MESH_BYTES_PER_FRAME_PIXEL * pixels
    return int(total)


def free_bytes(path: Path) -> int | None:
    """Bytes free (to this user) on the disk of ``path`` or of its nearest existing parent; None when unknown."""
    try:
        return shutil.disk_usage(existing_parent(Path(path))).free
    except (OSError, OutputError):
        return None


def human_bytes(n: int | None) -> str:
    """``n`` bytes as 0 B, 512 kB, 3.0 MB, 1.25 GB (decimal units, as ``df -H`` and file managers count)."""
    if n is None:
        return "an unknown amount"
    for unit, size, digits in (("GB", 1e9, 2), ("MB", 1e6, 1), ("kB", 1e3, 0)):
        if n >= size:
            return f"{n / size:.{digits}f} {unit}"
    return f"{n} B"


def low_space_warning(out: Path, need: int) -> str | None:
    """A warning when the disk of ``out`` has less than ``need`` bytes free, else None."""
    free = free_bytes(out)
    if free is None or free >= need:
        return None
    return (f"{out}: {human_bytes(free)} free on its disk, and the outputs may take about {human_bytes(need)}; "
            "the run goes on, and what does not fit will be named at the end")


def disk_error(exc: OSError, path: Path) -> OutputError:
    """The one-line error for ``exc`` raised writing ``path``: the reason and the space left on its disk."""
    reason = exc.strerror or str(exc)
    return OutputError(f"cannot write it ({reason}; {human_bytes(free_bytes(Path(path).parent))} free on its disk)",
                       path)


@contextlib.contextmanager
def disk_errors(path: Path) -> Iterator[None]:
    """An `OSError` raised inside (a full disk, a folder that cannot be written) becomes `disk_error` for ``path``:
    one line, no traceback."""
    try:
        yield
    except OSError as exc:
        raise disk_error(exc, path) from None


def check_writable(path: Path, parents: bool = False) -> Path:
    """Refuse, before any work, an output file that could not be written: its folder missing (unless ``parents``:
    the writer makes it), not a folder, or refusing a file (tried: a temporary file made and deleted at once,
    which also catches ``/proc``, a read-only mount or root squash); returns ``path``."""
    folder = Path(path).absolute().parent
    if not folder.is_dir():
        if folder.exists():
            raise OutputError("its parent is not a folder", path)
        if not parents:
            raise OutputError("the folder to write it in does not exist", path)
        folder = existing_parent(folder)
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise OutputError(f"cannot write in its folder ({exc.strerror or exc})", path) from None
    return Path(path)
