"""Configuration: defaults < YAML (base chain) < --set < flags; unknown keys name the valid ones."""

import dataclasses
import re
import typing
from pathlib import Path

import pytest
import yaml

from pow3rmap.cli import main
from pow3rmap.config import BackendConfig, Config, Section, TrackingConfig, doc, load_config
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.config.solver import SolverSettings
from pow3rmap.errors import ConfigError


def test_defaults_are_frozen_and_documented():
    cfg = load_config()
    assert cfg == Config()
    with pytest.raises(AttributeError):
        cfg.data.stride = 3  # frozen: components cannot mutate shared configuration


def test_shipped_default_yaml_matches_code_defaults():
    # The default preset is documentation users copy from; it must not drift from the code.
    assert load_config(PRESET_DIR / "default.yaml") == Config()


def test_base_chain_and_precedence(tmp_path):
    (tmp_path / "parent.yaml").write_text("data: {stride: 2, max_frames: 10}\nmodel: {name: oracle}\n")
    (tmp_path / "child.yaml").write_text("base: parent.yaml\ndata: {max_frames: 20}\n")
    cfg = load_config(tmp_path / "child.yaml", ["data.long_side=640"], {"data.stride": 4, "model.name": None})
    assert cfg.data.max_frames == 20  # child overrides parent
    assert cfg.data.stride == 4  # flag overrides parent
    assert cfg.data.long_side == 640  # --set applied
    assert cfg.model.name == "oracle"  # a None flag does not override


