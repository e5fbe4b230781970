"""The files a run writes, and the check an output folder must pass before anything runs.

Shared by the runner (which writes them) and the evaluation panel (which reads and re-runs them), so the
list is named once.
"""

from __future__ import annotations

import os
from pathlib import Path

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
