"""Where a pipeline's memory is: the bytes it holds, by kind and device, each buffer counted once.

`account` walks what a `Pipeline` keeps (docs/map.md §What a map entry holds):

- ``keyframe images``: each keyframe's source frame, colour and sensor depth (host);
- ``keyframe pointmaps``: its canonical pointmap, points and confidence (the colour is the frame's);
- ``keyframe features``: its SIFT, and the retrieval descriptors the backend keeps per keyframe;
- ``map-only images``: each map-only entry's `EntryImage` (depth in millimetres, confidence, colour), on
  ``disk`` when spilled (`mapping.spill`);
- ``backend edges``: both directions' correspondences (pixels and weights) of every edge;
- ``pyramid caches``: the ICP pyramids the sensor front end keeps (its current target and recent loop
  candidates) and their geometric features;
- ``frames kept``: lost frames held for tracking again after a relocalisation.

Host memory is keyed by its address, so a tensor that shares a NumPy array (a keyframe pointmap's colour is
its frame's) is counted once. What is not here: the allocator's free lists, the libraries' own state
(the retrieval's inverted file, Open3D, torch), and the per-frame results (a few hundred bytes a frame).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch

KINDS = ("keyframe images", "keyframe pointmaps", "keyframe features", "map-only images", "backend edges",
         "pyramid caches", "frames kept")


class Ledger:
    """Bytes per (kind, device), each buffer counted once."""

    def __init__(self) -> None:
        self.bytes: dict[tuple[str, str], int] = defaultdict(int)
        self._seen: set[tuple[str, int]] = set()

    def add(self, kind: str, obj, where: str | None = None) -> None:
        """Count a tensor, a NumPy array, or the arrays of features (LocalFeatures); ``where`` names the place
        of a tensor's bytes instead of its device (``disk``: memory maps of a spill file)."""
        if obj is None:
            return
        if isinstance(obj, torch.Tensor):
            device = where or ("host" if obj.device.type == "cpu" else str(obj.device))
            self._count(kind, device, obj.untyped_storage().data_ptr(), obj.untyped_storage().nbytes())
        elif isinstance(obj, np.ndarray):
            base = obj if obj.base is None or not isinstance(obj.base, np.ndarray) else obj.base
            self._count(kind, "host", base.__array_interface__["data"][0], base.nbytes)
        elif hasattr(obj, "descriptors"):  # LocalFeatures
            for array in (obj.descriptors, obj.keypoints, getattr(obj, "strength", None)):
                self.add(kind, array)

    def add_owner(self, kind: str, owner, nbytes: int) -> None:
        """Count ``nbytes`` held in host buffers of a live object (a pyramid's Open3D images), once per object."""
        self._count(kind, "host", id(owner), int(nbytes))

    def _count(self, kind: str, device: str, address: int, nbytes: int) -> None:
        if (device, address) not in self._seen:
            self._seen.add((device, address))
            self.bytes[(kind, device)] += nbytes

    def total(self, kind: str | None = None, device: str | None = None) -> int:
        return sum(b for (k, d), b in self.bytes.items() if (kind is None or k == kind) and (device is None or d == device))


def account(pipeline) -> Ledger:
    """The `Ledger` of what ``pipeline`` (a `Pipeline`) holds now, by the kinds of the module docstring."""
    ledger = Ledger()
    for kf in pipeline.map.keyframes:
        if kf.frame is not None:
            ledger.add("keyframe images", kf.frame.rgb)
            ledger.add("keyframe images", kf.frame.depth)
        for t in kf.pointmap.held():
            ledger.add("keyframe pointmaps", t)
        ledger.add("keyframe features", kf.features)
    for mo in pipeline.map.map_only:
        for t in (mo.image.depth_mm, mo.image.conf, mo.image.rgb):
            ledger.add("map-only images", t, "disk" if mo.image.spilled else None)
    backend = pipeline.backend
    if backend is not None:
        for edge in backend.graph.edges:
            for d in (edge.forward, edge.backward):
                for t in (d.pix_j, d.pix_i, d.q):
                    ledger.add("backend edges", t)
        for features in backend.edges.features.values():
            ledger.add("keyframe features", features)
    for owner, nbytes in pipeline.frontend.caches():
        ledger.add_owner("pyramid caches", owner, nbytes)
    for lost in pipeline.state.lost_recent:
        ledger.add("frames kept", lost.frame.rgb)
        ledger.add("frames kept", lost.frame.depth)
        pyramid = getattr(lost.prediction, "pyramid", None)
        if pyramid is not None:
            ledger.add_owner("frames kept", pyramid, pyramid.nbytes)
    return ledger


def per_entry(ledger: Ledger, keyframes: int, map_only: int) -> dict[str, float]:
    """Bytes per keyframe (its images, pointmap, features and its share of the edges) and per map-only entry."""
    kf = sum(ledger.total(k) for k in ("keyframe images", "keyframe pointmaps", "keyframe features", "backend edges"))
    return {"keyframe": kf / max(keyframes, 1), "map-only": ledger.total("map-only images") / max(map_only, 1)}