def test_circular_base_is_an_error(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(tmp_path / "a.yaml")


@pytest.mark.parametrize(
    "text, match",
    [
        ("dta: {stride: 2}\n", "unknown section 'dta'; valid sections: data, model"),
        ("data: {strid: 2}\n", "unknown key 'data.strid'; valid keys of 'data': format, calib, stride"),
        ("data: {stride: two}\n", "data.stride must be an integer"),
        ("data: {stride: 0}\n", "data.stride must be >= 1"),
        ("hybrid: {icp: {normal_sigma: 0}}\n", "icp.normal_sigma > 0 (metres) when it is on, got 5 and 0"),
        ("model: {name: mast3r}\n", "model.name must be one of pow3r, sensor, oracle"),
        ("data: [1, 2]\n", "section 'data' must be a mapping"),
        ("data: {stride: [\n", "not valid YAML"),
    ],
)
def test_bad_files_name_the_file_and_rule(tmp_path, text, match):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert match in str(info.value)
    assert "bad.yaml" in str(info.value)


def test_set_overrides_are_typed_and_checked():
    assert load_config(overrides=["data.max_frames=null"]).data.max_frames is None
    with pytest.raises(ConfigError, match="--set: unknown key 'runtime.gpu'"):
        load_config(overrides=["runtime.gpu=1"])
    with pytest.raises(ConfigError, match="section.key=value"):
        load_config(overrides=["stride=2"])


def test_a_number_in_exponent_form_is_a_number_in_a_file_and_on_the_command_line(tmp_path):
    # PyYAML (YAML 1.1) reads "1e-4" as a string; YAML 1.2 and every user read it as 0.0001.
    assert load_config(overrides=["icp.converged=1e-4"]).icp.converged == pytest.approx(1e-4, rel=1e-12)
    (tmp_path / "e.yaml").write_text("icp: {huber: 5E-2}\n")
    assert load_config(tmp_path / "e.yaml").icp.huber == pytest.approx(0.05, rel=1e-12)
    with pytest.raises(ConfigError, match="icp.huber must be a number, got '5e-2m'"):
        load_config(overrides=["icp.huber=5e-2m"])
    with pytest.raises(ConfigError, match="data.stride must be an integer"):
        load_config(overrides=["data.stride=1e1"])


def test_resolved_config_round_trips_through_yaml(tmp_path):
    cfg = load_config(overrides=["data.stride=3", "model.name=oracle"])
    path = tmp_path / "config.yaml"
    path.write_text(cfg.to_yaml())
    assert load_config(path) == cfg
    assert yaml.safe_load(path.read_text())["data"]["stride"] == 3


def test_a_nested_section_keeps_its_own_defaults_under_partial_overrides(tmp_path):
    # hybrid.icp is an IcpConfig whose defaults are the paper's hybrid ICP, not the sensor front end's: a file
    # or --set naming one of its keys must leave the others at the hybrid values.
    (tmp_path / "h.yaml").write_text("hybrid: {icp: {gate: 0.2}}\n")
    cfg = load_config(tmp_path / "h.yaml", ["hybrid.icp.huber=0.03"])
    assert cfg.hybrid.icp.gate == 0.2 and cfg.hybrid.icp.huber == 0.03
    assert cfg.hybrid.icp.iterations == (6, 4, 3) and cfg.icp.iterations == (10, 6, 4)
    assert load_config(tmp_path / "h.yaml").hybrid.icp.huber == 0.02
    path = tmp_path / "resolved.yaml"
    path.write_text(cfg.to_yaml())
    assert load_config(path) == cfg


def test_a_key_that_moved_into_a_nested_section_says_where_it_went():
    with pytest.raises(ConfigError, match="unknown key 'hybrid.huber'; it is now 'hybrid.icp.huber'"):
        load_config(overrides=["hybrid.huber=0.03"])
    with pytest.raises(ConfigError, match="hybrid.icp.huber must be a number"):
        load_config(overrides=["hybrid.icp.huber=abc"])
    with pytest.raises(ConfigError, match="'hybrid.icp' must be a mapping"):
        load_config(overrides=["hybrid.icp=3"])


def test_profile_defaults_off():
    assert load_config().runtime.profile is False
    assert load_config(overrides=["runtime.profile=true"]).runtime.profile is True
    with pytest.raises(ConfigError, match="runtime.profile"):
        load_config(overrides=["runtime.profile=sometimes"])


def test_reduced_weights_need_a_matching_precision():
    assert load_config().model.weights_dtype == "auto"
    cfg = load_config(overrides=["model.weights_dtype=bfloat16"])
    assert (cfg.model.weights_dtype, cfg.model.precision) == ("bfloat16", "auto")
    assert load_config(overrides=["model.weights_dtype=float16", "model.precision=fp16"]).model.weights_dtype == "float16"
    assert load_config(overrides=["model.weights_dtype=float32", "model.precision=bf16"]).model.precision == "bf16"
    with pytest.raises(ConfigError, match="cannot compute in model.precision fp32"):
        load_config(overrides=["model.weights_dtype=bfloat16", "model.precision=fp32"])
    with pytest.raises(ConfigError, match="would round every weight twice: use precision bf16 or auto"):
        load_config(overrides=["model.weights_dtype=bfloat16", "model.precision=fp16"])
    with pytest.raises(ConfigError, match="model.weights_dtype must be one of auto, float32, bfloat16, float16"):
        load_config(overrides=["model.weights_dtype=bf16"])


def test_compile_defaults_off():
    assert load_config().model.compile is False
    assert load_config(overrides=["model.compile=true"]).model.compile is True
    with pytest.raises(ConfigError, match="model.compile"):
        load_config(overrides=["model.compile=maybe"])


def _is_numeric(tp) -> bool:
    """int, float, a tuple of them, or one of those or null."""
    args = [a for a in typing.get_args(tp) if a is not type(None) and a is not Ellipsis]
    if tp in (int, float):
        return True
    if typing.get_origin(tp) is tuple:
        return any(a in (int, float) for a in args)
    return typing.get_origin(tp) in (typing.Union, type(int | None)) and any(map(_is_numeric, args))


def numeric_fields_without_a_rule(cls: type, prefix: str) -> list[str]:
    """'section.key' for every numeric field of the dataclass ``cls`` (nested sections included) that declares
    no rule (``doc(..., ge=...)``)."""
    hints, out = typing.get_type_hints(cls), []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += numeric_fields_without_a_rule(hints[f.name], f"{prefix}{f.name}.")
        elif _is_numeric(hints[f.name]) and "rule" not in f.metadata:
            out.append(prefix + f.name)
    return out


def test_every_numeric_setting_has_a_rule():
    # A number without a rule loads whatever its value (tsdf.voxel_size=0 used to map a whole sequence and then
    # fail in the TSDF): each states its physical range, checked before the first frame.
    assert numeric_fields_without_a_rule(Config, "") == []


def test_the_rule_check_finds_a_number_without_a_rule():
    @dataclasses.dataclass(frozen=True)
    class Inner(Section, key="inner"):
        ruled: float = doc("A distance.", gt=0, default=1.0)
        free: tuple[int, ...] = doc("Counts.", default=(1,))

    @dataclasses.dataclass(frozen=True)
    class Outer:
        limit: int | None = doc("A count.", default=None)
        name: str = doc("Not a number.", default="")
        inner: Inner = dataclasses.field(default_factory=Inner)

    assert numeric_fields_without_a_rule(Outer, "") == ["limit", "inner.free"]


@pytest.mark.parametrize("setting, message", [
    ("tsdf.voxel_size=0", "tsdf.voxel_size must be > 0, got 0"),
    ("tracking.sigma_log_depth=0", "tracking.sigma_log_depth must be > 0, got 0"),
    ("keyframes.min_overlap=1.5", "keyframes.min_overlap must be in [0, 1], got 1.5"),
    ("matching.max_iter=-1", "matching.max_iter must be >= 0, got -1"),
    ("oracle.hole_fraction=1.2", "oracle.hole_fraction must be in [0, 1], got 1.2"),
    ("reloc.min_match_fraction=-0.1", "reloc.min_match_fraction must be in [0, 1], got -0.1"),
    ("tsdf.block_count=0", "tsdf.block_count must be >= 1 or null, got 0"),
    ("icp.iterations=[10, 0, 4]", "icp.iterations[1] must be >= 1, got 0"),
    ("hybrid.icp.iterations=[6, 4, -3]", "icp.iterations[2] must be >= 1, got -3"),
    ("depth_noise.coefficients=[0.001, 0.002]", "depth_noise.coefficients must be 3 values, got [0.001, 0.002]"),
])
def test_a_value_outside_its_range_is_refused_naming_the_key(setting, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_config(overrides=[setting])


def test_values_the_code_handles_at_the_edge_of_a_range_load():
    # The ends that mean something: 0 iterations (the starting pose), 0 = keep every point, an inlier floor above
    # 1 (every hybrid ICP frame falls back to the network; a test uses it), a match fraction of exactly 1.
    cfg = load_config(overrides=["tracking.max_iter=0", "matching.max_iter=0", "map.voxel_size=0",
                                 "hybrid.icp.min_inlier_fraction=1.01", "backend.min_match_fraction=1",
                                 "keyframes.map_only_max=0", "tracking.huber=1e12"])
    assert (cfg.tracking.max_iter, cfg.map.voxel_size, cfg.hybrid.icp.min_inlier_fraction) == (0, 0.0, 1.01)


def test_the_solver_settings_are_one_kind_checked_one_way():
    # Tracking's Sim(3) solve and the backend's global solve share their settings' meaning and range; the keys
    # stay flat and each section keeps its own defaults.
    cfg = load_config(overrides=["tracking.max_iter=7", "backend.max_iter=3"])
    assert (cfg.tracking.max_iter, cfg.backend.max_iter) == (7, 3)
    assert (TrackingConfig().sigma_log_depth, BackendConfig().sigma_log_depth) == (10.0, 0.1)
    for f in dataclasses.fields(SolverSettings):
        messages = []
        for section in ("tracking", "backend"):
            with pytest.raises(ConfigError) as info:
                load_config(overrides=[f"{section}.{f.name}=-1"])
            messages.append(str(info.value).replace(section, "SECTION"))
        assert messages[0] == messages[1] and f"SECTION.{f.name} must be" in messages[0]


def test_config_list_shows_each_rule(capsys):
    assert main(["config", "--list"]) == 0
    section, lines = "", {}
    for line in capsys.readouterr().out.splitlines():
        if not line.startswith(" "):
            section = line.rstrip(":")
        else:
            lines[f"{section}.{line.split(':')[0].strip()}"] = line
    assert "(> 0) Voxel edge (metres)." in lines["tsdf.voxel_size"]
    assert "(in [0, 1])" in lines["keyframes.min_overlap"]
    assert "(each >= 1)" in lines["icp.iterations"] and "(each >= 1)" in lines["hybrid.icp.iterations"]
    assert "(>= 1 or null)" in lines["runtime.threads"]
    assert "(3 values)" in lines["depth_noise.coefficients"]
    assert "(one of pow3r, sensor, oracle)" in lines["model.name"]
    assert "# (" not in lines["data.calib"]  # a path admits any string
