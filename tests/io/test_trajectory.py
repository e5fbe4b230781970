"""Tests for pow3rmap.io.trajectory: the Trajectory container, TUM, Open3D .log and 4x4 matrix files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pow3rmap.errors import TrajectoryError
from pow3rmap.io.trajectory import (
    Trajectory,
    read_index_trajectory,
    read_open3d_log,
    read_open3d_log_matrices,
    read_matrix_file,
    read_matrix_per_line,
    read_tum,
    read_tum_marks,
    write_tum,
)
from pow3rmap.io.textlines import COMMENTS_TRAILING, COMMENTS_WHOLE_LINE, split_token_lines
from pow3rmap.testing import SHARED_DATA

DATA = SHARED_DATA
TUM_GT = DATA / "tum_fr1_rpy_first30" / "groundtruth.txt"
REDWOOD_LOG = DATA / "open3d_sample_redwood_livingroom1_noisy5" / "trajectory.log"
ICL_GT_LOG = DATA / "icl_nuim_livingroom1_clean_first100" / "trajectory_gt_frames0-4.log"
ICL_EST_LOG = DATA / "icl_nuim_livingroom1_clean_first100" / "trajectory_open3d_estimated_211.log"
KT0_FREIBURG = DATA / "icl_nuim_lr_kt0_5frames" / "livingRoom0n.gt.freiburg"

needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"shared test data not found at {DATA}")


def _random_trajectory(n: int, seed: int, stamp0: float = 1305031225.9334) -> Trajectory:
    rng = np.random.default_rng(seed)
    # UNIX-scale stamps with sub-microsecond parts: the hard case for text round trips.
    stamps = stamp0 + np.cumsum(rng.uniform(0.001, 0.05, n)) + rng.uniform(0, 1e-6, n)
    quats = Rotation.random(n, random_state=seed).as_quat()
    return Trajectory(stamps, rng.normal(0, 3, (n, 3)), quats)


def _write(tmp_path: Path, text: str, name: str = "traj.txt") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- Trajectory


def test_trajectory_validates_shapes_and_values():
    ok = Trajectory(np.zeros(2), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    assert len(ok) == 2 and ok.stamps.dtype == np.float64
    with pytest.raises(ValueError, match="positions"):
        Trajectory(np.zeros(2), np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(ValueError, match="quats_xyzw"):
        Trajectory(np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="stamps"):
        Trajectory(np.zeros((2, 1)), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(ValueError, match="non-finite"):
        Trajectory(np.array([0.0, np.nan]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(ValueError, match="unit"):
        Trajectory(np.zeros(1), np.zeros((1, 3)), np.array([[0, 0, 0, 2.0]]))


def test_trajectory_is_immutable_and_copies_inputs():
    positions = np.zeros((1, 3))
    traj = Trajectory(np.zeros(1), positions, np.array([[0, 0, 0, 1.0]]))
    positions[0, 0] = 5.0
    assert traj.positions[0, 0] == 0.0
    with pytest.raises(ValueError):
        traj.positions[0, 0] = 1.0


def test_matrices_round_trip():
    traj = _random_trajectory(20, seed=1)
    T = traj.matrices()
    assert T.shape == (20, 4, 4)
    np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (20, 1)))
    back = Trajectory.from_matrices(traj.stamps, T)
    np.testing.assert_array_equal(back.positions, traj.positions)
    np.testing.assert_allclose(back.matrices(), T, atol=1e-12)
    # A Sim(3) matrix (scale folded into R) is not a camera pose.
    with pytest.raises(ValueError, match="orthonormal"):
        Trajectory.from_matrices(traj.stamps[:1], np.diag([2.0, 2.0, 2.0, 1.0])[None])
    with pytest.raises(ValueError, match="shape"):
        Trajectory.from_matrices(traj.stamps, T[:, :3])


# ----------------------------------------------------------------------------- TUM


def test_tum_round_trip_is_bit_exact(tmp_path):
    traj = _random_trajectory(200, seed=2)
    path = tmp_path / "out.txt"
    write_tum(path, traj)
    back = read_tum(path)
    assert back.stamps.tobytes() == traj.stamps.tobytes()  # identical float64, to the bit
    np.testing.assert_array_equal(back.positions, traj.positions)
    np.testing.assert_allclose(back.quats_xyzw, traj.quats_xyzw, rtol=0, atol=1e-12)
    # Stamps are positional ('1305031226.0123456'), never in exponent form.
    first = path.read_text().splitlines()[1].split()[0]
    assert "e" not in first.lower() and float(first) == traj.stamps[0]
    assert not [p for p in tmp_path.iterdir() if p.name != "out.txt"]  # no temp file left behind


def test_tum_round_trip_tricky_stamps(tmp_path):
    # Values where '%.9f' or '%.17g'-free formats would lose bits or switch to exponents.
    stamps = np.array([0.0, 1 / 3, 1e-7, 1305031225.9334, np.nextafter(1305031225.9334, 2e9), 2.5e10, 1e20])
    n = stamps.size
    traj = Trajectory(stamps, np.full((n, 3), 8.33962904204855e-19), np.tile([0, 0, 0, 1.0], (n, 1)))
    write_tum(tmp_path / "t.txt", traj)
    back = read_tum(tmp_path / "t.txt")
    assert back.stamps.tobytes() == stamps.tobytes()
    np.testing.assert_array_equal(back.positions, traj.positions)


def test_marked_poses_are_comments_that_evo_and_read_tum_skip(tmp_path):
    from evo.tools import file_interface

    traj = _random_trajectory(6, seed=4)
    marks = ["", "lost", "lost", "", "unverified", ""]
    path = tmp_path / "marked.txt"
    write_tum(path, traj, marks)
    lines = path.read_text().splitlines()
    write_tum(tmp_path / "plain.txt", traj)
    plain = (tmp_path / "plain.txt").read_text().splitlines()
    # Every pose keeps its line, in order (a header, then 6 rows); a marked one as '# <mark> <the same row>'.
    assert len(lines) == 1 + 6
    assert [ln == f"# {m} {row}" if m else ln == row for ln, m, row in zip(lines[1:], marks, plain[1:])] == [True] * 6
    posed = np.flatnonzero([m == "" for m in marks])  # rows 0, 3 and 5
    evo = file_interface.read_tum_trajectory_file(str(path))  # a reader other than ours
    assert evo.num_poses == 3  # the three unmarked poses
    assert evo.timestamps.tobytes() == traj.stamps[posed].tobytes()  # the same doubles, to the bit
    np.testing.assert_array_equal(evo.positions_xyz, traj.positions[posed])
    np.testing.assert_allclose(np.roll(evo.orientations_quat_wxyz, -1, axis=1), traj.quats_xyzw[posed], atol=1e-12)
    back = read_tum(path)
    assert back.stamps.tobytes() == traj.stamps[posed].tobytes()
    np.testing.assert_array_equal(back.positions, traj.positions[posed])
    # The marks read back with every row's stamp, in order; the header is no row.
    assert read_tum_marks(path) == list(zip(marks, traj.stamps.tolist()))


def test_no_marks_set_writes_the_plain_file_and_bad_marks_are_refused(tmp_path):
    traj = _random_trajectory(4, seed=5)
    write_tum(tmp_path / "plain.txt", traj)
    write_tum(tmp_path / "empty_marks.txt", traj, [""] * 4)
    assert (tmp_path / "plain.txt").read_bytes() == (tmp_path / "empty_marks.txt").read_bytes()
    with pytest.raises(ValueError, match="one entry per pose"):
        write_tum(tmp_path / "x.txt", traj, ["lost"])
    with pytest.raises(ValueError, match="one word"):
        write_tum(tmp_path / "x.txt", traj, ["", "lost\n1 2 3", "", ""])
    assert not (tmp_path / "x.txt").exists()


def test_write_tum_replaces_existing_file_and_reports_bad_folder(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("old content\n")
    traj = _random_trajectory(3, seed=3)
    write_tum(path, traj)
    assert len(read_tum(path)) == 3
    with pytest.raises(TrajectoryError, match="cannot write") as info:
        write_tum(tmp_path / "missing_dir" / "t.txt", traj)
    assert "missing_dir" in str(info.value)


def test_read_tum_accepts_comments_blank_lines_commas_and_spaces(tmp_path):
    path = _write(
        tmp_path,
        "# header\n\n"
        "1.0 1 2 3 0 0 0 2\n"
        "  2.0,  1,2,3 , 0,0,0,1   # trailing comment\n"
        "3.0\t1\t2\t3\t0\t0\t1\t0\n",
    )
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.stamps, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(traj.quats_xyzw[0], [0, 0, 0, 1.0])  # normalised
    np.testing.assert_array_equal(traj.positions[1], [1, 2, 3])


@needs_data
def test_read_tum_real_groundtruth():
    traj = read_tum(TUM_GT)
    assert len(traj) == 2742
    assert traj.stamps[0] == 1305031225.9334
    assert traj.stamps[-1] == pytest.approx(1305031253.60, abs=0.01)
    np.testing.assert_array_equal(traj.positions[0], [1.3357, 0.6698, 1.6180])
    q = np.array([0.6504, 0.6012, -0.3056, -0.3496])
    np.testing.assert_allclose(traj.quats_xyzw[0], q / np.linalg.norm(q), atol=1e-15)


@pytest.mark.parametrize(
    "content, rule, line",
    [
        ("1 2 3 4 5 6 7 8\n1 2 3 4 5 6 7\n", "expected 8 columns", 2),  # wrong column count
        ("# c\n1 2 3 4 5 6 7 8 9\n", "expected 8 columns", 2),
        ("1 2 3 4 5 6 7 8\n\n2 2 3 x 5 6 7 8\n", "'x' is not a number", 3),  # bad float
        ("1 2 nan 4 0 0 0 1\n", "not finite", 1),  # NaN
        ("1 2 3 4 0 0 0 1\n2 inf 3 4 0 0 0 1\n", "not finite", 2),
        ("1 2 3 4 0 0 0 1\n2 2 3 4 0 0 0 0\n", "zero norm", 2),  # zero quaternion
    ],
    ids=["too-few-columns", "too-many-columns", "bad-float", "nan", "inf", "zero-quaternion"],
)
def test_read_tum_malformed_names_file_line_and_rule(tmp_path, content, rule, line):
    path = _write(tmp_path, content, name="bad_traj.txt")
    with pytest.raises(TrajectoryError) as info:
        read_tum(path)
    message = str(info.value)
    assert "bad_traj.txt" in message
    assert f"line {line}:" in message
    assert rule in message
    assert info.value.path == path


@pytest.mark.parametrize("content", ["", "# only a comment\n\n   \n"], ids=["empty", "comments-only"])
def test_read_tum_empty_file(tmp_path, content):
    path = _write(tmp_path, content, name="empty_traj.txt")
    with pytest.raises(TrajectoryError, match="no poses found") as info:
        read_tum(path)
    assert "empty_traj.txt" in str(info.value)


def test_read_tum_missing_file(tmp_path):
    with pytest.raises(TrajectoryError, match="does not exist") as info:
        read_tum(tmp_path / "nope.txt")
    assert "nope.txt" in str(info.value)


def test_read_index_trajectory(tmp_path):
    path = _write(tmp_path, "1 0 0 -2.25 0 0 0 1\n2 0 0 -2.2 0 0 0 1\n")
    traj = read_index_trajectory(path, fps=30.0)
    np.testing.assert_array_equal(traj.stamps, [1 / 30, 2 / 30])
    bad = _write(tmp_path, "1 0 0 0 0 0 0 1\n2.5 0 0 0 0 0 0 1\n", name="bad_index.txt")
    with pytest.raises(TrajectoryError, match="line 2: frame index"):
        read_index_trajectory(bad, fps=30.0)
    with pytest.raises(ValueError, match="fps"):
        read_index_trajectory(path, fps=0)


@needs_data
def test_read_index_trajectory_real_kt0():
    traj = read_index_trajectory(KT0_FREIBURG, fps=30.0)
    assert len(traj) == 1508
    assert traj.stamps[0] == 1 / 30
    np.testing.assert_array_equal(traj.positions[0], [0, 0, -2.25])


# ----------------------------------------------------------------------------- Open3D .log


@needs_data
def test_read_open3d_log_real_files():
    indices, T = read_open3d_log_matrices(REDWOOD_LOG)
    np.testing.assert_array_equal(indices, [0, 1, 2, 3, 4])
    assert T.shape == (5, 4, 4)
    # Known values from the file's first block (camera-to-world, translation in the last column).
    np.testing.assert_array_equal(T[0, :3, 3], [-0.31057997014702826, 0.5730122438481298, 2.1264800183565487])
    assert T[0, 1, 0] == 8.33962904204855e-19
    traj = read_open3d_log(REDWOOD_LOG, fps=30.0)
    np.testing.assert_array_equal(traj.stamps, np.arange(5) / 30.0)
    np.testing.assert_array_equal(traj.positions, T[:, :3, 3])
    np.testing.assert_allclose(traj.matrices(), T, atol=1e-12)
    # The ICL copy of the same GT file reads identically.
    np.testing.assert_array_equal(read_open3d_log_matrices(ICL_GT_LOG)[1], T)


@needs_data
def test_read_open3d_log_estimated_211():
    traj = read_open3d_log(ICL_EST_LOG)
    assert len(traj) == 211
    np.testing.assert_allclose(traj.matrices()[0], np.eye(4), atol=1e-12)  # frame 0 at the identity
    np.testing.assert_array_equal(traj.positions[1], [0.00118646, -0.02351636, -0.00144057])
    assert traj.stamps[-1] == 210 / 30.0


_GOOD_BLOCK = "{i} {i} {j}\n1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"


@pytest.mark.parametrize(
    "content, rule, line",
    [
        (_GOOD_BLOCK.format(i=0, j=1) + "1 1\n", "pose header of 3 integers", 6),
        (_GOOD_BLOCK.format(i=0, j=1) + "1 1 a\n", "is not 3 integers", 6),
        (_GOOD_BLOCK.format(i=0, j=1) + "1 1 2\n1 0 0 0\n0 1 0\n", "expected 4 numbers", 8),
        ("0 0 1\n1 0 0 0\n0 1 0 nan\n0 0 1 0\n0 0 0 1\n", "not finite", 3),
        ("0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n", "incomplete pose block", 1),
        ("0 0 1\n2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", "not orthonormal", 1),
        ("0 0 1\n1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n", "reflection", 1),
        ("0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "bottom row", 1),
    ],
    ids=["short-header", "bad-header", "short-row", "nan", "truncated", "scaled", "reflection", "bottom-row"],
)
def test_read_open3d_log_malformed(tmp_path, content, rule, line):
    path = _write(tmp_path, content, name="bad.log")
    with pytest.raises(TrajectoryError) as info:
        read_open3d_log_matrices(path)
    message = str(info.value)
    assert "bad.log" in message and f"line {line}:" in message and rule in message


def test_read_open3d_log_empty_and_blank_lines(tmp_path):
    with pytest.raises(TrajectoryError, match="no poses found"):
        read_open3d_log(_write(tmp_path, "\n\n", name="empty.log"))
    path = _write(tmp_path, _GOOD_BLOCK.format(i=3, j=4) + "\n" + _GOOD_BLOCK.format(i=7, j=8), name="ok.log")
    traj = read_open3d_log(path, fps=10.0)
    np.testing.assert_array_equal(traj.stamps, [0.3, 0.7])


def test_line_parser_comment_modes():
    text = "# header\n1.0 rgb/a#b.png # note\n\n  # indented comment\n2,3\n"
    assert list(split_token_lines(text, comments=COMMENTS_WHOLE_LINE)) == [
        (2, ["1.0", "rgb/a#b.png", "#", "note"]), (5, ["2,3"])]
    assert list(split_token_lines(text, separators=",", comments=COMMENTS_TRAILING)) == [
        (2, ["1.0", "rgb/a"]), (5, ["2", "3"])]
    assert [n for n, _ in split_token_lines(text, comments=None)] == [1, 2, 4, 5]


def test_read_matrix_per_line_and_matrix_file(tmp_path):
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = np.arange(9.0).reshape(3, 3) / 7  # not exactly representable in decimal
    np.savetxt(tmp_path / "traj.txt", poses.reshape(3, 16), fmt="%.17g")
    np.testing.assert_array_equal(read_matrix_per_line(tmp_path / "traj.txt"), poses)
    np.savetxt(tmp_path / "pose.txt", poses[1], fmt="%.17g")
    np.testing.assert_array_equal(read_matrix_file(tmp_path / "pose.txt"), poses[1])


@pytest.mark.parametrize(("content", "rule"), [
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0\n", "line 1: expected 16 numbers"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 2\n", "line 1: last row of a 4x4 pose must be 0 0 0 1"),
    ("1 0 0 0 0 1 0 0 0 0 1 x 0 0 0 1\n", "line 1: column 12 'x' is not a number"),
    ("# nothing\n", "has no poses"),
])
def test_read_matrix_per_line_malformed(tmp_path, content, rule):
    with pytest.raises(TrajectoryError, match=rule) as info:
        read_matrix_per_line(_write(tmp_path, content))
    assert "traj.txt" in str(info.value)


@pytest.mark.parametrize(("content", "rule"), [
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "4 lines of 4 numbers"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "pose: last row"),
    ("1 0 0 0\n0 1 0 y\n0 0 1 0\n0 0 0 1\n", "line 2: column 4 'y' is not a number"),
])
def test_read_matrix_file_malformed(tmp_path, content, rule):
    with pytest.raises(TrajectoryError, match=rule):
        read_matrix_file(_write(tmp_path, content, "pose.txt"))
