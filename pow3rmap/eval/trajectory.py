"""Absolute trajectory error (APE, translation part), with the semantics of evo 1.38's ``evo_ape``.

``ape(ref, est, align)`` reproduces ``evo_ape tum REF EST [-as | -a]`` with the default
``--t_max_diff 0.01 --t_offset 0`` (sync method ``nearest_time``). This is an independent numpy
implementation; the behaviour it mirrors is:

Association (`associate`)
    The trajectory with FEWER poses drives the matching; when both have the same number of poses
    the estimate drives. Every pose of the driving trajectory is paired with the nearest stamp of
    the other one, if that is within ``max_diff`` (inclusive). The matching is not one-to-one: two
    driving poses may pick the same partner. On an exact tie the earlier partner wins. The offset
    is added to the estimate's stamps. If the partner's stamps are not sorted, a plain nearest
    search is used instead (first minimum wins) — this is what evo does too.
Alignment
    The estimate is aligned onto the reference: ``ref ≈ s·R·est + t`` by Umeyama's method over
    the matched positions (``s = 1`` for SE(3)); evo reports this ``s`` as the scale.
Error
    ``e_i = ‖(s·R·est_i + t) − ref_i‖``; statistics over the matched pairs, with the population
    standard deviation (``ddof = 0``) and ``sse = Σ e_i²``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pow3rmap.errors import TrajectoryError
from pow3rmap.geometry.umeyama import umeyama
from pow3rmap.io.trajectory import Trajectory

AlignMode = Literal["sim3", "se3", "none"]
ALIGN_MODES: tuple[str, ...] = ("sim3", "se3", "none")

# Relative threshold on the second singular value of the cross-covariance: below it the matched
# positions lie on a line (or a point) and the rotation about that line is undetermined.


@dataclass(frozen=True, eq=False)
class ApeResult:
    """APE of the translation part, in metres, over `matched` associated pose pairs.

    `rotation` (3, 3), `translation` (3,) and `scale` map the estimate onto the reference:
    ``ref ≈ scale · rotation · est + translation`` (identity/zero/1 for ``align='none'``).
    `errors` (matched,) are the per-pair distances, in the order of the association.
    """

    align: str
    matched: int
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    errors: np.ndarray

    def to_dict(self) -> dict[str, float | int | str]:
        """JSON-serialisable scalars: align, matched, the statistics and scale."""
        stats = ("rmse", "mean", "median", "std", "min", "max", "sse", "scale")
        return {"align": self.align, "matched": int(self.matched)} | {k: float(getattr(self, k)) for k in stats}


def associate(
    ref: Trajectory,
    est: Trajectory,
    max_diff: float = 0.01,
    offset: float = 0.0,
    *,
    ref_path: str | Path | None = None,
    est_path: str | Path | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pair poses of `ref` and `est` by nearest timestamp, as evo's ``associate_trajectories``.

    `offset` (seconds) is added to the estimate's stamps before matching. `ref_path`/`est_path`
    only name the files in the error message.

    Returns:
        ref_idx (M,), est_idx (M,) int64: pair k is ``ref[ref_idx[k]]`` ↔ ``est[est_idx[k]]``,
        ordered by the driving (shorter; on a tie the estimate) trajectory's pose order.

    Raises:
        TrajectoryError: no pair is within `max_diff`.
    """
    if not (np.isfinite(max_diff) and max_diff >= 0):
        raise ValueError(f"max_diff must be a finite number >= 0, got {max_diff!r}")
    if not np.isfinite(offset):
        raise ValueError(f"offset must be finite, got {offset!r}")
    est_drives = len(est) <= len(ref)
    if est_drives:
        # Shift the partner (ref) by -offset: same comparison as est + offset, as evo does it.
        est_idx, ref_idx = _match_nearest(est.stamps, ref.stamps - offset if offset else ref.stamps, max_diff)
    else:
        ref_idx, est_idx = _match_nearest(ref.stamps, est.stamps + offset if offset else est.stamps, max_diff)
    if ref_idx.size == 0:
        raise TrajectoryError(
            f"no matching timestamps within max. difference {max_diff} s (offset {offset} s): "
            f"reference {_describe(ref, ref_path)}, estimate {_describe(est, est_path)}",
            est_path,
        )
    return ref_idx, est_idx


