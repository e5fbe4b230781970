"""Sources that are not a folder of image files: recordings (ROS bags, RealSense recordings) and live cameras.

A folder format (`DatasetFormat`) lists files; a source streams frames. Each source is one `StreamSource`,
registered with `register_source` under its ``--format`` name, and claims the ``SEQ`` arguments it reads (a
file suffix, a ``scheme://`` URL). `open_input` gives the first source that claims ``SEQ`` the argument, and
every other ``SEQ`` to `open_sequence`.

What a source opens (`FrameStream`) gives the same `Frame` as a folder: colour and metric depth at network
resolution, K from the stream's own calibration (a ``--calib`` file overrides it), ``timestamp`` in seconds.
It streams `FrameRead` items from `FrameStream.reads`; the pipeline reads them (`pow3rmap.pipeline.Pipeline.run`)
through `pow3rmap.io.prefetch.Prefetcher`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from pow3rmap.frames import FrameRead


class FrameStream(Protocol):
    """An opened source, as the runner and the pipeline use it (`Sequence` is one too).

    Attributes:
        path: what was opened (a file, or the URL as a path).
        format: the source's name.
        out_shape: (h, w) of every frame.
        K: (3, 3) float64 intrinsics at ``out_shape``.
        live: frames arrive at the source's own rate (a camera) rather than when read.
        gt_poses: (N, 4, 4) float64 ground-truth T_WC per frame, NaN where there is none, or None.
        gt_path: the ground-truth file, or None.
    """

    path: Path
    format: str
    live: bool
    gt_path: Path | None

    @property
    def out_shape(self) -> tuple[int, int]: ...

    @property
    def K(self) -> np.ndarray: ...

    @property
    def gt_poses(self) -> np.ndarray | None: ...

    def __len__(self) -> int:
        """Frames the stream will give (after stride and max_frames); a live camera: its max_frames, or 0 when
        unbounded."""
        ...

    def reads(self) -> Iterator[FrameRead]: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class StreamSource:
    """One kind of source.

    Attributes:
        name: the ``--format`` value ("rosbag").
        description: what it reads, for messages ("ROS 1 .bag or ROS 2 bag folder").
        claims: the ``SEQ`` argument → whether this source reads it (never raises; looks at the name and, for
            folders, at marker files only).
        open: (``SEQ``, `SourceOptions`) → the opened `FrameStream`. Raises `DatasetError` subclasses naming the
            file and the rule for a recording it cannot read.
    """

    name: str
    description: str
    claims: Callable[[str], bool]
    open: Callable[[str, "SourceOptions"], FrameStream]


@dataclass(frozen=True)
class SourceOptions:
    """What `open_sequence` takes, for a source: sampling, network resolution, calibration override and the
    ``source`` configuration section (`pow3rmap.config.SourceConfig`: topics, realtime)."""

    stride: int = 1
    max_frames: int | None = None
    long_side: int = 512
    multiple: int = 16
    calib: Any = None  # a calibration YAML or `Calibration` that overrides the stream's own, or None
    settings: Any = None  # the `source` section


_SOURCES: dict[str, StreamSource] = {}


def register_source(source: StreamSource) -> StreamSource:
    """Add ``source`` (after those registered so far) and return it.

    Raises:
        TypeError: not a `StreamSource`. ValueError: an empty or upper-case name, or one already registered.
    """
    if not isinstance(source, StreamSource):
        raise TypeError(f"register_source expects a StreamSource, got {type(source).__name__}")
    if not source.name or source.name != source.name.lower() or source.name in _SOURCES:
        raise ValueError(f"a source needs a new lower-case name, got {source.name!r}")
    _SOURCES[source.name] = source
    return source


def registered_sources() -> tuple[StreamSource, ...]:
    return tuple(_SOURCES.values())


def claiming_source(seq: str | Path, format: str | None = None) -> StreamSource | None:  # noqa: A002
    """The source that reads ``seq``: the one named by ``format`` if it is a source, else the first that claims
    ``seq``; None when ``seq`` is for `open_sequence` (a folder format)."""
    if format is not None:
        return _SOURCES.get(str(format).lower())
    text = str(seq)
    return next((s for s in _SOURCES.values() if s.claims(text)), None)


def open_input(seq: str | Path, *, format: str | None = None, calib=None, stride: int = 1,  # noqa: A002
               max_frames: int | None = None, long_side: int = 512, multiple: int = 16, colour_calib=None,
               settings=None) -> FrameStream:
    """Open ``seq`` with the source that claims it (a recording, a camera URL), else as a folder
    (`open_sequence`, which documents the arguments; ``settings`` is the ``source`` configuration section)."""
    from .sequence import open_sequence

    source = claiming_source(seq, format)
    if source is not None:
        return source.open(str(seq), SourceOptions(stride, max_frames, long_side, multiple, calib, settings))
    return open_sequence(seq, format=format, calib=calib, stride=stride, max_frames=max_frames, long_side=long_side,
                         multiple=multiple, colour_calib=colour_calib)
