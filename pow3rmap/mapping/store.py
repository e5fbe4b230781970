"""The keyframe store on disk (``map.npz``): everything export needs, so export never re-runs SLAM.

Format (a NumPy ``.npz``, written atomically; ``N`` keyframes at ``H×W``):

==================  =====================  ===================================================
key                 shape, dtype           meaning
==================  =====================  ===================================================
``format_version``  (), int64              2
``T_WC``            (N, 4, 4) float64      final camera-to-world pose (Sim(3) as a matrix: s·R | t);
                                           for map-only entries recomposed as T_WC[parent] · T_parent
``kind``            (N,) int8              0 = keyframe, 1 = map-only keyframe (paper Sec. III-F)
``parent``          (N,) int64             map-only: index of its keyframe among the entries; -1 otherwise
``T_parent``        (N, 4, 4) float64      map-only: pose relative to that keyframe; identity otherwise
``K``               (N, 3, 3) float64      intrinsics at H×W
``depth``           (N, H, W) float32      canonical pointmap depth along the pixel rays, metres
                                           (pointmaps are ray-constrained, so z is all that is kept)
``conf``            (N, H, W) float32      per-pixel confidence (0 = no prediction)
``rgb``             (N, H, W, 3) uint8     colour
``frame_index``     (N,) int64             source frame of each keyframe
``timestamp``       (N,) float64           seconds
``config_yaml``     (), str                the run's resolved configuration
==================  =====================  ===================================================
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import Pow3rmapError
from ..geometry.camera import backproject_depth
from ..io.atomic import atomic_path
from .keyframes import KeyframeMap

FORMAT_VERSION = 2
_KEYS = ("format_version", "T_WC", "K", "depth", "conf", "rgb", "frame_index", "timestamp", "kind", "parent",
         "T_parent", "config_yaml")
KEYFRAME, MAP_ONLY = 0, 1


class MapFileError(Pow3rmapError):
    """A map file that is missing, unreadable or not of this format."""


class EntryArrays(Sequence):
    """One (N, ...) array of the store as its N per-entry arrays, each made when it is read: a run's snapshot
    reads its entries where the map holds them instead of stacking copies of all of them (`MapSnapshot.save`
    streams them into the file, and the products read one entry at a time).

    ``shape`` and ``dtype`` are those of the stacked array; ``entry(i)`` makes entry i's (H, W[, 3]) array."""

    def __init__(self, n: int, entry: Callable[[int], np.ndarray], shape: tuple[int, ...], dtype) -> None:
        self._entry, self._n = entry, n
        self.shape, self.dtype = (n, *shape), np.dtype(dtype)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):  # an int: one entry (slices are not needed by any reader)
        if not -self._n <= i < self._n:
            raise IndexError(f"entry {i} out of range for {self._n} entries")
        return np.asarray(self._entry(int(i) % self._n), dtype=self.dtype)