def _match_nearest(driver: np.ndarray, partner: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """For each driver stamp, the nearest partner stamp within `max_diff`.

    Returns (driver_idx (M,), partner_idx (M,)) int64, driver_idx increasing.
    """
    if driver.size == 0 or partner.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if not np.all(np.diff(partner) >= 0):
        return _match_nearest_unsorted(driver, partner, max_diff)
    # Upper neighbour = first partner stamp strictly after the driver stamp (clamped to the last);
    # lower neighbour = the one before it. The differences are computed in exactly this form so
    # that borderline cases (|dt| == max_diff, exact ties) come out as in evo, bit for bit.
    upper = np.minimum(np.searchsorted(partner, driver, side="right"), partner.size - 1)
    diff_up = partner[upper] - driver
    diff_low = np.full(driver.shape, np.inf)
    has_low = upper > 0
    diff_low[has_low] = driver[has_low] - partner[upper[has_low] - 1]
    take_up = (diff_up <= max_diff) & (diff_up < diff_low)
    take_low = ~take_up & (diff_low <= max_diff) & (diff_low <= diff_up)
    # evo first drops driver stamps outside [partner[0] - max_diff, partner[-1] + max_diff]; in
    # exact arithmetic this is implied by the tests above, in floating point it can differ by an ulp.
    in_range = (driver >= partner[0] - max_diff) & (driver <= partner[-1] + max_diff)
    keep = (take_up | take_low) & in_range
    driver_idx = np.flatnonzero(keep)
    partner_idx = np.where(take_up, upper, upper - 1)[keep]
    return driver_idx.astype(np.int64), partner_idx.astype(np.int64)


def _match_nearest_unsorted(driver: np.ndarray, partner: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force nearest match (first minimum on ties); used when `partner` is not sorted."""
    driver_idx, partner_idx = [], []
    for i, stamp in enumerate(driver):
        diffs = np.abs(partner - stamp)
        j = int(np.argmin(diffs))
        if diffs[j] <= max_diff:
            driver_idx.append(i)
            partner_idx.append(j)
    return np.asarray(driver_idx, np.int64), np.asarray(partner_idx, np.int64)


def _describe(traj: Trajectory, path: str | Path | None) -> str:
    name = f"{path} " if path is not None else ""
    if len(traj) == 0:
        return f"{name}has no poses"
    return f"{name}spans [{traj.stamps.min():.6f}, {traj.stamps.max():.6f}] s ({len(traj)} poses)"


def ape(
    ref: Trajectory,
    est: Trajectory,
    align: AlignMode = "sim3",
    max_diff: float = 0.01,
    offset: float = 0.0,
    *,
    ref_path: str | Path | None = None,
    est_path: str | Path | None = None,
) -> ApeResult:
    """Absolute trajectory error of `est` against `ref`, as ``evo_ape tum REF EST``.

    `align`: ``'sim3'`` (evo ``-as``), ``'se3'`` (``-a``) or ``'none'``. `max_diff` and `offset`
    are evo's ``--t_max_diff`` and ``--t_offset``. `ref_path`/`est_path` only name the files in
    error messages.
    """
    if align not in ALIGN_MODES:
        raise ValueError(f"align must be one of {ALIGN_MODES}, got {align!r}")
    ref_idx, est_idx = associate(ref, est, max_diff, offset, ref_path=ref_path, est_path=est_path)
    ref_xyz = ref.positions[ref_idx]
    est_xyz = est.positions[est_idx]
    if align == "none":
        R, t, s = np.eye(3), np.zeros(3), 1.0
    else:
        R, t, s = umeyama(est_xyz, ref_xyz, with_scale=align == "sim3")
    errors = np.linalg.norm(s * est_xyz @ R.T + t - ref_xyz, axis=1)
    squared = errors**2
    return ApeResult(
        align=align,
        matched=int(errors.size),
        rmse=float(np.sqrt(np.mean(squared))),
        mean=float(np.mean(errors)),
        median=float(np.median(errors)),
        std=float(np.std(errors)),
        min=float(np.min(errors)),
        max=float(np.max(errors)),
        sse=float(np.sum(squared)),
        scale=float(s),
        rotation=R,
        translation=t,
        errors=errors,
    )
