"""Retrieval and relative pose on real frames, against ground truth.

Retrieval uses the shipped SIFT codebook on ICL-NUIM living room 1 frames 50-99, which its fit did not see
(pow3rmap/data/codebooks/README.md); on a fresh clone (no ../shared/data) the bundled sample stands in.
"""

import numpy as np
import pytest

from pow3rmap.io.datasets import open_sequence
from pow3rmap.retrieval import Codebook, RetrievalDatabase, extract_sift, relative_pose
from pow3rmap.testing import BUNDLED_SAMPLE, SHARED_DATA

ICL = SHARED_DATA / "icl_nuim_livingroom1_clean_first100"
TUM = SHARED_DATA / "tum_fr1_rpy_first30"
CALIB = BUNDLED_SAMPLE / "calibration.yaml"
MAX_FEATURES = 300  # retrieval.max_features


def _pose_error(T_est, T_gt):
    """(rotation error in degrees, translation error in metres) of a relative pose."""
    R = T_est[:3, :3].T @ T_gt[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return angle, float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def _revisits_retrieve_the_nearest_view(sequence, database_positions, query_positions):
    """Each query frame ranks first the database frame nearest to it in time (the most overlapping view)."""
    db = RetrievalDatabase(Codebook.default_sift())
    for p in database_positions:
        db.add(p, extract_sift(sequence[p], MAX_FEATURES))  # ids = positions, as keyframe indices would be
    results = {}
    for q in query_positions:
        hits = db.query(extract_sift(sequence[q], MAX_FEATURES), k=3, min_score=0.005)
        nearest = min(database_positions, key=lambda p: abs(p - q))
        assert hits and hits[0][0] == nearest, (q, hits)
        assert all(score < hits[0][1] for _, score in hits[1:])
        results[q] = hits
    return results


@pytest.mark.skipif(not ICL.is_dir(), reason=f"{ICL} is not present (fresh clone)")
def test_retrieval_on_frames_the_codebook_did_not_see():
    sequence = open_sequence(ICL, calib=CALIB)
    hits = _revisits_retrieve_the_nearest_view(sequence, [50, 62, 74, 86, 98], [51, 61, 75, 85, 97])
    # Measured: top-1 scores 0.079-0.098, 1.9-7.7 times the runner-up; an image against itself scores ~0.3
    # (query multiple assignment 5 against database assignment 1), unrelated scenes < 0.003. Over all 45
    # frames 51-99 the temporally nearest of these keyframes ranks first for 41: the misses are mid-way
    # between two keyframes or where the camera turns (frames 55-56), so the queries here sit 1-3 frames
    # from a keyframe.
    assert all(0.02 < h[0][1] < 0.3 for h in hits.values())


def test_retrieval_on_the_bundled_sample():
    sequence = open_sequence(BUNDLED_SAMPLE)
    _revisits_retrieve_the_nearest_view(sequence, [0, 12, 24, 36], [2, 14, 27, 34])


def _check_relative_pose(sequence, i, j, max_deg, max_m):
    a, b = sequence[i], sequence[j]
    fa, fb = extract_sift(a, 1000), extract_sift(b, 1000)
    result = relative_pose(fa, a, fb, b)
    assert result is not None
    T_gt = np.linalg.inv(a.pose_gt) @ b.pose_gt  # camera b in camera a: T_ab = T_WA^-1 T_WB
    deg, metres = _pose_error(result.T_ab, T_gt)
    assert deg < max_deg and metres < max_m, (deg, metres)
    assert result.inliers >= 20 and 0 < result.inlier_fraction <= 1
    assert result.T_ab.shape == (4, 4) and result.T_ab.dtype == np.float64
    return result, deg, metres


@pytest.mark.skipif(not TUM.is_dir(), reason=f"{TUM} is not present (fresh clone)")
@pytest.mark.parametrize("i, j", [(10, 25), (14, 29)])
def test_relative_pose_on_real_kinect_frames_against_mocap(i, j):
    """15 frames apart (~29 degrees, ~5 cm of motion). Tolerances 2 degrees / 5 cm: the GT is the nearest
    motion-capture pose within 0.02 s (no interpolation) while the camera turns ~60 deg/s, so the GT itself
    can be ~1 degree off; Kinect v1 depth on which the PnP points stand is noisy by 1-2 cm at 1-2 m.
    Measured: 0.97 deg / 1.1 cm and 0.67 deg / 0.6 cm."""
    sequence = open_sequence(TUM)
    _check_relative_pose(sequence, i, j, max_deg=2.0, max_m=0.05)


def test_relative_pose_on_the_bundled_sample_against_gt():
    """Frames 0 and 4 have GT (about 3 degrees and 10 cm apart); depth is clean. Measured 0.05 deg / 2.4 mm."""
    sequence = open_sequence(BUNDLED_SAMPLE, max_frames=5)
    _check_relative_pose(sequence, 0, 4, max_deg=0.5, max_m=0.01)


def test_relative_pose_declines_without_enough_matches():
    sequence = open_sequence(BUNDLED_SAMPLE, max_frames=5)
    a, b = sequence[0], sequence[4]
    fa, fb = extract_sift(a, 300), extract_sift(b, 300)
    few = type(fb)(fb.descriptors[:15], fb.keypoints[:15], "sift", False, fb.strength[:15])
    assert relative_pose(fa, a, few, b) is None  # fewer than 20 matches
    no_depth = type(b)(b.index, b.timestamp, b.rgb, np.zeros_like(b.depth), b.K, b.pose_gt, b.name)
    assert relative_pose(fa, a, fb, no_depth) is None  # no depth in b: nothing to back-project
