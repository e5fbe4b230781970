"""The calibration presets shipped in pow3rmap/presets/calib load and describe the published cameras."""

import dataclasses

import pytest

from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.io.preprocess import load_calibration_yaml
from pow3rmap.testing import BUNDLED_SAMPLE

PRESETS = sorted((PRESET_DIR / "calib").glob("*.yaml"))


@pytest.mark.parametrize("path", PRESETS, ids=[p.stem for p in PRESETS])
def test_preset_loads(path):
    calib = load_calibration_yaml(path)
    assert calib.depth_scale > 0 and calib.fx > 0


def _camera(calibration):
    # The camera alone: the sample also names its sensor noise (its renders are the clean ones), which the preset,
    # for clean and noisy renders alike, leaves to the run.
    return dataclasses.replace(calibration, depth_noise=None)


def test_augmented_icl_preset_equals_the_bundled_samples_calibration():
    preset = load_calibration_yaml(PRESET_DIR / "calib" / "augmented_icl_nuim.yaml")
    assert preset == _camera(load_calibration_yaml(BUNDLED_SAMPLE / "calibration.yaml"))
    assert load_calibration_yaml(BUNDLED_SAMPLE / "calibration.yaml").depth_noise == "uniform"


def test_a_calibration_preset_is_found_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no checkout here: --calib calib/NAME reads the shipped file
    assert load_calibration_yaml("calib/augmented_icl_nuim") == _camera(load_calibration_yaml(BUNDLED_SAMPLE /
                                                                                             "calibration.yaml"))
