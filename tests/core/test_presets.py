"""The presets in pow3rmap/presets/: every file loads, the ablation rows switch what the paper's Table IV says."""

import json
from pathlib import Path

import pytest

from pow3rmap.cli import main
from pow3rmap.config import load_config
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.testing import BUNDLED_SAMPLE, SHARED_FIXTURES

TINY = SHARED_FIXTURES / "pow3r_reference" / "tiny_inject0_cls.pth"

# Table IV: (priors, scale, anchor, map-only keyframes, hybrid) per row.
ROWS = {
    "L1": ("none", False, False, True, False),
    "L2": ("intrinsics", False, False, True, False),
    "L3": ("cond", False, False, True, False),
    "L4": ("cond", True, False, True, False),
    "L5": ("cond", True, True, True, False),
    "L6": ("intrinsics", True, True, True, False),
    "L7": ("intrinsics", True, False, True, False),
    "map_only_off": ("cond", True, True, False, False),
    "hybrid": ("cond", True, True, True, True),
}


# Calibration and panel files are not configurations: calib files are read by the calibration tests, panels in
# tests/eval. Every other YAML under pow3rmap/presets/ is a config preset.
PRESETS = sorted(p for p in PRESET_DIR.rglob("*.yaml") if p.parent.name not in ("calib", "panels"))


def test_the_presets_are_found():
    names = {str(p.relative_to(PRESET_DIR)) for p in PRESETS}
    assert {"default.yaml", "ablation/L5.yaml"} <= names and len(PRESETS) >= len(ROWS) + 1


@pytest.mark.parametrize("path", PRESETS, ids=lambda p: str(p.relative_to(PRESET_DIR)))
def test_every_preset_loads_and_sets_what_it_names(path):
    import yaml

    cfg = load_config(path)
    written = yaml.safe_load(path.read_text()) or {}
    written.pop("base", None)  # the file it extends
    for section, values in written.items():  # a key the loader dropped or renamed would differ here
        _assert_sets(getattr(cfg, section), values or {}, f"{path.name}: {section}", path.parent)


def _assert_sets(loaded, written: dict, where: str, folder: Path) -> None:
    """Every key of a preset's ``written`` mapping has its value in the ``loaded`` section (nested sections
    recursively; YAML lists are tuples once loaded; a relative path is resolved against the preset's folder)."""
    for key, value in written.items():
        got = getattr(loaded, key)
        if isinstance(value, dict):
            _assert_sets(got, value, f"{where}.{key}", folder)
        elif isinstance(value, str) and got != value:
            assert Path(got).resolve() == (folder / value).resolve(), f"{where}.{key}"
        else:
            assert (list(got) if isinstance(got, tuple) else got) == value, f"{where}.{key}"


@pytest.mark.parametrize("row", sorted(ROWS))
def test_ablation_rows_switch_what_the_table_says(row):
    cfg = load_config(PRESET_DIR / "ablation" / f"{row}.yaml")
    got = (cfg.model.priors, cfg.sites.scale, cfg.sites.anchor, cfg.keyframes.map_only, cfg.hybrid.enabled)
    assert cfg.model.name == "pow3r" and got == ROWS[row]


def test_the_default_row_is_the_shipped_default():
    L5, default = load_config(PRESET_DIR / "ablation" / "L5.yaml"), load_config()
    assert L5.sites == default.sites and L5.model.priors == default.model.priors


def test_dataset_presets_resolve_their_calibration_beside_the_file():
    cfg = load_config(PRESET_DIR / "datasets" / "7scenes.yaml")
    assert cfg.data.calib == str((PRESET_DIR / "calib" / "7scenes.yaml").resolve())
    assert load_config(PRESET_DIR / "datasets" / "eth3d.yaml").data.stride == 1
    assert load_config(PRESET_DIR / "datasets" / "tum.yaml").data.stride == 2


@pytest.mark.skipif(not TINY.is_file(), reason="../shared/fixtures/pow3r_reference is not present")
@pytest.mark.parametrize("row", ["L1", "L4", "hybrid"])
def test_an_ablation_preset_just_runs(tmp_path, row):
    # With a checkpoint (here the tiny random-weight fixture: meaningless pointmaps, real wiring). Their TSDF can
    # hold no surface, which `run` reports as an error (exit 2), so the mesh is skipped.
    out = tmp_path / "out"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--config", str(PRESET_DIR / "ablation" / f"{row}.yaml"),
                 "--checkpoint", str(TINY), "--out", str(out), "--max-frames", "3", "--no-mesh"]) == 0
    assert json.loads((out / "summary.json").read_text())["frames"] == 3


def test_a_preset_is_found_by_name_from_any_folder(tmp_path, monkeypatch):
    # An installed wheel has no checkout to point a path into: the name finds the shipped file, in the spellings
    # the docs use (with or without .yaml, and the old checkout folder configs/).
    monkeypatch.chdir(tmp_path)
    shipped = load_config(PRESET_DIR / "ablation" / "L4.yaml")
    for name in ("ablation/L4", "ablation/L4.yaml", "configs/ablation/L4.yaml"):
        assert load_config(name) == shipped, name
    # base: chains and relative calibration paths still resolve beside the shipped file
    assert load_config("datasets/7scenes").data.calib == str((PRESET_DIR / "calib" / "7scenes.yaml").resolve())


def test_a_file_in_the_working_folder_wins_over_the_preset_of_that_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("default.yaml").write_text("data: {stride: 3}\n")
    assert load_config("default.yaml").data.stride == 3 and load_config("default").data.stride == 1


@pytest.mark.parametrize("name", ["ablation/L9", "../presets/default", "/no/such/file.yaml"])
def test_a_name_that_is_neither_a_file_nor_a_preset_is_one_clear_error(tmp_path, monkeypatch, capsys, name):
    monkeypatch.chdir(tmp_path)
    assert main(["config", "--config", name]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nor a shipped preset" in err and "--presets" in err, err


def test_config_presets_lists_every_shipped_file(capsys):
    assert main(["config", "--presets"]) == 0
    names = capsys.readouterr().out.split()
    assert len(names) == len(list(PRESET_DIR.rglob("*.yaml")))
    assert {"default", "ablation/L5", "calib/replica", "datasets/tum", "panels/bundled"} <= set(names)
