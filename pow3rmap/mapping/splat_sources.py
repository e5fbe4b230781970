"""Which frames a COLMAP / nerfstudio export (`pow3rmap.mapping.splat`) writes, and where their images come from.

- Keyframes (the default): ``map.npz`` holds each keyframe's colour and depth at the processed resolution, so a run
  folder alone is enough; its poses are the keyframes' final ones (keyframes.txt's rows).
- Every posed frame (``--all-frames``): the run keeps no other frame's images, so the sequence that
  ``summary.json`` names is read again with ``config.yaml``'s ``data`` section (calibration, stride, resolution);
  each row of trajectory.txt is matched to its frame by time stamp (written to round-trip exactly).
- Marked frames never: a keyframe written as a ``# <mark>`` comment in keyframes.txt, or whose frame is one in
  trajectory.txt, and every comment row of trajectory.txt.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np

from ..config import Config, load_config
from ..io.trajectory import read_tum, read_tum_marks
from ..outputs import OutputError
from .splat import KINDS, SPLAT_POINTS, View, check_target, subsample, view_of, write_splat


def keyframe_views(snapshot, keyframe_marks: list[str], marked_stamps: set[float],
                   conf_threshold: float) -> Iterator[View]:
    """The keyframes of a map snapshot that are not marked, with the colour and depth the map holds (depth where
    the confidence passes ``conf_threshold``, as the cloud takes it)."""
    from .store import KEYFRAME

    keyframes = np.flatnonzero(snapshot.kind == KEYFRAME)
    if len(keyframe_marks) != len(keyframes):
        raise OutputError(f"{len(keyframe_marks)} keyframe rows for {len(keyframes)} keyframes in the map")
    for i, mark in zip(keyframes.tolist(), keyframe_marks):
        if mark or float(snapshot.timestamp[i]) in marked_stamps:
            continue
        depth = np.where(snapshot.conf[i] > conf_threshold, snapshot.depth[i], 0.0)
        yield view_of(snapshot.frame_index[i], snapshot.timestamp[i], snapshot.T_WC[i], snapshot.K[i],
                      np.asarray(snapshot.rgb[i]), depth)


def map_points(snapshot, cfg: Config, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """The map's raw union (``pointcloud.ply``'s points, with the run's settings) within ``budget`` points."""
    from .export import fusion_noise, map_cloud

    m = cfg.map
    return subsample(*map_cloud(snapshot, m.conf_threshold, m.voxel_size, m.depth_max, fusion_noise(cfg)), budget)


def export_targets(colmap: str | Path | None, nerfstudio: str | Path | None) -> dict[Path, tuple[str, ...]]:
    """``{folder: kinds}``: one folder gets both when both name it."""
    targets: dict[Path, tuple[str, ...]] = {}
    for kind, folder in zip(KINDS, (colmap, nerfstudio)):
        if folder is not None:
            key = Path(folder).absolute()
            targets[key] = targets.get(key, ()) + (kind,)
    return targets


def export_snapshot(snapshot, cfg: Config, keyframe_marks: list[str], marked_stamps: set[float],
                    targets: dict[Path, tuple[str, ...]], budget: int = SPLAT_POINTS) -> dict[Path, dict]:
    """Write the keyframes of a map snapshot to the target folders (`splat.write_splat`)."""
    points, colours = map_points(snapshot, cfg, budget)
    views = keyframe_views(snapshot, keyframe_marks, marked_stamps, cfg.map.conf_threshold)
    return write_splat(targets, views, points, colours)


def export_splat_run(run_dir: str | Path, colmap: str | None, nerfstudio: str | None, all_frames: bool = False,
                     budget: int = SPLAT_POINTS) -> dict[Path, dict]:
    """``pow3rmap export RUN_DIR --colmap DIR --nerfstudio DIR [--all-frames] [--points N]``."""
    from .store import MapSnapshot

    run = Path(run_dir)
    if not run.is_dir():
        raise OutputError("not a run folder", run)
    if budget < 1:
        raise OutputError(f"--points must be at least 1, got {budget}")
    targets = export_targets(colmap, nerfstudio)
    for target in targets:  # before the map is read: a bad folder costs nothing
        check_target(target)
    snapshot = MapSnapshot.load(run / "map.npz")
    cfg = load_config(run / "config.yaml") if (run / "config.yaml").is_file() else Config()
    frames = _required(run / "trajectory.txt")
    marked = {stamp for mark, stamp in read_tum_marks(frames) if mark}
    if not all_frames:
        kf_marks = [mark for mark, _ in read_tum_marks(_required(run / "keyframes.txt"))]
        return export_snapshot(snapshot, cfg, kf_marks, marked, targets, budget)
    posed = read_tum(frames)  # the comment rows (marked frames) are skipped
    points, colours = map_points(snapshot, cfg, budget)
    return write_splat(targets, sequence_views(run, cfg, dict(zip(posed.stamps.tolist(), posed.matrices()))),
                       points, colours)


def _required(path: Path) -> Path:
    if not path.is_file():
        raise OutputError("missing from the run folder", path)
    return path


def run_sequence_path(run: Path) -> str:
    """The sequence a run read (summary.json's ``sequence``), or an `OutputError` saying why it cannot be read
    again: the run came from `pow3rmap.Mapper` (its frames were never files), or the sequence is gone."""
    path = _required(run / "summary.json")
    try:
        seq = json.loads(path.read_text(encoding="utf-8")).get("sequence")
    except (OSError, ValueError, AttributeError) as exc:
        raise OutputError(f"cannot read the run's summary ({exc})", path) from None
    if not isinstance(seq, str) or seq == "pow3rmap.Mapper":
        raise OutputError("the run's frames were handed in by pow3rmap.Mapper and are not on disk; only its "
                          "keyframes can be exported (leave out --all-frames)", path)
    if "://" in seq:
        raise OutputError(f"the run read a camera ({seq}), whose frames cannot be read again; only its keyframes "
                          "can be exported (leave out --all-frames)", path)
    if not Path(seq).exists():
        where = "" if Path(seq).is_absolute() else ", read from the current folder"
        raise OutputError(f"the run's sequence {seq} is gone (summary.json names it{where}): --all-frames reads every "
                          "frame again, since the run keeps only its keyframes' images; leave it out to export "
                          "the keyframes", path)
    return seq


def sequence_views(run: Path, cfg: Config, wanted: dict[float, np.ndarray]) -> Iterator[View]:
    """The frames of the run's sequence at the time stamps ``wanted`` (``{stamp: (4, 4) rigid T_WC}``), read as the
    run read them (config.yaml's data section), in the sequence's order."""
    from ..io.datasets import open_input

    seq = run_sequence_path(run)
    d = cfg.data
    # Every frame at the run's stride, not only its first max_frames: a skipped frame may have moved the end.
    sequence = open_input(seq, format=d.format, calib=d.calib, stride=d.stride, max_frames=None,
                          long_side=d.long_side, multiple=d.multiple, colour_calib=d.colour_calib, settings=cfg.source)
    left = dict(wanted)
    try:
        for read in sequence.reads():
            frame = read.frame
            if frame is None or frame.timestamp not in left:
                continue
            yield View(frame.index, frame.timestamp, left.pop(frame.timestamp), np.asarray(frame.K, np.float64),
                       frame.rgb, frame.depth)
            if not left:
                return
    finally:
        sequence.close()
    raise OutputError(f"the run's sequence {seq} no longer holds {len(left)} of the run's {len(wanted)} posed frames "
                      f"(first missing time stamp {min(left)})", run / "trajectory.txt")
