"""Camera trajectories in memory and on disk.

`Trajectory` holds time-stamped camera-to-world poses ``T_WC`` (metres, Hamilton quaternions
stored x, y, z, w; see `pow3rmap.geometry`). Supported files:

- TUM RGB-D: one pose per line, ``timestamp tx ty tz qx qy qz qw`` (`read_tum`, `write_tum`; `write_tum` can
  write chosen poses as ``# <mark> <row>`` comments, which readers skip).
- Open3D / Redwood ``.log``: per pose a header line of three integers followed by the 4 rows of
  the camera-to-world matrix (`read_open3d_log`, `read_open3d_log_matrices`).
- Index-stamped TUM, as in ICL-NUIM's ``*.gt.freiburg``: ``index tx ty tz qx qy qz qw``
  (`read_index_trajectory`).
- Bare 4x4 camera-to-world matrices: one row-major matrix (16 numbers) per line, as NICE-SLAM's
  Replica ``traj.txt`` (`read_matrix_per_line`), or one matrix as 4 lines of 4 numbers, as 7-Scenes'
  ``frame-XXXXXX.pose.txt`` (`read_matrix_file`).

All of them are split into lines and tokens by `pow3rmap.io.textlines` (the dataset lists too).

Every problem caused by a file's content is raised as `TrajectoryError` naming the file, the
line and the rule; a `ValueError` means the calling code passed inconsistent arrays.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pow3rmap.errors import TrajectoryError
from pow3rmap.io.atomic import atomic_path
from pow3rmap.io.textlines import token_lines

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"
_POSE_COLUMNS = 8
# Quaternions with a smaller norm carry no usable direction; real files are within 1e-3 of 1.
_MIN_QUAT_NORM = 1e-6
# `Trajectory` accepts quaternions this close to unit norm (readers normalise before building).
_UNIT_QUAT_TOL = 1e-6
# Rotation blocks of 4x4 matrices must be orthonormal to this tolerance. Files written with
# 8 decimals (Open3D's estimated trajectories) are off by ~1e-8; Sim(3) or garbage is off by far more.
_ROTATION_TOL = 1e-4
_BOTTOM_ROW = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Time-stamped camera poses ``T_WC``.

    Attributes:
        stamps: (N,) float64 seconds. Not required to be sorted (evaluation copes with it).
        positions: (N, 3) float64 camera centres in the world frame, metres.
        quats_xyzw: (N, 4) float64 unit quaternions of ``R_WC``, Hamilton, w last.

    The arrays are copied on construction and made read-only, so a `Trajectory` is immutable.
    """

    stamps: np.ndarray
    positions: np.ndarray
    quats_xyzw: np.ndarray

    def __post_init__(self) -> None:
        stamps = _readonly_float64(self.stamps, "stamps")
        positions = _readonly_float64(self.positions, "positions")
        quats = _readonly_float64(self.quats_xyzw, "quats_xyzw")
        n = stamps.shape[0] if stamps.ndim == 1 else -1
        if stamps.ndim != 1:
            raise ValueError(f"stamps must have shape (N,), got {stamps.shape}")
        if positions.shape != (n, 3):
            raise ValueError(f"positions must have shape ({n}, 3), got {positions.shape}")
        if quats.shape != (n, 4):
            raise ValueError(f"quats_xyzw must have shape ({n}, 4), got {quats.shape}")
        norms = np.linalg.norm(quats, axis=1)
        if np.any(np.abs(norms - 1.0) > _UNIT_QUAT_TOL):
            worst = int(np.argmax(np.abs(norms - 1.0)))
            raise ValueError(f"quats_xyzw must be unit quaternions; row {worst} has norm {float(norms[worst])!r}")
        object.__setattr__(self, "stamps", stamps)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "quats_xyzw", quats)

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    @classmethod
    def from_matrices(cls, stamps: np.ndarray, T_WC: np.ndarray) -> Trajectory:
        """Build from (N,) stamps and (N, 4, 4) camera-to-world matrices.

        The rotation blocks must be proper rotations (orthonormal to 1e-4, det +1) and the
        bottom rows ``[0, 0, 0, 1]``; a Sim(3) matrix with its scale folded in is rejected.
        """
        T = np.asarray(T_WC, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"T_WC must have shape (N, 4, 4), got {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("T_WC contains non-finite values")
        bad = _invalid_pose_rows(T)
        if bad is not None:
            raise ValueError(f"T_WC[{bad[0]}] is not a rigid transform: {bad[1]}")
        return cls(stamps=stamps, positions=T[:, :3, 3].copy(), quats_xyzw=_rotations_to_quats(T[:, :3, :3]))

    def matrices(self) -> np.ndarray:
        """Return the poses as (N, 4, 4) float64 ``T_WC`` matrices."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        if len(self):
            T[:, :3, :3] = Rotation.from_quat(self.quats_xyzw).as_matrix()
        T[:, :3, 3] = self.positions
        return T

    def select(self, indices: np.ndarray) -> Trajectory:
        """Return the poses at integer `indices` (M,), in that order (repeats allowed)."""
        idx = np.asarray(indices, dtype=np.intp)
        return Trajectory(self.stamps[idx], self.positions[idx], self.quats_xyzw[idx])


# --------------------------------------------------------------------------------------------
# TUM format


def interpolate_poses(stamps: np.ndarray, T_WC: np.ndarray, queries: np.ndarray, tolerance: float) -> np.ndarray:
    """Poses at ``queries`` by SE(3) interpolation of a time-stamped trajectory: linear in translation, slerp
    in rotation, between the samples that bracket each query.

    Args:
        stamps: (M,) float64 seconds, increasing.
        T_WC: (M, 4, 4) float64 rigid poses at ``stamps``.
        queries: (N,) float64 seconds.
        tolerance: a query is interpolated only when both bracketing samples lie within this many seconds of
            it (a query equal to a sample takes that sample); outside the trajectory's span, or in a gap
            wider than that, its pose is a NaN matrix.

    Returns:
        (N, 4, 4) float64 T_WC, NaN matrices where there is none.
    """
    from scipy.spatial.transform import Rotation

    stamps = np.asarray(stamps, dtype=np.float64)
    queries = np.asarray(queries, dtype=np.float64)
    out = np.full((len(queries), 4, 4), np.nan)
    if len(stamps) == 0 or len(queries) == 0:
        return out
    hi = np.clip(np.searchsorted(stamps, queries, side="left"), 0, len(stamps) - 1)  # first sample ≥ query
    lo = np.where(stamps[hi] == queries, hi, np.maximum(hi - 1, 0))
    inside = (stamps[lo] <= queries) & (queries <= stamps[hi])
    close = (queries - stamps[lo] <= tolerance) & (stamps[hi] - queries <= tolerance)
    ok = np.flatnonzero(inside & close)
    if ok.size == 0:
        return out
    a, b = lo[ok], hi[ok]
    span = stamps[b] - stamps[a]
    alpha = np.divide(queries[ok] - stamps[a], span, out=np.zeros(ok.size), where=span > 0)
    R_a, R_b = Rotation.from_matrix(T_WC[a, :3, :3]), Rotation.from_matrix(T_WC[b, :3, :3])
    R = R_a * Rotation.from_rotvec((R_a.inv() * R_b).as_rotvec() * alpha[:, None])  # slerp: the shorter arc
    out[ok] = np.eye(4)
    out[ok, :3, :3] = R.as_matrix()
    out[ok, :3, 3] = (1.0 - alpha)[:, None] * T_WC[a, :3, 3] + alpha[:, None] * T_WC[b, :3, 3]
    return out


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM RGB-D trajectory: lines ``timestamp tx ty tz qx qy qz qw``.

    ``#`` starts a comment (whole line or trailing); blank lines are skipped; columns may be
    separated by any run of spaces, tabs or commas. Timestamps are parsed straight to float64
    (the closest double to the decimal text, as evo does). Quaternions are normalised.
    """
    lines, values = _read_pose_rows(path, "timestamp tx ty tz qx qy qz qw")
    return _trajectory_from_rows(path, lines, values, stamps=values[:, 0])


def read_index_trajectory(path: str | Path, fps: float) -> Trajectory:
    """Read ``index tx ty tz qx qy qz qw`` lines (ICL-NUIM ``*.gt.freiburg``); stamps = index / fps.

    Indices must be non-negative integers (written as such or as ``12.0``).
    """
    _check_fps(fps)
    lines, values = _read_pose_rows(path, "index tx ty tz qx qy qz qw")
    index = values[:, 0]
    bad = np.flatnonzero((index != np.round(index)) | (index < 0))
    if bad.size:
        raise TrajectoryError(
            f"line {lines[bad[0]]}: frame index {float(index[bad[0]])!r} is not a non-negative integer", path
        )
    return _trajectory_from_rows(path, lines, values, stamps=index / fps)


def write_tum(path: str | Path, traj: Trajectory, marks: list[str] | None = None) -> None:
    """Write `traj` as a TUM file, atomically (temp file in the same folder, then `os.replace`).

    Every number is written with the shortest decimal text that parses back to the same double,
    so ``read_tum(write_tum(t))`` reproduces stamps and poses bit for bit (quaternions up to the
    reader's renormalisation, ~1 ulp). Stamps are written without an exponent, as other TUM
    tools expect.

    ``marks``: (N,) one word per pose, or ``""``. A marked pose is written in its place as the comment
    ``# <mark> <its row>``, so TUM readers (ours, evo's) skip it and a person still sees it. Without
    marks (or with none set) the file is the plain one.
    """
    if marks is not None and len(marks) != len(traj):
        raise ValueError(f"marks must have one entry per pose ({len(traj)}), got {len(marks)}")
    if marks is not None and any(m and m.split() != [m] for m in marks):
        raise ValueError("a mark is one word, without spaces or line breaks")
    rows = [TUM_HEADER]
    for n, (stamp, p, q) in enumerate(zip(traj.stamps, traj.positions, traj.quats_xyzw)):
        row = " ".join([_format_stamp(stamp)] + [repr(float(v)) for v in (*p, *q)])
        mark = marks[n] if marks is not None else ""
        rows.append(f"# {mark} {row}" if mark else row)
    _atomic_write_text(Path(path), "\n".join(rows) + "\n")


def read_tum_marks(path: str | Path) -> list[tuple[str, float]]:
    """(mark, timestamp) of every pose row of a TUM file `write_tum` wrote, in order: ``""`` for a posed row, the
    mark for a ``# <mark> <row>`` comment (other comments, the header among them, are not rows)."""
    rows = []
    for _, tokens in token_lines(path, comments=None):
        if tokens[0] == "#":
            if len(tokens) == 10:  # '# <mark> <8 numbers>'; the header has 9 tokens
                rows.append((tokens[1], float(tokens[2])))
        elif len(tokens) == 8:
            rows.append(("", float(tokens[0])))
    return rows


def _format_stamp(stamp: float) -> str:
    # Shortest round-trip digits in positional notation: '1305031225.9334', never '1.3e+09'.
    return np.format_float_positional(float(stamp), unique=True, trim="-")


def _atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` so that readers see either the old file or the whole new one."""
    try:
        with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise TrajectoryError(f"cannot write trajectory: {exc.strerror or exc}", path) from exc


def _read_pose_rows(path: str | Path, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse an 8-column pose file into (line numbers (N,) int, values (N, 8) float64)."""
    line_numbers: list[int] = []
    rows: list[list[float]] = []
    for number, tokens in token_lines(path, separators=","):
        if len(tokens) != _POSE_COLUMNS:
            raise TrajectoryError(
                f"line {number}: expected {_POSE_COLUMNS} columns '{layout}', got {len(tokens)}", path
            )
        rows.append([_parse_float(path, number, column, token) for column, token in enumerate(tokens, 1)])
        line_numbers.append(number)
    if not rows:
        raise TrajectoryError(f"no poses found: the file is empty or holds only comments (expected '{layout}')", path)
    return np.asarray(line_numbers), np.asarray(rows, dtype=np.float64)


def _trajectory_from_rows(path: str | Path, lines: np.ndarray, values: np.ndarray, stamps: np.ndarray) -> Trajectory:
    """Turn parsed (N, 8) rows into a `Trajectory`, checking and normalising the quaternions."""
    quats = values[:, 4:8]
    norms = np.linalg.norm(quats, axis=1)
    bad = np.flatnonzero(norms < _MIN_QUAT_NORM)
    if bad.size:
        raise TrajectoryError(
            f"line {lines[bad[0]]}: quaternion (qx qy qz qw) has zero norm and cannot be normalised", path
        )
    return Trajectory(stamps=stamps, positions=values[:, 1:4], quats_xyzw=quats / norms[:, None])


# --------------------------------------------------------------------------------------------
# Open3D .log format


def read_open3d_log_matrices(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an Open3D ``.log`` trajectory: returns (frame indices (N,) int64, T_WC (N, 4, 4)).

    Each pose is a header line of three integers (``i i i+1`` in Open3D's own files; the FIRST
    one is the frame index) followed by 4 lines of 4 numbers: the camera-to-world matrix.
    Blank lines are ignored. The rotation block must be orthonormal (1e-4) with det +1 and the
    bottom row ``0 0 0 1``.
    """
    entries = list(token_lines(path, comments=None))
    if not entries:
        raise TrajectoryError("no poses found: the file is empty (expected blocks of 'i j k' + 4 matrix rows)", path)
    indices: list[int] = []
    matrices: list[np.ndarray] = []
    for start in range(0, len(entries), 5):
        block = entries[start : start + 5]
        indices.append(_parse_log_header(path, *block[0]))
        matrices.append(_parse_log_matrix(path, block))
    return np.asarray(indices, dtype=np.int64), np.stack(matrices)


def read_open3d_log(path: str | Path, fps: float = 30.0) -> Trajectory:
    """Read an Open3D ``.log`` trajectory; stamps are frame index / `fps` seconds."""
    _check_fps(fps)
    indices, T = read_open3d_log_matrices(path)
    return Trajectory.from_matrices(indices / fps, T)


def _parse_log_header(path: str | Path, number: int, tokens: list[str]) -> int:
    """Return the frame index (first of three integers) of a ``.log`` block header."""
    if len(tokens) != 3:
        raise TrajectoryError(
            f"line {number}: expected a pose header of 3 integers 'i j k', got {len(tokens)} fields", path
        )
    try:
        values = [int(token) for token in tokens]
    except ValueError:
        raise TrajectoryError(f"line {number}: pose header {' '.join(tokens)!r} is not 3 integers", path) from None
    if values[0] < 0:
        raise TrajectoryError(f"line {number}: frame index {values[0]} is negative", path)
    return values[0]


def _parse_log_matrix(path: str | Path, block: list[tuple[int, list[str]]]) -> np.ndarray:
    """Parse the 4 matrix rows that follow a header; `block` is [(line, tokens)] of length <= 5."""
    header_line = block[0][0]
    T = np.empty((4, 4))
    for row, (number, tokens) in enumerate(block[1:]):
        if len(tokens) != 4:
            raise TrajectoryError(f"line {number}: expected 4 numbers in matrix row {row + 1}, got {len(tokens)}", path)
        T[row] = [_parse_float(path, number, column, token) for column, token in enumerate(tokens, 1)]
    if len(block) != 5:
        raise TrajectoryError(
            f"line {header_line}: incomplete pose block, expected 4 matrix rows after the header, "
            f"got {len(block) - 1} before the end of the file",
            path,
        )
    bad = _invalid_pose_rows(T[None])
    if bad is not None:
        raise TrajectoryError(
            f"line {header_line}: pose matrix is not a rigid camera-to-world transform: {bad[1]}", path
        )
    return T


# --------------------------------------------------------------------------------------------
# Bare 4x4 matrices (NICE-SLAM traj.txt, 7-Scenes pose files)

# Bottom rows must be [0, 0, 0, 1] to this tolerance (np.allclose); the rotation block is left to the
# caller, whose dataset decides how far from orthonormal a pose may be (KinectFusion's drift by 2.4e-4).
_MATRIX_BOTTOM_ATOL = 1e-6


def read_matrix_per_line(path: str | Path) -> np.ndarray:
    """Read one row-major 4x4 ``T_WC`` per line, 16 numbers (NICE-SLAM's Replica ``traj.txt``).

    Returns (M, 4, 4) float64 in file order (pose ``i`` belongs to frame ``i``). Only the bottom row is
    checked (``0 0 0 1``); whether the rotation block is orthonormal is the caller's rule.
    """
    poses = []
    for number, tokens in token_lines(path, separators=","):
        if len(tokens) != 16:
            raise TrajectoryError(f"line {number}: expected 16 numbers (a row-major 4x4), got {len(tokens)}", path)
        values = [_parse_float(path, number, column, token) for column, token in enumerate(tokens, 1)]
        poses.append(_checked_bottom_row(np.array(values).reshape(4, 4), path, f"line {number}"))
    if not poses:
        raise TrajectoryError("trajectory file has no poses", path)
    return np.stack(poses)


def read_matrix_file(path: str | Path) -> np.ndarray:
    """Read one 4x4 matrix written as 4 lines of 4 numbers (7-Scenes' ``frame-XXXXXX.pose.txt``, ``T_WC``).

    Returns (4, 4) float64. Only the bottom row is checked (``0 0 0 1``), as in `read_matrix_per_line`.
    """
    rows = list(token_lines(path, separators=","))
    if len(rows) != 4 or any(len(tokens) != 4 for _, tokens in rows):
        raise TrajectoryError("expected a 4x4 matrix: 4 lines of 4 numbers", path)
    matrix = np.array(
        [[_parse_float(path, number, column, token) for column, token in enumerate(tokens, 1)]
         for number, tokens in rows]
    )
    return _checked_bottom_row(matrix, path, "pose")


def _checked_bottom_row(matrix: np.ndarray, path: str | Path, where: str) -> np.ndarray:
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=_MATRIX_BOTTOM_ATOL):
        raise TrajectoryError(f"{where}: last row of a 4x4 pose must be 0 0 0 1, got {matrix[3]}", path)
    return matrix


# --------------------------------------------------------------------------------------------
# shared helpers


def _parse_float(path: str | Path, number: int, column: int, token: str) -> float:
    """Parse one finite float; `number`/`column` are 1-based and only used in messages."""
    try:
        value = float(token)
    except ValueError:
        raise TrajectoryError(f"line {number}: column {column} {token!r} is not a number", path) from None
    if not math.isfinite(value):
        raise TrajectoryError(f"line {number}: column {column} is not finite ({token!r})", path)
    return value


def _invalid_pose_rows(T: np.ndarray) -> tuple[int, str] | None:
    """Return (first bad index, reason) for (N, 4, 4) matrices that are not rigid, else None."""
    bottom_err = np.abs(T[:, 3, :] - _BOTTOM_ROW).max(axis=1)
    R = T[:, :3, :3]
    ortho_err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    for i in range(T.shape[0]):
        if bottom_err[i] > 1e-9:
            return i, f"bottom row is {T[i, 3].tolist()}, expected [0, 0, 0, 1]"
        if ortho_err[i] > _ROTATION_TOL:
            return i, f"rotation block is not orthonormal (max |R^T R - I| = {ortho_err[i]:.3g})"
        if det[i] < 0:
            return i, "rotation block is a reflection (det < 0)"
    return None


def _rotations_to_quats(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices → (N, 4) unit quaternions, xyzw."""
    if R.shape[0] == 0:
        return np.zeros((0, 4))
    q = Rotation.from_matrix(R).as_quat()
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _readonly_float64(array: np.ndarray, name: str) -> np.ndarray:
    out = np.array(array, dtype=np.float64, copy=True)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains non-finite values")
    out.setflags(write=False)
    return out


def _check_fps(fps: float) -> None:
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive finite number, got {fps!r}")


def read_trajectory(path: str | Path, fps: float = 30.0) -> Trajectory:
    """Read a trajectory by its file type: ``.log`` is Open3D's format (stamps = index / fps), else TUM."""
    if Path(path).suffix.lower() == ".log":
        return read_open3d_log(path, fps=fps)
    return read_tum(path)
