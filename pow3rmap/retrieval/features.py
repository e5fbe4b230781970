"""Local features that the retrieval database indexes: RootSIFT, or Pow3R encoder tokens (paper Sec. III-E).

- `extract_sift`: OpenCV SIFT on the grey image, RootSIFT-normalised (L1-normalise, square root, so the
  Euclidean distance compares Hellinger kernels; Arandjelović & Zisserman, CVPR 2012). The descriptors
  are left unwhitened: they are also what `relative_pose` matches; the database whitens them with
  its codebook.
- `token_features`: tokens of an unconditioned Pow3R encoder pass, whitened with the codebook's PCA;
  the L2 norm of a whitened token before normalisation is its "attention", and the top
  ``max_features`` tokens by attention are kept (training-free ASMK head, as the paper refits it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import Frame
from .codebook import SIFT_DIM, Codebook, l2_normalise

SIFT = "sift"
TOKENS = "pow3r-tokens"


@dataclass(frozen=True, eq=False)
class LocalFeatures:
    """The local features of one image.

    Attributes:
        descriptors: (N, D) float32. ``whitened`` False: in the codebook's input space (RootSIFT, raw
            tokens); True: already whitened and L2-normalised by a codebook, (N, d).
        keypoints: (N, 2) float32 pixel coordinates (u, v), integer pixel centres (pixel (0, 0) is at
            (0, 0)), or None when the features have no image location.
        kind: ``'sift'`` or ``'pow3r-tokens'``.
        whitened: see ``descriptors``.
        strength: (N,) float32, SIFT response or token attention; rows are sorted by it, strongest first.
    """

    descriptors: np.ndarray
    keypoints: np.ndarray | None
    kind: str
    whitened: bool = False
    strength: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])


def extract_sift(frame: Frame, max_features: int) -> LocalFeatures:
    """The ``max_features`` strongest SIFT features (by detector response) of ``frame``, RootSIFT descriptors."""
    import cv2

    if max_features < 1:
        raise ValueError(f"max_features must be >= 1, got {max_features}")
    grey = cv2.cvtColor(np.ascontiguousarray(frame.rgb), cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=max_features)
    keypoints, descriptors = sift.detectAndCompute(grey, None)
    if descriptors is None or len(keypoints) == 0:
        empty = np.zeros((0,), np.float32)
        return LocalFeatures(np.zeros((0, SIFT_DIM), np.float32), np.zeros((0, 2), np.float32), SIFT, False, empty)
    response = np.array([k.response for k in keypoints], dtype=np.float32)
    uv = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
    # OpenCV's retainBest keeps ties past nfeatures: sort (stable, so equal responses keep detector order) and cut.
    order = np.argsort(-response, kind="stable")[:max_features]
    return LocalFeatures(root_sift(descriptors[order]), uv[order], SIFT, False, response[order])


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise each SIFT descriptor, take the element-wise square root (unit L2 norm)."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d).astype(np.float32)


def token_features(tokens, codebook: Codebook | None, max_features: int, grid: tuple[int, int] | None = None,
                   patch_size: int = 16) -> LocalFeatures:
    """Whiten encoder tokens and keep the ``max_features`` with the largest whitened norm ("attention").

    Args:
        tokens: (N, E) torch tensor or array, one row per patch in row-major grid order.
        codebook: a ``pow3r-tokens`` codebook; None (while fitting one) keeps raw tokens, ranked by raw norm.
        max_features: tokens kept.
        grid: (rows, cols) of the patch grid (N = rows·cols) to give keypoints = patch centres, else None.
        patch_size: patch side in pixels, for the patch centres.
    """
    if max_features < 1:
        raise ValueError(f"max_features must be >= 1, got {max_features}")
    x = _as_numpy(tokens)
    if x.ndim != 2:
        raise ValueError(f"tokens must have shape (N, E), got {x.shape}")
    if codebook is None:
        projected, whitened = x, False
    else:
        codebook.check_compatible(TOKENS, x.shape[1])
        projected, whitened = codebook.project(x), True
    attention = np.linalg.norm(projected, axis=1).astype(np.float32)
    order = np.argsort(-attention, kind="stable")[:max_features]
    descriptors = l2_normalise(projected[order]) if whitened else np.ascontiguousarray(x[order])
    keypoints = None
    if grid is not None:
        rows, cols = grid
        if rows * cols != x.shape[0]:
            raise ValueError(f"grid {grid} does not hold {x.shape[0]} tokens")
        r, c = np.divmod(order, cols)
        centre = (patch_size - 1) / 2.0
        keypoints = np.stack([c * patch_size + centre, r * patch_size + centre], axis=1).astype(np.float32)
    return LocalFeatures(descriptors, keypoints, TOKENS, whitened, attention[order])


def _as_numpy(tokens) -> np.ndarray:
    if hasattr(tokens, "detach"):  # a torch tensor, on any device and dtype
        tokens = tokens.detach().float().cpu().numpy()
    return np.asarray(tokens, dtype=np.float32)
