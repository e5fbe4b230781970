"""A local model for the sensor front end: the depth of the last few keyframes rendered at the frame's
predicted pose, so that ICP aligns the frame with more than one keyframe's depth (``icp.target:
local_model``), as KinectFusion and Open3D's dense SLAM align with a raycast of their TSDF.

The keyframes' sensor points are moved into the predicted camera with their current (backend-corrected)
poses and splatted into a z-buffer (nearest point per pixel). Rendering at the prediction keeps the
frame's whole field of view covered as it moves away from the current keyframe, where a single keyframe's
depth leaves the leaving edge without a target.
"""

from __future__ import annotations

import numpy as np
import torch

from ..mapping.keyframes import Keyframe


def render_depth(points: torch.Tensor, K: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(H, W) z-buffer depth (metres, 0 = no point) of camera-frame ``points`` (N, 3) through K (3, 3).

    Each point lands on its nearest pixel (integer pixel centres); a pixel keeps its nearest point.
    """
    z = points[:, 2]
    u = torch.round(points[:, 0] / z * K[0, 0] + K[0, 2])
    v = torch.round(points[:, 1] / z * K[1, 1] + K[1, 2])
    inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)  # NaN fails every test
    idx = (v[inside] * W + u[inside]).long()
    depth = torch.full((H * W,), float("inf"), dtype=points.dtype, device=points.device)
    depth.scatter_reduce_(0, idx, z[inside], reduce="amin", include_self=True)
    return torch.where(torch.isinf(depth), torch.zeros_like(depth), depth).reshape(H, W)


def local_model_depth(keyframes: list[Keyframe], current: Keyframe, T_kv: np.ndarray, K: np.ndarray,
                      shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 depth of ``keyframes``' sensor points seen from view v, whose pose in the current
    keyframe's camera is ``T_kv`` (4, 4); poses are the keyframes' current T_WC."""
    H, W = shape
    T_vw = np.linalg.inv(current.T_WC @ T_kv)
    clouds = []
    for kf in keyframes:
        pm = kf.pointmap
        X = pm.X.reshape(-1, 3)[pm.C.reshape(-1) > 0]
        T = torch.as_tensor(T_vw @ kf.T_WC, dtype=X.dtype, device=X.device)
        clouds.append(X @ T[:3, :3].T + T[:3, 3])
    points = torch.cat(clouds)
    depth = render_depth(points, torch.as_tensor(K, dtype=points.dtype, device=points.device), H, W)
    return depth.cpu().numpy().astype(np.float32)
