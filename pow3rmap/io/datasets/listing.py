"""What a format's lister returns (`Layout` of `FrameFiles`), and the file-name helpers the listers share.

Listing reads file names, folder contents and text lists only, never an image: `open_sequence` decides
which frames to keep (stride, max_frames) and reads them later.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from pow3rmap.errors import DatasetError, FormatError

#: Frame rate assumed for layouts without time stamps: frame ``i`` is stamped ``i / NOMINAL_FPS`` seconds.
NOMINAL_FPS = 30.0


@dataclass(frozen=True)
class FrameFiles:
    """One source frame.

    Attributes:
        index: position in the source sequence, before stride (becomes `Frame.index`).
        stamp: seconds (the dataset's own time stamp, or ``index / NOMINAL_FPS``).
        rgb, depth: the frame's colour and depth image files (not checked to exist here).
    """

    index: int
    stamp: float
    rgb: Path
    depth: Path


@dataclass(frozen=True)
class Layout:
    """A listed sequence.

    Attributes:
        frames: every source frame, in sequence order.
        depth_invalid_value: raw integer depth value that marks a missing measurement besides 0
            (7-Scenes' 65535), or None.
        listed_in: where the file names came from ("rgb.txt/depth.txt"), for "missing file" messages;
            empty when they came from the folder itself.
    """

    frames: list[FrameFiles]
    depth_invalid_value: int | None = None
    listed_in: str = ""


def natural_key(text: str) -> list:
    """'frame2' < 'frame10': digit runs compare as numbers."""
    return [int(token) if token.isdigit() else token.lower() for token in re.split(r"(\d+)", text)]


def files_with_suffix(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Files directly in ``folder`` whose suffix (any case) is one of ``suffixes``, natural-sorted by name."""
    if not folder.is_dir():
        return []
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes]
    return sorted(files, key=lambda p: natural_key(p.name))


def any_file_matches(folder: Path, pattern: re.Pattern) -> bool:
    """Whether some entry of ``folder`` has a name that fully matches ``pattern`` (a marker test)."""
    return folder.is_dir() and any(pattern.fullmatch(p.name) for p in folder.iterdir())


def files_by_key(folder: Path, pattern: re.Pattern) -> dict[str, Path]:
    """{key: path} for files whose name fully matches ``pattern`` (group 1 = key); duplicate keys
    (e.g. ``3_rgb.png`` and ``3_rgb.jpg``) are an error."""
    files: dict[str, Path] = {}
    if not folder.is_dir():
        return files
    for path in sorted(folder.iterdir()):
        match = pattern.fullmatch(path.name)
        if match is None or not path.is_file():
            continue
        key = match.group(1)
        if key in files:
            raise DatasetError(f"two files for the same frame: {files[key].name} and {path.name}", path=path)
        files[key] = path
    return files


def pair_by_key(colour: dict[str, Path], depth: dict[str, Path], colour_what: str, depth_what: str) -> list[str]:
    """Keys present in both, natural-sorted; a key in only one of them is an error naming the file."""
    for key in sorted(set(colour) - set(depth), key=natural_key):
        raise DatasetError(
            f"colour/depth count mismatch ({len(colour)} {colour_what} vs {len(depth)} {depth_what}): "
            f"{colour[key].name} has no matching depth image",
            path=colour[key],
        )
    for key in sorted(set(depth) - set(colour), key=natural_key):
        raise DatasetError(
            f"colour/depth count mismatch ({len(colour)} {colour_what} vs {len(depth)} {depth_what}): "
            f"{depth[key].name} has no matching colour image",
            path=depth[key],
        )
    return sorted(colour, key=natural_key)


def stampless_frames(keys: list[str], colour: dict[str, Path], depth: dict[str, Path]) -> list[FrameFiles]:
    """Frames of a layout without time stamps, in ``keys`` order, stamped at `NOMINAL_FPS`."""
    return [FrameFiles(i, i / NOMINAL_FPS, colour[k], depth[k]) for i, k in enumerate(keys)]


def require_file(path: Path, fmt: str, markers: str) -> Path:
    """``path`` if it is a file, else the `FormatError` of format ``fmt`` (described by its ``markers``)."""
    if not path.is_file():
        raise FormatError(f"format '{fmt}' needs {path.name} ({markers})", path=path)
    return path
