"""The panel file: its format, and `load_panel`, which checks it (``pow3rmap eval panel PANEL.yaml``).

Panel file (YAML)::

    name: tum_fr1                       # optional, for the tables
    root: ../../../datasets/tum         # optional: sequence paths are relative to it (default: the panel's
                                        # folder; a relative root is relative to the panel file; --root overrides)
    defaults:                           # optional, applied to every sequence
      model: pow3r
      config: ../ablation/L5.yaml       # config, calib and reference files: relative to the panel file
      stride: 2
      set: ["backend.mode=single"]     # extra --set overrides
    sequences:
      - name: fr1_desk                  # unique
        path: rgbd_dataset_freiburg1_desk
        dataset: TUM                    # table the row goes to
        gt: groundtruth.txt             # optional: relative to the sequence folder; default: the sequence's own GT
        format: tum                     # optional, like run --format
        calib: ...                      # optional, like run --calib
        reference: room.ply             # optional GT geometry for Chamfer: a cloud, or `gt-depth` for the
                                        # paper's reference (GT depth at GT poses, `eval reference`)
        reference_every: 20             # optional: frames used for a gt-depth reference (every N-th)
        align: sim3                     # optional: how the trajectory aligns the map for Chamfer: sim3 (the
                                        # paper, default), se3 (rigid: a metric map stays metric) or none

Every problem of the file (unknown keys, missing sequences, duplicate names, settings ``pow3rmap run`` would
refuse) is reported together, in one `PanelError`, before anything runs. What a panel does with the
sequences is described in the package's docstring (`pow3rmap/eval/panel/__init__.py`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable

import yaml

from ...config import coerce_fields, doc, load_config
from ...config.presets import resolve_file
from ...errors import ConfigError, Pow3rmapError

ALIGNMENTS = ("sim3", "se3", "none")
GT_DEPTH_REFERENCE = "gt-depth"  # `reference:` value for the paper's reference cloud


@dataclass(frozen=True)
class PanelEntry:
    """The schema of one ``sequences:`` entry (``defaults:`` merged in): typed and checked by the configuration's
    own loader (`pow3rmap.config.coerce_fields`). Paths are as written; `PanelSequence` holds them resolved."""

    name: str = doc("Unique name: the run's folder and the table row.", default="")
    path: Any = doc("Sequence folder, relative to the panel's root.", default=None)
    dataset: Any = doc("Table the row goes to.", default="panel")
    gt: Any = doc("GT file relative to the sequence folder; null = the sequence's own GT.", default=None)
    format: Any = doc("Dataset layout, as run --format.", default=None)
    calib: Any = doc("Calibration file, as run --calib (relative to the panel file).", default=None)
    reference: Any = doc("GT geometry for Chamfer: a cloud (relative to the panel file) or gt-depth.", default=None)
    reference_every: int = doc("Frames used for a gt-depth reference (every N-th).", ge=1, default=20)
    model: Any = doc("Front end, as run --model.", default=None)
    config: Any = doc("Configuration file, as run --config (relative to the panel file).", default=None)
    stride: int | None = doc("Use every N-th frame, as run --stride.", ge=1, default=None)
    set: tuple[str, ...] = doc("Extra --set overrides ('section.key=value').", default=())
    align: str = doc("How the all-frame trajectory aligns the map for Chamfer.", choices=ALIGNMENTS, default="sim3")


SEQUENCE_KEYS = {f.name for f in fields(PanelEntry)}
DEFAULT_KEYS = SEQUENCE_KEYS - {"name", "path", "gt"}
TOP_KEYS = {"name", "root", "defaults", "sequences"}


class PanelError(Pow3rmapError):
    """A panel file that breaks its rules; the message lists every problem."""


@dataclass(frozen=True)
class PanelSequence:
    """One checked entry of a panel file: absolute paths, the defaults merged in."""

    name: str
    path: Path
    dataset: str
    gt: Path | None = None
    format: str | None = None
    calib: Path | None = None
    reference: Path | str | None = None  # a cloud file, or GT_DEPTH_REFERENCE
    reference_every: int = 20
    model: str | None = None
    config: Path | None = None
    stride: int | None = None
    set: tuple[str, ...] = ()
    align: str = "sim3"  # how the all-frame trajectory aligns the map for Chamfer (ALIGNMENTS)


def load_panel(path: str | Path, root: str | Path | None = None, only: Iterable[str] | None = None,
               align_override: str | None = None) -> tuple[str, list[PanelSequence]]:
    """Read and check a panel file; every problem is collected and raised together.

    `root` overrides the file's ``root`` (sequence paths are relative to it); `only` keeps the named
    sequences, in the file's order (an unknown name is a problem too).
    """
    path = resolve_file(path)  # a file, or a shipped panel's name (panels/bundled)
    tree = _read_panel(path)
    problems, defaults, entries = _top_level_problems(tree)
    if root is not None:
        seq_root = Path(root).expanduser().resolve()
    else:
        seq_root = _resolve(path.parent, tree["root"]) if tree.get("root") else path.parent
    wanted = None if only is None else list(dict.fromkeys(only))
    sequences, seen = [], set()
    for n, entry in enumerate(entries):
        where = f"sequences[{n}]"
        if not isinstance(entry, dict):
            problems.append(f"{where} must be a mapping")
            continue
        problems += _unknown_keys(where, entry, SEQUENCE_KEYS)
        merged = {**defaults, **entry}
        name = merged.get("name")
        if not isinstance(name, str) or not name:
            problems.append(f"{where}: needs a 'name'")
            continue
        if name in seen:
            problems.append(f"{where}: duplicate name '{name}'")
        seen.add(name)
        if wanted is not None and name not in wanted:
            continue  # not selected: its folder need not exist here
        if "path" not in merged:
            problems.append(f"{name}: needs a 'path'")
            continue
        if align_override is not None:
            merged["align"] = align_override
        seq, seq_problems = _sequence(merged, seq_root, path.parent)
        problems += [f"{name}: {p}" for p in seq_problems + _config_problems(seq)]
        sequences.append(seq)
    if wanted is not None:
        problems += [f"--only: no sequence named '{w}'" for w in wanted if w not in seen]
    if not problems and not sequences:
        problems.append("no sequence selected")
    if problems:
        raise PanelError("; ".join(problems), path)
    return str(tree.get("name") or path.stem), sequences


def _read_panel(path: Path) -> dict:
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PanelError("panel file does not exist", path) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise PanelError(f"cannot read the panel ({exc})".replace("\n", " "), path) from None
    if not isinstance(tree, dict):
        raise PanelError("a panel is a mapping with 'sequences' (and optional 'name', 'root', 'defaults')", path)
    return tree


def _unknown_keys(where: str, values: dict, valid: set[str]) -> list[str]:
    prefix = f"{where}: " if where else ""
    return [f"{prefix}unknown key '{k}' (valid: {', '.join(sorted(valid))})" for k in values if k not in valid]


def _top_level_problems(tree: dict) -> tuple[list[str], dict, list]:
    """(problems of the file's top level and its defaults, the valid defaults, the sequence entries)."""
    problems = _unknown_keys("", tree, TOP_KEYS)
    defaults = tree.get("defaults") or {}
    if not isinstance(defaults, dict):
        problems.append("'defaults' must be a mapping")
        defaults = {}
    problems += _unknown_keys("defaults", defaults, DEFAULT_KEYS)
    entries = tree.get("sequences")
    if not isinstance(entries, list) or not entries:
        problems.append("'sequences' must be a non-empty list")
        entries = []
    return problems, {k: v for k, v in defaults.items() if k in DEFAULT_KEYS}, entries


def _sequence(merged: dict, seq_root: Path, base: Path) -> tuple[PanelSequence, list[str]]:
    """The entry ``merged`` (its name and path present) as a `PanelSequence`, and its problems: files that do
    not exist, and values that break `PanelEntry`'s types and rules (those keep their defaults)."""
    if not merged.get("set"):
        merged = {**merged, "set": []}  # 'set:' left empty: no overrides
    values, broken = coerce_fields(PanelEntry, merged)
    entry = PanelEntry(**values)
    problems = []
    seq_path = _resolve(seq_root, entry.path)
    if not seq_path.is_dir():
        problems.append(f"sequence folder {seq_path} does not exist")
    gt = _resolve(seq_path, entry.gt) if entry.gt else None
    if gt is not None and seq_path.is_dir() and not gt.is_file():  # (a missing folder is one problem)
        problems.append(f"GT file {gt} does not exist")
    if entry.reference == GT_DEPTH_REFERENCE:
        reference: Path | str | None = GT_DEPTH_REFERENCE
    else:
        reference = _resolve(base, entry.reference) if entry.reference else None
    files = {k: _resolve(base, getattr(entry, k)) if getattr(entry, k) else None for k in ("calib", "config")}
    files["reference"] = reference if isinstance(reference, Path) else None
    problems += [f"{k} file {p} does not exist" for k, p in files.items() if p is not None and not p.is_file()]
    problems += [f"'{key}' {problem}" for key, problem in broken]
    seq = PanelSequence(entry.name, seq_path, str(entry.dataset), gt, entry.format, files["calib"], reference,
                        entry.reference_every, entry.model, files["config"], entry.stride, entry.set, entry.align)
    return seq, problems


def _config_problems(seq: PanelSequence) -> list[str]:
    """What `pow3rmap run` would refuse in the sequence's configuration (model, format, preset, --set).

    Checked here, with the run's own loader, so a typo in one sequence's ``set`` fails the panel file before
    anything runs rather than as that sequence's failed run hours later.
    """
    if seq.config is not None and not seq.config.is_file():
        return []  # already reported as a missing file
    flags = {"model.name": seq.model, "data.format": seq.format, "data.stride": seq.stride}
    try:
        load_config(seq.config, seq.set, flags)
    except ConfigError as exc:
        return [str(exc)]
    return []


def _resolve(base: Path, value) -> Path:
    """`value` as a path: absolute as given, relative to `base` otherwise."""
    p = Path(str(value)).expanduser()
    return p if p.is_absolute() else (base / p).resolve()
