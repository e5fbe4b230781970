"""The keyframes' anchored depths and canonical confidences as the solve reads them, resident on the device.

A keyframe's row (`anchored_rows`) is its pointmap's depth along each pixel's ray, replaced by the sensor's
depth where the sensor has data when the depth is anchored (``sites.anchor``), with its canonical confidence.
`AnchoredPlanes` keeps every keyframe's row in two device planes, so a solve reads them in place
(`solver.KeyframeData.rows`); the anchored copy never leaves the backend.
"""

from __future__ import annotations

import threading

import torch

from ..mapping.keyframes import Keyframe


def sensor_depth(kf: Keyframe, device: torch.device) -> torch.Tensor | None:
    """(P,) float32 the keyframe's sensor depth on ``device`` (0 = no data); None without a source frame."""
    if kf.frame is None:
        return None
    return torch.from_numpy(kf.frame.depth).reshape(-1).to(device, torch.float32)


def anchored_rows(kf: Keyframe, anchor: bool, device: torch.device,
                  sensor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(P,) float32 ray-constrained depth (the sensor's where it has data, when ``anchor``; 0 = no point) and
    (P,) float32 canonical confidence of one keyframe. ``sensor``: its `sensor_depth` when the caller holds it
    on the device already (else it is uploaded here)."""
    z = kf.pointmap.X[..., 2].reshape(-1).to(device, torch.float32)
    C = kf.pointmap.C.reshape(-1).to(device, torch.float32)
    z = torch.where(torch.isfinite(z) & (C > 0), z, torch.zeros_like(z))
    if anchor:
        sensor = sensor if sensor is not None else sensor_depth(kf, device)
        if sensor is not None:
            z = torch.where(sensor > 0, sensor, z)
    return z, C


class AnchoredPlanes:
    """Every keyframe's anchored depth and canonical confidence (`anchored_rows`), resident on the device in
    two (capacity, P) float32 planes, so a solve reads them in place (`KeyframeData.rows`) instead of uploading
    or stacking them.

    A keyframe's row is built once per pointmap: a two-view keyframe's pointmap is replaced while frames fuse
    into it, and its next snapshot writes it again. Rows are never overwritten: a rebuilt row goes to a fresh
    slot, so a solve running on the worker thread (``backend.mode: thread``) keeps reading the rows of its own
    snapshot, as it did from a private copy. When the planes are full, the live rows are copied into new planes
    1.5× their number (the abandoned slots are dropped then), so the copies cost O(1) rows per row written.

    Sensor depths are uploaded once per keyframe and kept on the device while that keyframe's pointmap still
    changes (a re-anchoring then needs no upload); a snapshot that finds a keyframe's pointmap unchanged
    drops its sensor copy (re-uploaded should it ever change again), so only the keyframes being fused hold
    one (~1 at a time).
    """

    GROWTH = 1.5
    MIN_CAPACITY = 16

    def __init__(self, anchor: bool, device: torch.device):
        self.anchor, self.device = anchor, device
        self.depth: torch.Tensor | None = None  # (capacity, P) float32
        self.confidence: torch.Tensor | None = None
        self._used = 0  # slots written in the current planes
        self._slot: dict[int, int] = {}  # keyframe → its row
        self._source: dict[int, object] = {}  # keyframe → the pointmap its row was built from
        self._sensor: dict[int, torch.Tensor | None] = {}  # keyframe → its sensor depth on the device
        self._lock = threading.Lock()  # the front end's thread and the solve worker both take snapshots

    def planes(self, keyframes: list[tuple[int, Keyframe]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> depth, confidence (capacity, P) float32 and rows (n,) int64 (device): the row of each given
        (index, keyframe), built or rebuilt first where its pointmap is new."""
        with self._lock:
            stale = []
            for k, kf in keyframes:
                if self._source.get(k) is kf.pointmap:
                    self._sensor.pop(k, None)  # unchanged since its row was built: its pointmap has settled
                else:
                    stale.append((k, kf))
            if stale:
                self._write(stale)
            rows = torch.tensor([self._slot[k] for k, _ in keyframes], dtype=torch.int64).to(self.device)
            assert self.depth is not None and self.confidence is not None  # made by the first _write
            return self.depth, self.confidence, rows

    def _write(self, stale: list[tuple[int, Keyframe]]) -> None:
        built = []
        for k, kf in stale:
            if self.anchor and k not in self._sensor:
                self._sensor[k] = sensor_depth(kf, self.device)
            built.append(anchored_rows(kf, self.anchor, self.device, self._sensor.get(k)))
        capacity = 0 if self.depth is None else self.depth.shape[0]
        if self._used + len(built) > capacity:
            self._grow({k for k, _ in stale}, len(built), built[0][0].numel())
        start = self._used
        assert self.depth is not None and self.confidence is not None  # made by _grow at the first write
        self.depth[start:start + len(built)] = torch.stack([z for z, _ in built])
        self.confidence[start:start + len(built)] = torch.stack([C for _, C in built])
        for n, (k, kf) in enumerate(stale):
            self._slot[k], self._source[k] = start + n, kf.pointmap
        self._used = start + len(built)

    def _grow(self, rebuilt: set[int], extra: int, P: int) -> None:
        """New planes holding the live rows (those not about to be rebuilt), with room for ``extra`` more."""
        live = [k for k in self._slot if k not in rebuilt]
        capacity = max(self.MIN_CAPACITY, int(self.GROWTH * (len(live) + extra)) + 1)
        depth = torch.zeros(capacity, P, dtype=torch.float32, device=self.device)
        confidence = torch.zeros_like(depth)
        if live:
            old = torch.tensor([self._slot[k] for k in live], dtype=torch.int64).to(self.device)
            assert self.depth is not None and self.confidence is not None  # live rows are in them
            depth[: len(live)] = self.depth.index_select(0, old)
            confidence[: len(live)] = self.confidence.index_select(0, old)
        for n, k in enumerate(live):
            self._slot[k] = n
        for k in rebuilt:
            self._slot.pop(k, None)
        self.depth, self.confidence, self._used = depth, confidence, len(live)
