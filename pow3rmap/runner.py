"""``pow3rmap run``: open a sequence, drive the pipeline, write the outputs of the run.

Outputs (all in the output folder, written into a staging folder first and moved in only when
complete, so a folder never holds half-written files):

- ``trajectory.txt``  TUM format, one line per processed frame (dataset time stamps); a frame whose pose
                      nothing verified is a ``# <mark> <row>`` comment (`Pipeline.frame_marks`)
- ``keyframes.txt``   TUM format, keyframes only (one that no edge joins to the map is a ``# disconnected`` comment)
- ``pointcloud.ply``  coloured raw union of the map's entries, averaged per voxel
- ``mesh.ply``        TSDF fusion of the same entries (``tsdf.mesh_at_end``, default on; ``--no-mesh``)
- ``surface.ply``     the mesh's vertices as a coloured cloud: points sampled on the fused surface
- ``map.npz``         the keyframe store (`pow3rmap.mapping.store`), from which ``export`` rebuilds maps
- ``summary.json``    counts, timings, model, device, version
- ``config.yaml``     the resolved configuration
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from .version import __version__
from .config import Config
from .errors import DatasetError
from .mapping.export import export_mesh, export_point_cloud, fusion_noise
from .outputs import (MESH_FILES, OutputError, check_output_dir, estimated_output_bytes, low_space_warning,
                      make_staging, missing_parents, remove_staging)
from .run_hooks import RunObservers, progress_bar, resume_map, short_count

log = logging.getLogger(__name__)

def bundled_sample() -> Path:
    """Path of the small sequence shipped with pow3rmap (ICL-NUIM livingroom1, 40 frames)."""
    return Path(str(resources.files("pow3rmap") / "data" / "sample_icl_livingroom1"))


@dataclass
class RunReport:
    """What `run_sequence` returns: the summary written to summary.json and how the run ended.

    Attributes:
        summary: summary.json's content.
        out_dir: the output folder (every output is in place, unless output_error says otherwise).
        interrupted: the run was stopped (Ctrl-C, SIGTERM) before the end of the sequence; the outputs hold
            the frames processed so far.
        output_error: an output that could not be made (an empty mesh) or written (a full disk), naming it and
            why (the other outputs are in place), or None.
    """

    summary: dict
    out_dir: Path
    interrupted: bool = False
    output_error: OutputError | None = None
    terminated: bool = False  # stopped by SIGTERM (`pow3rmap.errors.Terminated`) rather than Ctrl-C

    @property
    def mesh_error(self) -> OutputError | None:
        """`output_error` by its former name (it was only ever the mesh's)."""
        return self.output_error

    @property
    def exit_code(self) -> int:
        """0, or 130 after Ctrl-C and 143 after SIGTERM (128 + the signal), the outputs written either way."""
        return 143 if self.terminated else 130 if self.interrupted else 0


def run_sequence(cfg: Config, seq: str | None, out: str | None, show_progress: bool = False,
                 overwrite: bool = False, record: str | None = None, viewer=None) -> RunReport:
    """Run SLAM on ``seq`` (default: the bundled sample) and write the outputs to ``out``.

    ``record`` names a rerun recording to write; ``viewer`` is a started `pow3rmap.viewer.live.LiveViewer`
    (or anything with its ``on_step`` and ``finish``), fed every processed frame and the final map. The
    caller started it, so that its page can be opened before the run begins, and the caller closes it.

    Raises:
        Pow3rmapError: bad input (before anything runs), or a sequence with no usable frame.
        Exception: whatever stopped the run; the outputs of the frames before it are written first.
    """
    from .device import deterministic_open3d

    with deterministic_open3d(cfg.runtime.deterministic):
        return _run(cfg, seq, out, show_progress, overwrite, record, viewer)


def _run(cfg: Config, seq: str | None, out: str | None, show_progress: bool, overwrite: bool,
         record: str | None, viewer) -> RunReport:
    import torch

    from .device import resolve_device
    from .io.datasets import open_input

    # The argument as given, not as a Path: a camera URL (realsense://SERIAL) would lose its '//'.
    seq_arg = str(seq) if seq is not None else str(bundled_sample())
    out_dir = Path(out) if out is not None else Path("runs") / default_run_name(seq_arg)
    check_output_dir(out_dir, overwrite)
    device = resolve_device(cfg.runtime.device)
    if cfg.runtime.threads is not None:
        torch.set_num_threads(cfg.runtime.threads)
    d = cfg.data
    sequence = open_input(seq_arg, format=d.format, calib=d.calib, stride=d.stride, max_frames=d.max_frames,
                          long_side=d.long_side, multiple=d.multiple, colour_calib=d.colour_calib, settings=cfg.source)
    made = missing_parents(out_dir)
    try:
        check_room(out_dir, cfg, sequence)  # before the first frame: the folder can be made, the disk has room
        return _run_on(sensor_noise_of(cfg, sequence), sequence, seq_arg, out_dir, device, show_progress, record,
                       viewer)
    finally:
        sequence.close()  # a camera or a recording file is released whatever happened
        remove_staging(out_dir, made)  # a run that wrote nothing leaves nothing, not even the parents it made


def check_room(out_dir: Path, cfg: Config, sequence) -> None:
    """Make ``out_dir``'s staging folder now, so that a folder that cannot be written is one line before the first
    frame, not a traceback after the last (it stays, for `write_outputs`); warn when its disk has less room than
    the outputs of ``sequence``'s frames should take (`outputs.estimated_output_bytes`; a live camera without
    max_frames has no length, so no estimate)."""
    make_staging(out_dir)
    frames = len(sequence)
    if frames <= 0:
        return
    resumed = Path(cfg.resume.map) if cfg.resume.map is not None else None
    need = estimated_output_bytes(frames, *sequence.out_shape, mesh=cfg.tsdf.mesh_at_end,
                                  resumed_map_bytes=resumed.stat().st_size if resumed and resumed.is_file() else 0)
    warning = low_space_warning(out_dir.absolute(), need)
    if warning is not None:
        log.warning("%s", warning)


def sensor_noise_of(cfg: Config, sequence) -> Config:
    """``cfg`` with ``depth_noise.model: auto`` resolved: the model the sequence's calibration file names for its
    sensor, else `depth_noise.DEFAULT_MODEL`; config.yaml then records what the run used."""
    import dataclasses

    from .geometry.depth_noise import DEFAULT_MODEL

    if cfg.depth_noise.model != "auto":
        return cfg
    named = getattr(getattr(sequence, "calibration", None), "depth_noise", None)
    return dataclasses.replace(cfg, depth_noise=dataclasses.replace(cfg.depth_noise, model=named or DEFAULT_MODEL))


def default_run_name(seq: str | Path) -> str:
    """The folder under ``runs/`` a run of ``seq`` writes to without ``--out``: a sequence folder's or recording's
    name, and for a camera URL its scheme and what follows (``realsense://`` → ``realsense``,
    ``realsense://123`` → ``realsense-123``)."""
    text = str(seq)
    scheme, separator, rest = text.partition("://")
    if not separator:
        return Path(text).name
    rest = "".join(c if c.isalnum() or c in "-_." else "-" for c in rest.strip("/"))
    return f"{scheme}-{rest}" if rest else scheme


def _run_on(cfg: Config, sequence, seq: str, out_dir: Path, device, show_progress: bool,
            record: str | None, viewer) -> RunReport:
    from .pipeline import Pipeline, check_ground_truth

    pipeline = Pipeline(cfg, device, spill_dir=out_dir.absolute().parent)
    check_ground_truth(sequence, pipeline.predictor)  # one warning, or an error when the GT covers no frame
    resume_map(pipeline, cfg, sequence.out_shape)
    observers = RunObservers(pipeline, record, viewer, cfg.map.conf_threshold,
                             progress_bar(len(sequence), show_progress))
    ending = _drive(cfg, sequence, pipeline, observers)
    if not pipeline.results:
        if ending.crash is not None:
            raise ending.crash
        raise DatasetError(f"{seq}: no frame of the sequence has valid depth; nothing to map")
    summary = run_summary(cfg, seq, sequence, device, pipeline, ending)
    observers.finish()
    try:
        output_error = write_outputs(out_dir, cfg, pipeline, summary)
    finally:
        pipeline.close()  # the spill file: nothing reads the map any more
    if ending.crash is not None:
        raise ending.crash  # the outputs of the frames before it are in place
    return RunReport(summary, out_dir, ending.interrupted, output_error, ending.terminated)


@dataclass
class RunEnding:
    """How `_drive`'s loop ended: stopped early (Ctrl-C or SIGTERM), by which exception, after how long."""

    interrupted: bool = False
    terminated: bool = False
    crash: Exception | None = None
    wall_s: float = 0.0
    dropped_frames: int = 0


def _drive(cfg: Config, sequence, pipeline, observers: RunObservers) -> RunEnding:
    """Feed the sequence's frames (paced, read ahead as ``cfg.source`` says) through ``pipeline``; an interrupt
    or crash after the first frame is kept in the result so that the frames before it can be written."""
    from .errors import Terminated
    from .io.prefetch import Prefetcher, paced
    from .pipeline import ResumeError

    ending = RunEnding()
    reads = sequence.reads()
    if cfg.source.realtime and not sequence.live:
        reads = paced(reads)  # a recording or folder delivered as its camera did
    reader = None
    if cfg.source.prefetch > 0:
        reader = Prefetcher(reads, cfg.source.prefetch, "realtime" if cfg.source.realtime else "block")
    t0 = time.perf_counter()
    try:
        # Finishes a background solve whatever happens: the poses are final.
        pipeline.run(reader if reader is not None else reads, observers.on_step)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (Terminated)
        if not pipeline.results:
            raise  # stopped before its first frame: nothing to write, and no 'invalid depth' error to report
        ending.interrupted, ending.terminated = True, isinstance(exc, Terminated)
        log.warning("%s: writing the %d frames processed so far",
                    "terminated" if ending.terminated else "interrupted", len(pipeline.results))
    except ResumeError:
        raise  # the new session never joined the map: nothing of it to write
    except Exception as exc:  # noqa: BLE001 - kept, written down with the outputs, then raised again by _run_on
        ending.interrupted, ending.crash = True, exc
        log.error("run stopped by %s: %s; writing the %d frames processed so far", type(exc).__name__, exc,
                  len(pipeline.results))
    finally:
        if reader is not None:
            reader.close()
        observers.close_progress()
    ending.wall_s = time.perf_counter() - t0
    ending.dropped_frames = reader.dropped if reader is not None else 0
    return ending


def run_summary(cfg: Config, seq: str, sequence, device, pipeline, ending: RunEnding) -> dict:
    """summary.json's content (before the output timings `write_outputs` adds), in its order: the one place
    its keys are put together (the pipeline's counts are `Pipeline.stats`; the front end, the hybrid mode's ICP
    frames and the backend each report their own section)."""
    wall_s = ending.wall_s
    stats = pipeline.stats
    summary = {
        "version": __version__,
        "sequence": seq,
        "format": sequence.format,
        "model": cfg.model.name,
        "device": str(device),
        "frames": len(pipeline.results),
        "keyframes": len(pipeline.map),
        "keyframe_edges": pipeline.keyframe_edges,
        "lost_frames": stats.lost_frames,
        **mark_summary(pipeline.frame_marks()),
        "skipped_frames": stats.skipped_frames,
        "dropped_frames": ending.dropped_frames,
        "frames_without_gt": stats.frames_without_gt,
        "interrupted": ending.interrupted,
        "wall_s": wall_s,
        "fps": len(pipeline.results) / wall_s if wall_s > 0 else float("nan"),
        "stage_ms": pipeline.timer.means_ms(),
        "profile": cfg.runtime.profile,  # stage_ms measured with the device synchronised at every stage boundary
        "image_size": list(sequence.out_shape),
        **({"resumed_map": cfg.resume.map, "resumed_keyframes": stats.resumed_keyframes,
            "relocalised_at": stats.relocalised_at} if cfg.resume.map is not None else {}),
        "relocalisations": stats.relocalisations,
        "retracked_frames": stats.retracked_frames,
        "revisits": stats.revisits,
        "map_only_redundant": stats.map_only_redundant,
        "map_only_entries": len(pipeline.map.map_only),
        "spilled_entries": pipeline.map_entries.spilled_entries,
        "spill_refused": pipeline.map_entries.spill_refused,
        **pipeline.frontend.summary(),  # ``tracking``, where the front end counts what its checks did
        **({"hybrid": pipeline.hybrid.summary()} if pipeline.hybrid is not None else {}),
        **({"backend": pipeline.backend.summary()} if pipeline.backend is not None else {}),
    }
    if ending.crash is not None:
        summary["error"] = f"{type(ending.crash).__name__}: {ending.crash}"
    return summary


def write_outputs(out_dir: Path, cfg: Config, pipeline, summary: dict) -> OutputError | None:
    """Write every output into a staging folder, then move the complete files into ``out_dir``.

    The small files first (trajectory.txt, keyframes.txt, config.yaml, and summary.json listing the products as
    pending), then map.npz, pointcloud.ply, the mesh and its surface cloud, then summary.json again. A file that
    cannot be made (an empty TSDF) or written (no room) costs only itself: the others are moved in, summary.json
    names it under ``output_errors`` (and an empty or unwritten mesh as ``mesh_error``), and the error returned
    for the caller to report names it, why, and the space left. ``summary["output_s"]`` gets each product's
    seconds (store, cloud, mesh: TSDF, clean-up and both files).
    """
    from .run_outputs import StagedOutputs

    out_dir = out_dir.absolute()
    files = StagedOutputs(out_dir, make_staging(out_dir))
    try:
        _write_small_files(files, cfg, pipeline, summary)
        summary["output_s"] = _write_products(files, cfg, pipeline, summary)
        files.write_summary(summary)
        files.move_in()
    finally:
        files.discard()
    return files.error()


def _write_small_files(files, cfg: Config, pipeline, summary: dict) -> None:
    """trajectory.txt, keyframes.txt, config.yaml and a first summary.json: what a full disk must not cost."""
    from .geometry.lie import rigid_matrices
    from .io.trajectory import Trajectory, write_tum

    res, kfs = pipeline.results, list(pipeline.map)
    files.write(("trajectory.txt",), lambda staging: write_tum(
        staging / "trajectory.txt",
        Trajectory.from_matrices(np.array([r.timestamp for r in res]), rigid_matrices(pipeline.poses())),
        marks=pipeline.frame_marks()))  # marked frames are comments: TUM readers skip them
    files.write(("keyframes.txt",), lambda staging: write_tum(
        staging / "keyframes.txt",
        Trajectory.from_matrices(np.array([k.timestamp for k in kfs]), rigid_matrices([k.T_WC for k in kfs])),
        marks=pipeline.keyframe_marks()))  # a keyframe no edge joins to the map: a comment too
    files.write_text("config.yaml", cfg.to_yaml())
    products = ("map.npz", "pointcloud.ply") + (MESH_FILES if cfg.tsdf.mesh_at_end else ())
    files.write_summary(summary, pending=products)


def _write_products(files, cfg: Config, pipeline, summary: dict) -> dict[str, float]:
    """map.npz, pointcloud.ply, and unless --no-mesh mesh.ply and surface.ply, each on its own; their seconds."""
    from .device import open3d_threads, release_free_host_memory
    from .mapping.store import MapSnapshot

    seconds: dict[str, float] = {}
    release_free_host_memory()  # the loop's freed per-frame buffers, before the products allocate theirs
    t0 = time.perf_counter()
    snapshot = MapSnapshot.from_keyframes(pipeline.map, cfg.to_yaml())
    files.write(("map.npz",), lambda staging: snapshot.save(staging / "map.npz"))
    t1 = time.perf_counter()
    points = files.write(("pointcloud.ply",), lambda staging: export_point_cloud(
        snapshot, staging / "pointcloud.ply", cfg.map.conf_threshold, cfg.map.voxel_size, cfg.map.depth_max,
        fusion_noise(cfg)))
    if points is not None:
        summary["map_points"] = points
    seconds.update(store=t1 - t0, cloud=time.perf_counter() - t1)
    if not cfg.tsdf.mesh_at_end:
        return seconds
    release_free_host_memory()  # the raw union's working arrays
    t0 = time.perf_counter()
    # Every Open3D thread: the mesh is put in a canonical order, so threads cannot change the files.
    with open3d_threads(cfg.runtime.threads):
        counts = files.write(MESH_FILES, lambda staging: export_mesh(
            snapshot, staging / "mesh.ply", cfg.tsdf, cfg.tsdf.conf_threshold, pipeline.device,
            surface=staging / "surface.ply"))
    seconds["mesh"] = time.perf_counter() - t0
    if counts is not None:
        summary["mesh_faces"], summary["surface_points"] = counts
    elif "mesh.ply" in files.failed:
        summary["mesh_error"] = str(OutputError(files.failed["mesh.ply"], files.out_dir / "mesh.ply"))
    return seconds


def mark_summary(marks: list[str]) -> dict:
    """summary.json's ``posed_frames`` (the rows of trajectory.txt that are not comments) and ``frame_marks``
    (how many frames have each mark) for the (N,) marks of `Pipeline.frame_marks`."""
    from .pipeline import FRAME_MARKS

    return {"posed_frames": sum(not m for m in marks),
            "frame_marks": {word: sum(m == word for m in marks) for word in FRAME_MARKS}}


_short = short_count  # the progress bar's number format, imported by tests from here
