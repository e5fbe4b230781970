"""The two front ends behind the pipeline's predict → scale → track → decide → map stages.

`IcpFrontEnd` serves the ``sensor`` predictor: its "prediction" is the frame's depth pyramid and it
tracks by point-to-plane ICP. `PointmapFrontEnd` serves two-view predictors (``oracle``, ``pow3r``):
a pass F(I^f, I^k), the scale site, projective matching and the Sim(3) solve, fusion by Eq. 2.
Both expose the same small interface, so the pipeline does not know which it drives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..config import Config
from ..device import open3d_device
from ..frames import Frame
from ..geometry.pointmap import depth_scale_factor, fuse_most_confident
from ..mapping.keyframes import Keyframe
from ..models.base import Pointmap, Predictor
from .icp import ProjectiveIcp
from .pointmap_tracker import PointmapTracker


@dataclass(frozen=True)
class Track:
    """Outcome of tracking a frame against its keyframe.

    Attributes:
        T_kf: (4, 4) float64 pose of the frame in the keyframe camera (Sim(3) as a matrix).
        ok: False when the frame is lost.
        reason: why it is lost.
        score: the keyframe criterion's value (ICP inlier fraction, or ω_k), 0..1.
        detail: front-end specific data needed to update the keyframe.
    """

    T_kf: np.ndarray
    ok: bool
    reason: str
    score: float
    detail: Any = None


class IcpFrontEnd:
    """Sensor depth tracked by coarse-to-fine point-to-plane ICP against the keyframe's depth."""

    def __init__(self, cfg: Config, device: torch.device, predictor: Predictor):
        self.cfg = cfg
        self.predictor = predictor
        self.icp = ProjectiveIcp(cfg.icp, open3d_device(device))
        self._keyframe_pyramid = None

    def start_keyframe(self, frame: Frame, prediction=None) -> Pointmap:
        """The pointmap of a frame that becomes a keyframe; remembers its pyramid as the ICP target."""
        self._keyframe_pyramid = prediction if prediction is not None else self.icp.pyramid(frame.depth, frame.K)
        return self.predictor.keyframe_pointmap(frame)

    def predict(self, frame: Frame, keyframe: Keyframe):
        return self.icp.pyramid(frame.depth, frame.K)

    def scale(self, prediction, frame: Frame):
        return prediction  # sensor depth is metric

    def track(self, prediction, keyframe: Keyframe, T_kf_init: np.ndarray) -> Track:
        r = self.icp.align(prediction, self._keyframe_pyramid, T_kf_init)
        return Track(r.T_target_source, r.ok, r.reason, r.inlier_fraction)

    def is_new_keyframe(self, track: Track) -> bool:
        return track.score < self.cfg.keyframes.min_overlap

    def update_keyframe(self, keyframe: Keyframe, track: Track) -> None:
        """ICP-tracked frames add nothing to the keyframe."""

    def on_lost(self) -> None:
        """ICP keeps no per-frame state."""

    def map_only_pointmap(self, frame: Frame, prediction, track: Track) -> Pointmap | None:
        """ICP-tracked frames never add points to the map."""
        return None


class PointmapFrontEnd:
    """Two-view passes, the scale site, projective matching and Sim(3) tracking (paper Sec. III-B–D)."""

    def __init__(self, cfg: Config, device: torch.device, predictor: Predictor):
        self.cfg = cfg
        self.predictor = predictor
        self.tracker = PointmapTracker(cfg)

    def start_keyframe(self, frame: Frame, prediction=None) -> Pointmap:
        self.tracker.reset()
        if prediction is not None:  # a tracked frame: its own self-view X^f_f of the (scaled) pass
            return Pointmap(X=prediction.X_ii, C=prediction.C_ii, rgb=self._rgb(frame, prediction.X_ii.device))
        pm = self.predictor.keyframe_pointmap(frame)  # a fresh start: the predictor's single-view pass
        if self.cfg.sites.scale:
            pm = Pointmap(X=pm.X * depth_scale_factor(pm.X, self._depth(frame, pm.X), self.cfg.sites.scale_min_pixels),
                          C=pm.C, rgb=pm.rgb)
        return pm

    def predict(self, frame: Frame, keyframe: Keyframe):
        return self.predictor.predict_pair(frame, keyframe.frame)

    def scale(self, prediction, frame: Frame):
        if not self.cfg.sites.scale:
            return prediction
        s = depth_scale_factor(prediction.X_ii, self._depth(frame, prediction.X_ii), self.cfg.sites.scale_min_pixels)
        return prediction.scaled(s)

    def track(self, prediction, keyframe: Keyframe, T_kf_init: np.ndarray) -> Track:
        r = self.tracker.track(prediction, keyframe, T_kf_init)
        return Track(r.T_kf, r.ok, r.reason, r.omega, detail=r)

    def is_new_keyframe(self, track: Track) -> bool:
        return track.score < self.cfg.keyframes.omega_threshold

    def update_keyframe(self, keyframe: Keyframe, track: Track) -> None:
        """Eq. 2: per pixel, the keyframe keeps the most confident prediction it has received."""
        pm = keyframe.pointmap
        X, C = fuse_most_confident(pm.X, pm.C, track.detail.X_kk, track.detail.C_kk)
        keyframe.pointmap = Pointmap(X=X, C=C, rgb=pm.rgb)

    def on_lost(self) -> None:
        """A lost frame's matches are no warm start for the next one: start from the identity again."""
        self.tracker.reset()

    def map_only_pointmap(self, frame: Frame, prediction, track: Track) -> Pointmap | None:
        """The frame's (scaled) self-view pointmap when ω_k says it overlaps its keyframe only partly."""
        kf = self.cfg.keyframes
        if not kf.map_only or not (kf.omega_threshold <= track.score < kf.map_only_omega):
            return None
        return Pointmap(X=prediction.X_ii, C=prediction.C_ii, rgb=self._rgb(frame, prediction.X_ii.device))

    @staticmethod
    def _depth(frame: Frame, like: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(frame.depth).to(like.device, like.dtype)

    @staticmethod
    def _rgb(frame: Frame, device: torch.device) -> torch.Tensor:
        return torch.from_numpy(frame.rgb).to(device)


def make_frontend(cfg: Config, device: torch.device, predictor: Predictor):
    """The front end that pairs with the predictor's ``tracking`` kind."""
    if predictor.tracking == "icp":
        return IcpFrontEnd(cfg, device, predictor)
    return PointmapFrontEnd(cfg, device, predictor)
