"""The presets in configs/: every file loads, the ablation rows switch what the paper's Table IV says."""

import json

import pytest

from pow3rmap.cli import main
from pow3rmap.config import load_config
from pow3rmap.testing import BUNDLED_SAMPLE, REPO, SHARED_FIXTURES

CONFIGS = REPO / "configs"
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


@pytest.mark.parametrize("path", sorted(CONFIGS.rglob("*.yaml")), ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_preset_loads(path):
    if path.parent.name in ("calib", "panels"):
        return  # calibration and panel files, not configurations (panels are checked in tests/eval)
    load_config(path)


@pytest.mark.parametrize("row", sorted(ROWS))
def test_ablation_rows_switch_what_the_table_says(row):
    cfg = load_config(CONFIGS / "ablation" / f"{row}.yaml")
    got = (cfg.model.priors, cfg.sites.scale, cfg.sites.anchor, cfg.keyframes.map_only, cfg.hybrid.enabled)
    assert cfg.model.name == "pow3r" and got == ROWS[row]


def test_the_default_row_is_the_shipped_default():
    L5, default = load_config(CONFIGS / "ablation" / "L5.yaml"), load_config()
    assert L5.sites == default.sites and L5.model.priors == default.model.priors


def test_dataset_presets_resolve_their_calibration_beside_the_file():
    cfg = load_config(CONFIGS / "datasets" / "7scenes.yaml")
    assert cfg.data.calib == str((CONFIGS / "calib" / "7scenes.yaml").resolve())
    assert load_config(CONFIGS / "datasets" / "eth3d.yaml").data.stride == 1
    assert load_config(CONFIGS / "datasets" / "tum.yaml").data.stride == 2


@pytest.mark.skipif(not TINY.is_file(), reason="../shared/fixtures/pow3r_reference is not present")
@pytest.mark.parametrize("row", ["L1", "L4", "hybrid"])
def test_an_ablation_preset_just_runs(tmp_path, row):
    # With a checkpoint (here the tiny random-weight fixture: meaningless pointmaps, real wiring). Their TSDF can
    # hold no surface, which `run` reports as an error (exit 2), so the mesh is skipped.
    out = tmp_path / "out"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--config", str(CONFIGS / "ablation" / f"{row}.yaml"),
                 "--checkpoint", str(TINY), "--out", str(out), "--max-frames", "3", "--no-mesh"]) == 0
    assert json.loads((out / "summary.json").read_text())["frames"] == 3