@dataclass(frozen=True)
class MapSnapshot:
    """The keyframes of a run as arrays (see the module docstring for shapes); ``depth``, ``conf`` and ``rgb`` are
    stacked arrays when loaded from a file, `EntryArrays` when taken from a running map."""

    T_WC: np.ndarray
    K: np.ndarray
    depth: np.ndarray | EntryArrays
    conf: np.ndarray | EntryArrays
    rgb: np.ndarray | EntryArrays
    frame_index: np.ndarray
    timestamp: np.ndarray
    kind: np.ndarray
    parent: np.ndarray
    T_parent: np.ndarray
    config_yaml: str = ""

    def __len__(self) -> int:
        return len(self.T_WC)

    @classmethod
    def from_keyframes(cls, keyframes: KeyframeMap, config_yaml: str = "") -> "MapSnapshot":
        """Keyframes, then map-only keyframes with world poses recomposed from their keyframe's final pose."""
        kfs, extra = list(keyframes), list(keyframes.map_only)
        if not kfs:
            raise ValueError("no keyframes to store")
        n = len(kfs) + len(extra)
        shape = tuple(kfs[0].pointmap.C.shape)

        def column(of_keyframe, of_entry) -> Callable[[int], np.ndarray]:
            """Entry i's array: ``of_keyframe`` of its keyframe, or ``of_entry`` of its map-only entry."""
            return lambda i: (of_keyframe(kfs[i]) if i < len(kfs) else of_entry(extra[i - len(kfs)])).cpu().numpy()

        depth = column(lambda k: k.pointmap.X[..., 2].float(), lambda m: m.image.depth())
        conf = column(lambda k: k.pointmap.C.float(), lambda m: m.image.conf.float())
        rgb = column(lambda k: k.pointmap.rgb, lambda m: m.image.rgb)
        eye = np.eye(4)
        return cls(
            T_WC=np.stack([k.T_WC for k in kfs] + [m.T_WC(keyframes) for m in extra]).astype(np.float64),
            K=np.stack([k.K for k in kfs] + [m.K for m in extra]).astype(np.float64),
            depth=EntryArrays(n, depth, shape, np.float32),
            conf=EntryArrays(n, conf, shape, np.float32),
            rgb=EntryArrays(n, rgb, (*shape, 3), np.uint8),
            frame_index=np.array([k.frame_index for k in kfs] + [m.frame_index for m in extra], dtype=np.int64),
            timestamp=np.array([k.timestamp for k in kfs] + [m.timestamp for m in extra], dtype=np.float64),
            kind=np.array([KEYFRAME] * len(kfs) + [MAP_ONLY] * len(extra), dtype=np.int8),
            parent=np.array([-1] * len(kfs) + [m.keyframe for m in extra], dtype=np.int64),
            T_parent=np.stack([eye] * len(kfs) + [m.T_kf for m in extra]).astype(np.float64),
            config_yaml=config_yaml,
        )

    def save(self, path: str | Path) -> None:
        """Write ``path`` atomically (temporary file in the same folder, then rename)."""
        arrays = dict(format_version=np.int64(FORMAT_VERSION), T_WC=self.T_WC, K=self.K, depth=self.depth,
                      conf=self.conf, rgb=self.rgb, frame_index=self.frame_index, timestamp=self.timestamp,
                      kind=self.kind, parent=self.parent, T_parent=self.T_parent,
                      config_yaml=np.array(self.config_yaml))
        with atomic_path(path, suffix=".tmp.npz") as tmp:
            # What np.savez_compressed writes (a zip of .npy members, read by np.load), at deflate level 1:
            # markedly faster than the default level 6 for a slightly larger file (docs/performance.md).
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
                for name, value in arrays.items():
                    with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                        if isinstance(value, EntryArrays):
                            _write_entries(member, value)
                        else:
                            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)

    @classmethod
    def load(cls, path: str | Path) -> "MapSnapshot":
        """Read a map file; a missing, corrupt or foreign file is a `MapFileError` naming it."""
        path = Path(path)
        if not path.is_file():
            raise MapFileError("no map file (a run folder holds map.npz)", path)
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in _KEYS if k not in data.files]
                if missing:
                    raise MapFileError(f"not a pow3rmap map file: missing {', '.join(missing)}", path)
                version = int(data["format_version"])
                if version != FORMAT_VERSION:
                    raise MapFileError(f"map format version {version}, this pow3rmap reads {FORMAT_VERSION}", path)
                arrays = {k: data[k] for k in _KEYS if k != "format_version"}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise MapFileError(f"cannot read the map file ({exc})", path) from None
        arrays["config_yaml"] = str(arrays["config_yaml"])
        snap = cls(**arrays)
        n, h, w = snap.depth.shape
        if snap.T_WC.shape != (n, 4, 4) or snap.conf.shape != (n, h, w) or snap.rgb.shape != (n, h, w, 3):
            raise MapFileError("inconsistent array shapes in the map file", path)
        return snap

    def world_points(self, conf_threshold: float, depth_max: float) -> tuple[np.ndarray, np.ndarray]:
        """Every keyframe pixel with confidence above the threshold and 0 < z ≤ depth_max, in the world.

        Returns:
            points (M, 3) float32 metres; colours (M, 3) uint8.
        """
        points, colours = [], []
        for T, K, z, c, rgb in zip(self.T_WC, self.K, self.depth, self.conf, self.rgb):
            keep = (c > conf_threshold) & (z > 0) & (z <= depth_max) & np.isfinite(z)
            X = backproject_depth(torch.from_numpy(z), torch.from_numpy(K).float()).numpy()[keep]
            points.append((X.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
            colours.append(rgb[keep])
        return np.concatenate(points), np.concatenate(colours)


def _write_entries(member, arrays: EntryArrays) -> None:
    """The .npy of the stacked ``arrays`` (what ``np.lib.format.write_array`` writes for it), one entry at a time."""
    header = {"descr": np.lib.format.dtype_to_descr(arrays.dtype), "fortran_order": False, "shape": arrays.shape}
    np.lib.format.write_array_header_1_0(member, header)
    for entry in arrays:
        member.write(np.ascontiguousarray(entry).tobytes())
