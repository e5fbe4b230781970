"""Typed, frozen configuration: defaults < YAML file (with a ``base:`` chain) < ``--set`` < CLI flags.

Every section is a frozen dataclass (`pow3rmap.config.schema.Section`); each field carries its meaning and
unit in ``metadata["doc"]`` and the values it admits in ``metadata["rule"]``. Components receive the section
they need (``Tracker(cfg.tracking, device)``); nothing reads a global configuration.

YAML files hold one mapping per section (``data: {stride: 2}``). A file may name a parent with
``base: other.yaml`` (relative to the file); parents are loaded first and the child is deep-merged
on top. Unknown sections or keys are an error that lists the valid ones.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import yaml

from ..errors import ConfigError
from .frontend import (DepthNoiseConfig, FeaturePoseConfig, GeometryPoseConfig, HybridConfig, IcpConfig, KeyframeConfig,
                       MatchingConfig, SitesConfig, TrackingConfig)
from .mapping import BackendConfig, MapConfig, RelocConfig, RetrievalConfig, TsdfConfig
from .presets import resolve_file
from .run import DataConfig, ModelConfig, OracleConfig, ResumeConfig, RuntimeConfig, SourceConfig, ViewerConfig
from .schema import Rule, coerce


@dataclass(frozen=True)
class Config:
    """The whole run configuration, one attribute per section."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    feature_pose: FeaturePoseConfig = field(default_factory=FeaturePoseConfig)
    geometry_pose: GeometryPoseConfig = field(default_factory=GeometryPoseConfig)
    sites: SitesConfig = field(default_factory=SitesConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    map: MapConfig = field(default_factory=MapConfig)
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    hybrid: HybridConfig = field(default_factory=HybridConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    reloc: RelocConfig = field(default_factory=RelocConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    source: SourceConfig = field(default_factory=SourceConfig)
    resume: ResumeConfig = field(default_factory=ResumeConfig)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)

    def __post_init__(self) -> None:
        # Rules across sections: rejected at start, with the reason.
        if self.hybrid.enabled and self.model.name == "sensor":
            raise ConfigError("hybrid mode alternates network passes with ICP frames; the sensor model has no "
                              "network (use --model pow3r or oracle, or drop --mode hybrid)")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (YAML/JSON serialisable)."""
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        """The resolved configuration as YAML text, loadable by `load_config`."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


# ------------------------------------------------------------------------------------------------
# Loading


def load_config(
    path: str | Path | None = None,
    overrides: Sequence[str] = (),
    flags: Mapping[str, Any] | None = None,
) -> Config:
    """Build a `Config`.

    Args:
        path: optional YAML file (may chain ``base:`` files), or the name of a shipped preset
            (``ablation/L4``; `pow3rmap.config.presets`) where no such file exists.
        overrides: ``section.key=value`` strings; values are parsed as YAML scalars/lists.
        flags: ``{"section.key": value}`` from dedicated CLI options; applied last, ``None`` values skipped.

    Raises:
        ConfigError: unreadable file, unknown section/key (the message lists the valid ones), bad value type.
    """
    tree: dict[str, Any] = {}
    if path is not None:
        tree = _load_yaml_chain(_config_file(path), seen=())
        _build(tree, str(path))  # validate this layer so errors name the file
    set_tree: dict[str, Any] = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or "." not in key:
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        section, _, name = key.strip().partition(".")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {key}: value {raw!r} is not valid YAML ({exc.problem})") from None
        _set_nested(set_tree.setdefault(section, {}), name, value)
    _build(set_tree, "--set")
    flag_tree: dict[str, Any] = {}
    for key, value in (flags or {}).items():
        if value is not None:
            section, _, name = key.partition(".")
            _set_nested(flag_tree.setdefault(section, {}), name, value)
    return _build(_deep_merge(_deep_merge(tree, set_tree), flag_tree), "command line")


def _config_file(path: str | Path) -> Path:
    resolved = resolve_file(path)
    if not resolved.exists():
        raise ConfigError("no such file, nor a shipped preset of that name (`pow3rmap config --presets` lists "
                          "them)", resolved)
    return resolved


def _set_nested(tree: dict[str, Any], dotted: str, value: Any) -> None:
    """``tree["icp"]["huber"] = value`` for ``dotted`` = ``icp.huber`` (a key of a nested section)."""
    *parents, leaf = dotted.split(".")
    for name in parents:
        child = tree.get(name)
        if not isinstance(child, dict):
            child = tree[name] = {}
        tree = child
    tree[leaf] = value


# Keys naming files: a relative path inside a configuration file is relative to that file (as base:
# is), so presets can point at each other wherever the command is run from.
_FILE_KEYS = (("data", "calib"), ("data", "colour_calib"), ("model", "checkpoint"), ("backend", "confidence_map"), ("retrieval", "codebook"),
              ("resume", "map"))


def _resolve_file_paths(tree: dict[str, Any], path: Path) -> None:
    for section, key in _FILE_KEYS:
        values = tree.get(section)
        if isinstance(values, dict) and isinstance(values.get(key), str) and values[key]:
            if not Path(values[key]).expanduser().is_absolute():
                values[key] = str((path.parent / values[key]).resolve())


def _load_yaml_chain(path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    resolved = path.resolve()
    if resolved in seen:
        raise ConfigError("base: chain is circular", path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read configuration ({exc.strerror})", path) from None
    try:
        tree = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML ({getattr(exc, 'problem', exc)})", path) from None
    if not isinstance(tree, dict):
        raise ConfigError("a configuration file must hold a mapping of sections", path)
    _resolve_file_paths(tree, path)
    base = tree.pop("base", None)
    if base is None:
        return tree
    if not isinstance(base, str):
        raise ConfigError("base: must be a file name", path)
    parent = _load_yaml_chain((path.parent / base), seen + (resolved,))
    return _deep_merge(parent, tree)


def _deep_merge(parent: dict[str, Any], child: dict[str, Any]) -> dict[str, Any]:
    out = dict(parent)
    for key, value in child.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _build(tree: dict[str, Any], source: str) -> Config:
    hints = typing.get_type_hints(Config)
    valid_sections = [f.name for f in dataclasses.fields(Config)]
    sections: dict[str, Any] = {}
    for name, values in tree.items():
        if name not in hints:
            raise ConfigError(f"{source}: unknown section '{name}'; valid sections: {', '.join(valid_sections)}")
        if values is None:
            values = {}
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section '{name}' must be a mapping of keys")
        sections[name] = _build_section(hints[name], name, values, source)
    return Config(**sections)


def _build_section(cls: type, section: str, values: dict[str, Any], source: str, base: Any = None) -> Any:
    """The section ``cls`` from ``values``; keys it does not name keep ``base``'s values (a nested section's
    defaults) or the class defaults."""
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in values.items():
        if key not in hints:
            raise ConfigError(f"{source}: unknown key '{section}.{key}'; {_moved(cls, section, key)}valid keys of "
                              f"'{section}': {', '.join(valid)}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):  # a nested section, e.g. hybrid.icp
            if value is None:
                value = {}
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: '{section}.{key}' must be a mapping of keys")
            default = next(f for f in dataclasses.fields(cls) if f.name == key).default_factory()  # type: ignore[misc]
            kwargs[key] = _build_section(tp, f"{section}.{key}", value, source, base=default)
        else:
            try:
                kwargs[key] = coerce(value, tp)
            except ConfigError as exc:
                raise ConfigError(f"{source}: {section}.{key} {exc.rule}") from None
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError as exc:  # a field's rule or a section's validate: say where the value came from
        raise ConfigError(f"{source}: {exc}") from None


def _moved(cls: type, section: str, key: str) -> str:
    """'it is now section.sub.key; ' when ``key`` belongs to a nested section of ``cls`` (old flat names)."""
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp) and key in {g.name for g in dataclasses.fields(tp)}:
            return f"it is now '{section}.{f.name}.{key}'; "
    return ""


def describe() -> str:
    """Every section and key with its default, the values it admits and its documentation (for ``pow3rmap config
    --list``): ``  huber: 0.05  # (> 0) Huber threshold ...``."""
    lines = []
    for sec in dataclasses.fields(Config):
        lines.append(f"{sec.name}:")
        _describe_fields(typing.get_type_hints(Config)[sec.name], "", lines)
    return "\n".join(lines)


def _describe_fields(cls: type, prefix: str, lines: list[str], defaults: Any = None) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if defaults is not None:
            default = getattr(defaults, f.name)
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if dataclasses.is_dataclass(hints[f.name]):
            lines.append(f"  {prefix}{f.name}:  # {f.metadata.get('doc', '')}")
            _describe_fields(hints[f.name], f"{prefix}{f.name}.", lines, default)
        else:
            admits = _admits(f.metadata.get("rule"), hints[f.name])
            lines.append(f"  {prefix}{f.name}: {default!r}  # {f'({admits}) ' if admits else ''}"
                         f"{f.metadata.get('doc', '')}")


def _admits(rule: Rule | None, tp: Any) -> str:
    """The values a field admits, for the listing: its rule ('> 0', 'each >= 1'), or its type's choices (a
    Literal), with 'or null' where null is admitted; '' for fields that take any value of their type."""
    args = typing.get_args(tp)
    nullable = typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args
    inner = next((a for a in args if a is not type(None)), tp) if nullable else tp
    if rule is not None:
        text = rule.summary(is_list=typing.get_origin(inner) is tuple)
    elif typing.get_origin(inner) is Literal:
        text = f"one of {', '.join(map(str, typing.get_args(inner)))}"
    else:
        return ""
    return f"{text} or null" if nullable else text
