"""Tests for the dataset format registry (pow3rmap.io.datasets.registry): order, registration, use."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

from pow3rmap.errors import CalibrationError, FormatError
from pow3rmap.io.datasets import (
    FORMATS,
    DatasetFormat,
    detect_format,
    format_names,
    get_format,
    open_sequence,
    register_format,
    registry,
)
from pow3rmap.io.datasets import icl as icl_format
from pow3rmap.io.preprocess import Calibration
from pow3rmap.testing import SHARED_DATA

ICL = SHARED_DATA / "icl_nuim_livingroom1_clean_first100"
ICL_CALIBRATION = Calibration(525.0, 525.0, 319.5, 239.5, 1000.0)


@pytest.fixture
def scratch_registry(monkeypatch):
    """A copy of the registry for the test, so that formats registered here do not leak into other tests."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))


def _mini_format() -> DatasetFormat:
    # ICL's lister and GT under another name, recognised by a marker file of its own.
    return dataclasses.replace(icl_format.FORMAT, name="mini", markers="mini.txt",
                               has_markers=lambda root: (root / "mini.txt").is_file())


def test_builtin_formats_are_registered_in_the_documented_detection_order():
    assert FORMATS == ("tum", "7scenes", "3dmatch", "replica", "eth3d", "icl", "folder")
    assert format_names()[: len(FORMATS)] == FORMATS
    assert get_format("TUM").name == "tum"
    with pytest.raises(FormatError, match="unknown dataset format 'kitti'; valid formats: tum, 7scenes"):
        get_format("kitti")


def test_a_registered_format_is_detected_and_opened(scratch_registry, tmp_path):
    if not ICL.is_dir():
        pytest.skip(f"real test data not found at {ICL}")
    sequence_dir = tmp_path / "seq"
    for folder in ("image", "depth"):
        (sequence_dir / folder).mkdir(parents=True)
        for path in sorted((ICL / folder).iterdir())[:2]:
            shutil.copy(path, sequence_dir / folder / path.name)
    (sequence_dir / "mini.txt").write_text("")
    register_format(_mini_format())
    assert format_names()[-1] == "mini" and "mini" not in FORMATS
    # Both icl's and mini's markers are there: listed in registration order, and --format decides.
    with pytest.raises(FormatError, match=r"icl \(image/ or color/ folder \+ depth/ folder\), mini \(mini.txt\)"):
        detect_format(sequence_dir)
    sequence = open_sequence(sequence_dir, format="mini", calib=ICL_CALIBRATION)
    assert sequence.format == "mini" and len(sequence) == 2
    (sequence_dir / "image").rename(sequence_dir / "pictures")  # no longer icl; mini's lister then fails
    assert detect_format(sequence_dir) == "mini"
    with pytest.raises(FormatError, match="image/ or color/"):
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)


def test_format_without_own_calibration_names_it_in_the_error(scratch_registry, tmp_path):
    if not ICL.is_dir():
        pytest.skip(f"real test data not found at {ICL}")
    register_format(_mini_format())
    with pytest.raises(CalibrationError, match="no calibration for this 'mini' sequence"):
        open_sequence(ICL, format="mini")


@pytest.mark.parametrize(("fmt", "error", "rule"), [
    ("tum", ValueError, "already registered"),
    ("My Rig", ValueError, "lower-case word"),
    ("", ValueError, "lower-case word"),
])
def test_register_format_rejects_bad_names(scratch_registry, fmt, error, rule):
    with pytest.raises(error, match=rule):
        register_format(dataclasses.replace(_mini_format(), name=fmt))


def test_register_format_needs_a_dataset_format(scratch_registry):
    with pytest.raises(TypeError, match="DatasetFormat"):
        register_format({"name": "dict"})  # type: ignore[arg-type]


def test_detection_order_is_registration_order_in_the_no_marker_message(scratch_registry, tmp_path):
    register_format(_mini_format())
    with pytest.raises(FormatError) as info:
        detect_format(tmp_path)
    message = str(info.value)
    positions = [message.index(f"{name}: ") for name in format_names()]
    assert positions == sorted(positions) and message.endswith("mini: mini.txt")


def test_io_datasets_imports_nothing_above_io():
    # Layering: io/ depends on errors, frames, config and other io/ modules only.
    import ast

    package = Path(registry.__file__).parent
    allowed = ("pow3rmap.io", "pow3rmap.errors", "pow3rmap.frames", "pow3rmap.config")
    for path in sorted(package.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.startswith("pow3rmap"):
                assert node.module.startswith(allowed), f"{path.name} imports {node.module}"
