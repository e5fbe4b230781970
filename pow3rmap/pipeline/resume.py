"""Loading a finished run's map (``map.npz``) as the first keyframes of a new session (`Pipeline.resume_from`), and
that session's first frames until one relocalises against it (`ResumeWindow`)."""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
import torch

from ..config import ResumeConfig
from ..errors import Pow3rmapError
from ..frames import Frame
from ..geometry.camera import backproject_depth
from ..mapping.keyframes import EntryImage, Keyframe, KeyframeMap, MapOnlyKeyframe
from ..mapping.store import KEYFRAME, MapSnapshot
from ..types import Pointmap
from .lost import LostFrames
from .map_stage import KeyframeMaker
from .results import AddedKeyframe, Placed, StepResult
from .state import PipelineStats, TrackingState
from .status import FrameStatus

log = logging.getLogger(__package__)  # the pipeline's logger: log lines name ``pow3rmap.pipeline``


class ResumeError(Pow3rmapError):
    """A resumed session whose first ``resume.window`` frames did not relocalise against the map."""


def load_map(snapshot: MapSnapshot, kmap: KeyframeMap, device: torch.device,
             on_keyframe: Callable[[int], None]) -> None:
    """Add the snapshot's keyframes, then its map-only entries, to the empty ``kmap``, in that run's world
    frame; ``on_keyframe(k)`` sees each keyframe's index as it is added (the backend indexes it)."""
    entries = np.flatnonzero(snapshot.kind == KEYFRAME)
    for i in entries:
        frame, pointmap = stored_entry(snapshot, int(i), device)
        k = kmap.add(Keyframe(int(snapshot.frame_index[i]), float(snapshot.timestamp[i]),
                              snapshot.T_WC[i].copy(), snapshot.K[i].copy(), pointmap, frame))
        on_keyframe(k)
    position = {int(i): k for k, i in enumerate(entries)}  # store entry → keyframe index
    for i in np.flatnonzero(snapshot.kind != KEYFRAME):
        _, pointmap = stored_entry(snapshot, int(i), device)
        kmap.map_only.append(MapOnlyKeyframe(position[int(snapshot.parent[i])], snapshot.T_parent[i].copy(),
                                             int(snapshot.frame_index[i]), float(snapshot.timestamp[i]),
                                             snapshot.K[i].copy(), EntryImage.of(pointmap)))


def stored_entry(snapshot: MapSnapshot, i: int, device: torch.device) -> tuple[Frame, Pointmap]:
    """Entry i rebuilt as a frame and its pointmap on ``device``: colour, and the canonical pointmap's depth as
    the frame's depth (for the sensor front end that is the sensor depth itself)."""
    z = snapshot.depth[i]
    valid = (snapshot.conf[i] > 0) & np.isfinite(z) & (z > 0)
    depth = np.where(valid, z, 0.0).astype(np.float32)
    frame = Frame(int(snapshot.frame_index[i]), float(snapshot.timestamp[i]), snapshot.rgb[i], depth,
                  snapshot.K[i].copy(), None, f"map entry {i}")
    zt = torch.from_numpy(np.ascontiguousarray(z)).to(device)
    X = backproject_depth(zt, torch.from_numpy(snapshot.K[i]).to(device, torch.float32))
    C = torch.from_numpy(np.ascontiguousarray(snapshot.conf[i])).to(device)
    return frame, Pointmap(X=X, C=C, rgb=torch.from_numpy(np.ascontiguousarray(snapshot.rgb[i])).to(device))


class ResumeWindow:
    """A resumed session's frames before one relocalised against the map (``state.resume_left`` of them may
    still try): each is tried like a lost frame (`LostFrames`, neither re-anchored nor given a pose guess;
    ``resume.strict``). ``cfg``: ``resume``; the others are the loop's own objects."""

    def __init__(self, cfg: ResumeConfig, lost: LostFrames, keyframes: KeyframeMaker, state: TrackingState,
                 stats: PipelineStats):
        self.cfg = cfg
        self.lost = lost
        self.keyframes = keyframes
        self.state = state
        self.stats = stats

    def frame(self, frame: Frame, position: int) -> Placed:
        """The ``position``-th frame, tried against the map. Raises `ResumeError` when it is the window's last one,
        none relocalised and ``resume.on_fail`` is ``stop``; ``new_map`` starts a new map at it instead."""
        placed = self.lost.frame(frame, position, "not yet placed against the resumed map", float("nan"),
                                 reinit=False, strict=self.cfg.strict)
        result = placed.result
        if result.status == FrameStatus.RELOCALISED:
            self.state.resume_left, self.stats.relocalised_at = 0, frame.index
            return placed
        self.state.resume_left -= 1
        if self.state.resume_left > 0:
            return placed
        if self.cfg.on_fail == "stop":
            raise ResumeError(f"no frame relocalised against the resumed map within resume.window = "
                              f"{self.cfg.window} frames (the sequence may not see that place; "
                              "resume.on_fail: new_map starts a new map instead)")
        log.warning("frame %d: no frame relocalised against the resumed map in %d frames; a new map starts "
                    "here, disconnected from it", frame.index, self.cfg.window)
        k = self.keyframes.add(frame, result.T_WC)
        return Placed(StepResult(frame.index, frame.timestamp, result.T_WC, FrameStatus.LOST, True,
                                 result.inlier_fraction, result.reason, reference=k), AddedKeyframe(k, tracked=False))
