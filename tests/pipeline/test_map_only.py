"""Map-only keyframes (paper Sec. III-F) densify the map and never change the trajectory."""

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.mapping.store import MAP_ONLY, MapSnapshot
from pow3rmap.testing import BUNDLED_SAMPLE, SHARED_DATA

TUM = SHARED_DATA / "tum_fr1_rpy_first30"


def _run(out, *sets, seq=TUM, model="oracle"):
    args = ["-q", "run", str(seq), "--model", model, "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    return MapSnapshot.load(out / "map.npz")


@pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
def test_trajectories_identical_with_and_without_map_only_keyframes(tmp_path):
    with_mo = _run(tmp_path / "with", "keyframes.map_only=true")
    without = _run(tmp_path / "without", "keyframes.map_only=false")
    for name in ("trajectory.txt", "keyframes.txt"):
        assert (tmp_path / "with" / name).read_bytes() == (tmp_path / "without" / name).read_bytes(), name
    extra = with_mo.kind == MAP_ONLY
    assert extra.sum() >= 1 and not (without.kind == MAP_ONLY).any()
    # Their world pose is recomposed from the keyframe's final pose.
    for i in np.flatnonzero(extra):
        assert np.allclose(with_mo.T_WC[i], with_mo.T_WC[with_mo.parent[i]] @ with_mo.T_parent[i])
    # At least 5 input frames between two of them (frame indices of consecutive map-only entries).
    assert np.all(np.diff(with_mo.frame_index[extra]) >= 5)
    # They add points to the map: the union under one threshold is larger.
    n_with = len(with_mo.world_points(conf_threshold=0.5, depth_max=10)[0])
    n_without = len(without.world_points(conf_threshold=0.5, depth_max=10)[0])
    assert n_with > n_without


@pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
def test_map_only_cap(tmp_path):
    snap = _run(tmp_path / "capped", "keyframes.map_only_max=1")
    assert (snap.kind == MAP_ONLY).sum() == 1


def test_the_sensor_front_end_adds_none(tmp_path):
    snap = _run(tmp_path / "sensor", seq=BUNDLED_SAMPLE, model="sensor")
    assert not (snap.kind == MAP_ONLY).any()
