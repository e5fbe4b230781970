"""Loading a finished run's map (``map.npz``) as the first keyframes of a new session (`Pipeline.resume_from`)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from ..errors import Pow3rmapError
from ..frames import Frame
from ..geometry.camera import backproject_depth
from ..mapping.keyframes import EntryImage, Keyframe, KeyframeMap, MapOnlyKeyframe
from ..mapping.store import KEYFRAME, MapSnapshot
from ..types import Pointmap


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
