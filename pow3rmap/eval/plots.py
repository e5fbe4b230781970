"""Evaluation figures and colourings. matplotlib (Agg backend) is imported lazily, inside functions."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..io.atomic import atomic_path

if TYPE_CHECKING:  # pragma: no cover
    from pow3rmap.io.trajectory import Trajectory

ERROR_COLORMAP = "viridis"


def _colormap(name: str):
    import matplotlib

    matplotlib.use("Agg", force=False)
    return matplotlib.colormaps[name]


def error_colours(est: np.ndarray, ref: np.ndarray, cap: float = 0.10) -> np.ndarray:
    """Colour each estimated point (N, 3) by its distance to the nearest `ref` point (M, 3).

    Distances are mapped linearly from 0 (dark purple) to `cap` metres (yellow) onto the perceptual
    ``viridis`` colormap and clipped beyond `cap`. Luminance increases monotonically with the error.
    Returns (N, 3) uint8 RGB.

    Raises:
        GeometryError: a cloud is empty or has NaN/inf.
        ValueError: cap is not a finite number > 0.
    """
    from pow3rmap.eval.geometry import as_points, nn_distances

    if not (np.isfinite(cap) and cap > 0):
        raise ValueError(f"cap must be a finite number > 0, got {cap!r}")
    d = nn_distances(as_points(est, "estimated"), as_points(ref, "reference"))
    rgba = _colormap(ERROR_COLORMAP)(np.clip(d / cap, 0.0, 1.0))
    return np.clip(np.rint(rgba[:, :3] * 255.0), 0, 255).astype(np.uint8)


def _plane_axes(gt: Trajectory | None, est: Trajectory) -> tuple[int, int]:
    """The two axes of largest extent over all positions, in increasing axis order."""
    pos = [est.positions] + ([gt.positions] if gt is not None and len(gt) else [])
    stacked = np.concatenate(pos) if sum(len(p) for p in pos) else np.zeros((1, 3))
    extent = np.ptp(stacked, axis=0)
    if np.allclose(extent, extent[0]):
        return 0, 2  # no preferred plane (a single point, or equal extents): x–z
    order = sorted(range(3), key=lambda axis: (-extent[axis], axis))  # ties: lower axis first
    a, b = sorted(order[:2])
    return a, b


def plot_trajectories_topview(
    gt: Trajectory | None,
    est: Trajectory,
    path: str | Path,
    title: str = "",
) -> Path:
    """Write a PNG top view of the estimated (and GT, when given) camera positions.

    The view is the plane of the two world axes with the largest extent over both trajectories
    (for a camera moving on a floor this is the ground plane; with no extent at all, x–z). Axes are
    equal-scaled, in metres. The estimate is plotted as given: pass it already aligned (e.g. with
    the `ApeResult` Sim(3)) for a meaningful overlay. The file is written atomically (temp file in
    the same folder, then renamed). Returns the path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    p = Path(path)
    a, b = _plane_axes(gt, est)
    names = "xyz"
    fig = Figure(figsize=(6, 6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    if gt is not None and len(gt):
        ax.plot(gt.positions[:, a], gt.positions[:, b], "-", color="0.3", lw=1.5, label="ground truth")
    if len(est):
        ax.plot(est.positions[:, a], est.positions[:, b], "-", color="tab:orange", lw=1.2, label="estimate")
        ax.plot(est.positions[0, a], est.positions[0, b], "o", color="tab:green", ms=5, label="start")
    ax.set_xlabel(f"{names[a]} [m]")
    ax.set_ylabel(f"{names[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(p, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    return p
