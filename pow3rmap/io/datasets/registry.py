"""The format registry: each dataset layout is one `DatasetFormat`, registered under its name.

Detection (`detect_format`) tests every registered format's markers in registration order: the built-in
formats first (tum, 7scenes, 3dmatch, replica, eth3d, icl, folder: registered by the package
``__init__``), then formats registered later, in the order they were registered. The order fixes how formats
are listed in messages; it never picks a winner, since markers of two formats in one folder are an
error asking for ``--format``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pow3rmap.errors import FormatError

from .groundtruth import GroundTruth
from .listing import FrameFiles, Layout

if TYPE_CHECKING:
    from pow3rmap.io.preprocess import Calibration


@dataclass(frozen=True)
class DatasetFormat:
    """One dataset layout.

    Attributes:
        name: the ``--format`` value, lower case ("tum").
        markers: the marker files in words, for messages ("rgb.txt + depth.txt (no calibration.txt)").
        has_markers: sequence folder → whether its marker files are there. Looks at file names only,
            never at words in the path, and must not raise for a folder of another format.
        list_frames: sequence folder → `Layout` (every source frame's files and stamps, in order); reads no
            image. Raises `DatasetError` subclasses for a folder it cannot list.
        ground_truth: (sequence folder, the listed frames) → `GroundTruth`, or None when the sequence has
            none. Only decides where the GT is; the file is parsed when `Sequence.gt_poses` is first read.
        calibration: the format's own calibration, used when neither the ``calib`` argument nor
            ``SEQ/calibration.yaml`` gives one: (sequence folder, (N,) float64 stamps of all listed frames, in
            seconds) → (raw-resolution `Calibration`, where it came from, for logs and messages). None: the
            format has no calibration of its own, and a missing one is a `CalibrationError`.
    """

    name: str
    markers: str
    has_markers: Callable[[Path], bool]
    list_frames: Callable[[Path], Layout]
    ground_truth: Callable[[Path, list[FrameFiles]], GroundTruth | None]
    calibration: Callable[[Path, np.ndarray], tuple[Calibration, str]] | None = None


# Insertion-ordered: the order of registration is the detection and message order.
_REGISTRY: dict[str, DatasetFormat] = {}


def register_format(fmt: DatasetFormat) -> DatasetFormat:
    """Add ``fmt`` to the registry (after the formats registered so far) and return it.

    Raises:
        TypeError: ``fmt`` is not a `DatasetFormat`.
        ValueError: its name is empty, not lower case, contains white space, or is already registered.
    """
    if not isinstance(fmt, DatasetFormat):
        raise TypeError(f"register_format expects a DatasetFormat, got {type(fmt).__name__}")
    name = fmt.name
    if not name or name != name.lower() or any(c.isspace() for c in name):
        raise ValueError(f"a format name must be a non-empty lower-case word, got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"dataset format {name!r} is already registered")
    _REGISTRY[name] = fmt
    return fmt


def registered_formats() -> tuple[DatasetFormat, ...]:
    """Every registered format, in detection order."""
    return tuple(_REGISTRY.values())


def format_names() -> tuple[str, ...]:
    """The registered format names, in detection order."""
    return tuple(_REGISTRY)


def get_format(name: str) -> DatasetFormat:
    """The format called ``name`` (any case).

    Raises:
        FormatError: no such format (the message lists the valid names).
    """
    fmt = _REGISTRY.get(str(name).lower())
    if fmt is None:
        raise FormatError(f"unknown dataset format {name!r}; valid formats: {', '.join(_REGISTRY)}")
    return fmt


def _marker_list() -> str:
    return "; ".join(f"{fmt.name}: {fmt.markers}" for fmt in _REGISTRY.values())


def detect_format(root: str | Path) -> str:
    """The name of the format whose marker files are in ``root`` (see the module docstring for the order).

    Raises:
        FormatError: no format's markers found (the message lists formats and markers), or markers
            of several formats (asks for ``--format``).
    """
    root = Path(root)
    found = [fmt for fmt in _REGISTRY.values() if fmt.has_markers(root)]
    if not found:
        raise FormatError(f"no dataset marker files found; expected one of: {_marker_list()}", path=root)
    if len(found) > 1:
        described = ", ".join(f"{fmt.name} ({fmt.markers})" for fmt in found)
        raise FormatError(
            f"marker files of several formats found: {described}; pass --format with one of them",
            path=root,
        )
    return found[0].name
