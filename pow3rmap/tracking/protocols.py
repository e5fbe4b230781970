"""The plug-in seams of the pipeline, as Protocols.

`FrontEnd` is what `pow3rmap.pipeline.Pipeline` calls for each frame (the paper's Fig. 2: predict → scale →
track → decide → map). `PairSource` is what `pow3rmap.backend.Backend` needs of the same object to build
edges and verify loops. Two classes implement both (`pow3rmap.tracking.frontends`): `IcpFrontEnd` (sensor
depth, ICP) and `PointmapFrontEnd` (two-view passes, Sim(3) tracking).

What differs between front ends is declared as attributes, never read from a name:

- ``learned_confidence``: C is a learned confidence (the backend weights matches by Eq. 7's Q) rather than a
  valid-depth indicator (Q ≡ 1).
- ``metric_depth``: the points are metric, so ``backend.scale: auto`` holds every keyframe's scale at 1.
- ``needs_initial_pose``: a keyframe pair can be matched only from a relative pose (no two-view pass relates
  them), so loop candidates get a measured pose first.
- ``solve_policy``: ``backend.solve: auto`` resolves to this (``every_keyframe`` or ``on_loop``).
- ``pixel_stride``, ``correspondences``: ``backend.pixel_stride`` and ``backend.max_correspondences`` when
  they are null.
- ``two_view``: the front end runs network passes (hybrid mode alternates them with ICP frames).
- ``concurrent_backend``: the backend's keyframe work (edges, loop verification) needs no network pass and the
  front end's tracking reads no keyframe's world pose, so that work may run beside tracking (``backend.mode:
  auto`` resolves to ``deferred``).
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np
import torch

from ..frames import Frame
from ..mapping.keyframes import Keyframe
from ..types import PairPass, Pointmap, Track


class PairSource(Protocol):
    """What the backend asks of a front end: edge passes between keyframes and relative poses."""

    learned_confidence: bool
    metric_depth: bool
    needs_initial_pose: bool
    solve_policy: Literal["every_keyframe", "on_loop"]
    pixel_stride: int
    correspondences: int

    @property
    def concurrent_backend(self) -> bool: ...

    def pair_pass(self, kf_i: Keyframe, kf_j: Keyframe, T_ij: np.ndarray,
                  pixels: torch.Tensor | None = None) -> PairPass:
        """The direction i ← j: keyframe i's points and keyframe j's points in camera i (``T_ij``: the
        current relative pose, which front ends without a two-view pass need; ``pixels``: (M,) flat pixels of
        j to keep, which a front end may ignore)."""
        ...

    def relative_pose(self, kf_c: Keyframe, kf_k: Keyframe, features_c=None, features_k=None) -> np.ndarray | None:
        """(4, 4) float64 T_ck measured between two keyframes, or None when it cannot be measured."""
        ...

    def fresh_pointmap(self, frame: Frame) -> Pointmap:
        """The canonical pointmap of ``frame`` alone (a single-view pass, scaled; or its sensor depth): a
        relocalised frame's keyframe pointmap."""
        ...

    def low_texture(self, features) -> bool:
        """Too little texture in these features (a keyframe's or a lost frame's) for retrieval: the backend then
        takes candidates from the poses, verified by `relative_pose`."""
        ...


class FrontEnd(PairSource, Protocol):
    """What the pipeline calls for each frame."""

    two_view: bool
    reuses_keyframes: bool  # a revisit may make an existing keyframe current again (`pipeline.revisit`)

    def predict(self, frame: Frame, keyframe: Keyframe):
        """The front end's prediction for ``frame`` (a two-view pass against the keyframe, or the frame's
        depth pyramid)."""
        ...

    def scale(self, prediction, frame: Frame):
        """The scale site (paper Eq. 1): the prediction in the sensor's metric scale."""
        ...

    def track(self, prediction, keyframe: Keyframe, T_kf_init: np.ndarray, T_kf_prev: np.ndarray) -> Track:
        """Track the frame against ``keyframe`` from ``T_kf_init`` (the motion prior); ``T_kf_prev`` is the
        last frame's pose relative to the keyframe (a second start for locally converging trackers)."""
        ...

    def is_new_keyframe(self, track: Track) -> bool:
        """The keyframe criterion (ω_k, or the ICP overlap) says the frame starts a new keyframe."""
        ...

    def start_keyframe(self, frame: Frame, prediction=None, pointmap: Pointmap | None = None) -> Pointmap:
        """The pointmap of a frame that becomes the current keyframe (from its tracking ``prediction``, an
        accepted relocalisation's ``pointmap``, or a fresh single-view pass)."""
        ...

    def update_keyframe(self, keyframe: Keyframe, track: Track) -> None:
        """Fuse a tracked frame into its keyframe (Eq. 2), or nothing."""
        ...

    def reuse_keyframe(self, keyframe: Keyframe) -> None:
        """Make an existing keyframe the current one again (a revisit; called only when ``reuses_keyframes``)."""
        ...

    def wants_map_only(self, track: Track) -> bool:
        """Does a frame tracked as ``track`` qualify as a map-only keyframe (paper Sec. III-F)?"""
        ...

    def map_only_pointmap(self, frame: Frame, prediction) -> Pointmap:
        """The pointmap a qualifying frame is kept with as a map-only keyframe."""
        ...

    def keyframe_features(self):
        """Features kept with the current keyframe for retrieval and loop verification, or None."""
        ...

    def frame_features(self, prediction):
        """Features of a lost frame that relocalisation can reuse, or None."""
        ...

    def release_caches(self) -> None:
        """Drop what is kept only to go faster (a run has ended; the caches fill again if it goes on)."""
        ...

    def caches(self) -> list[tuple[object, int]]:
        """(owner, bytes) of what is kept only to go faster, for the memory ledger."""
        ...

    def on_lost(self) -> None:
        """Forget per-frame state after a lost frame."""
        ...

    def summary(self) -> dict:
        """Entries for summary.json."""
        ...
