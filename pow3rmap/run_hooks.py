"""What `pow3rmap run` wires around the pipeline besides the loop itself: resuming a finished run's map, and
the observers of each step (a rerun recording, the live viewer, the progress bar)."""

from __future__ import annotations

from pathlib import Path

from .config import Config


def resume_map(pipeline, cfg: Config, image_size: tuple[int, int]) -> None:
    """Continue ``cfg.resume.map`` (if set) in ``pipeline``, after `resumable_map`'s checks."""
    if cfg.resume.map is not None:
        pipeline.resume_from(resumable_map(Path(cfg.resume.map), cfg, image_size))


def resumable_map(path: Path, cfg: Config, image_size: tuple[int, int]):
    """The map to resume, checked against this run: same map format version (`MapSnapshot.load`), the same
    front end, and the same network resolution. Each refusal is one line naming the map file."""
    import yaml

    from .mapping.store import MapFileError, MapSnapshot

    if path.is_dir():
        path = path / "map.npz"
    snapshot = MapSnapshot.load(path)
    try:
        model = (yaml.safe_load(snapshot.config_yaml) or {}).get("model", {}).get("name")
    except (yaml.YAMLError, AttributeError):
        model = None
    if model != cfg.model.name:
        raise MapFileError(f"a map of a --model {model} run cannot be resumed with --model {cfg.model.name} "
                           "(its pointmaps and confidences come from that front end)", path)
    if tuple(snapshot.depth.shape[1:]) != tuple(image_size):
        h, w = snapshot.depth.shape[1:]
        raise MapFileError(f"the map's keyframes are {w}x{h} and this sequence's frames {image_size[1]}x"
                           f"{image_size[0]}: resume with the same data.long_side and camera", path)
    return snapshot


class RunObservers:
    """The recording (``record``: a rerun file to write, or None), the live viewer (started by the caller, or
    None) and the progress bar (a tqdm, or None) of one run, fed every processed frame and the final map."""

    def __init__(self, pipeline, record: str | None, viewer, conf_threshold: float, progress=None):
        self.pipeline, self.viewer, self.progress = pipeline, viewer, progress
        self.recording = None
        if record is not None:
            from .viewer.recording import RunRecording

            self.recording = RunRecording(record, conf_threshold)
        if viewer is not None:
            viewer.watch(pipeline.map)  # its keyframes (a resumed map's already) and map-only keyframes, as they come

    def on_step(self, outcome) -> None:
        if self.recording is not None and outcome.result is not None:
            self.recording.on_step(outcome)
        if self.viewer is not None and outcome.result is not None:
            self.viewer.on_step(outcome)  # hands over references; the viewer draws on its own thread
        if self.progress is not None:
            p = self.pipeline
            self.progress.update(1)
            self.progress.set_postfix(kf=len(p.map), pts=short_count(p.map_points), lost=p.stats.lost_frames,
                                      state=outcome.status)

    def close_progress(self) -> None:
        if self.progress is not None:
            self.progress.close()

    def finish(self) -> None:
        """Hand the final map and poses to the recording and the viewer."""
        p = self.pipeline
        if self.recording is not None:
            self.recording.finish(p.map, p.poses(), p.results[-1].index)
        if self.viewer is not None:
            self.viewer.finish(p.map, p.poses(), p.results[-1].index)


def short_count(n: int) -> str:
    """1234567 -> '1.2M' (progress-bar width)."""
    return f"{n / 1e6:.1f}M" if n >= 1e6 else f"{n / 1e3:.0f}k" if n >= 1e3 else str(n)


def progress_bar(total: int, enabled: bool):
    """A tqdm bar over ``total`` frames, or None when not ``enabled``."""
    if not enabled:
        return None
    from tqdm import tqdm

    # tqdm's rate is the FPS; None: off when stderr is not a terminal.
    return tqdm(total=total, unit="frame", dynamic_ncols=True, leave=False, disable=None)
