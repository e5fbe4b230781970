"""The calibration presets shipped in configs/calib load and describe the published cameras."""

import pytest

from pow3rmap.io.preprocess import load_calibration_yaml
from pow3rmap.testing import BUNDLED_SAMPLE, REPO

PRESETS = sorted((REPO / "configs" / "calib").glob("*.yaml"))


@pytest.mark.parametrize("path", PRESETS, ids=[p.stem for p in PRESETS])
def test_preset_loads(path):
    calib = load_calibration_yaml(path)
    assert calib.depth_scale > 0 and calib.fx > 0


def test_augmented_icl_preset_equals_the_bundled_samples_calibration():
    preset = load_calibration_yaml(REPO / "configs" / "calib" / "augmented_icl_nuim.yaml")
    assert preset == load_calibration_yaml(BUNDLED_SAMPLE / "calibration.yaml")
