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

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import yaml

from ...config import load_config
from ...errors import ConfigError, Pow3rmapError

SEQUENCE_KEYS = {"name", "path", "dataset", "gt", "format", "calib", "reference", "reference_every", "align", "model",
                 "config", "stride", "set"}
DEFAULT_KEYS = {"model", "config", "stride", "set", "format", "calib", "dataset", "reference", "reference_every",
                "align"}
ALIGNMENTS = ("sim3", "se3", "none")
TOP_KEYS = {"name", "root", "defaults", "sequences"}
GT_DEPTH_REFERENCE = "gt-depth"  # `reference:` value for the paper's reference cloud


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
    path = Path(path)
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PanelError("panel file does not exist", path) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise PanelError(f"cannot read the panel ({exc})".replace("\n", " "), path) from None
    if not isinstance(tree, dict):
        raise PanelError("a panel is a mapping with 'sequences' (and optional 'name', 'root', 'defaults')", path)
    problems = [f"unknown key '{k}' (valid: {', '.join(sorted(TOP_KEYS))})" for k in tree if k not in TOP_KEYS]
    defaults = tree.get("defaults") or {}
    if not isinstance(defaults, dict):
        problems.append("'defaults' must be a mapping")
        defaults = {}
    problems += [f"defaults: unknown key '{k}' (valid: {', '.join(sorted(DEFAULT_KEYS))})"
                 for k in defaults if k not in DEFAULT_KEYS]
    entries = tree.get("sequences")
    if not isinstance(entries, list) or not entries:
        problems.append("'sequences' must be a non-empty list")
        entries = []
    base = path.parent
    if root is not None:
        seq_root = Path(root).expanduser().resolve()
    else:
        seq_root = _resolve(base, tree["root"]) if tree.get("root") else base
    wanted = None if only is None else list(dict.fromkeys(only))
    sequences, seen = [], set()
    for n, entry in enumerate(entries):
        where = f"sequences[{n}]"
        if not isinstance(entry, dict):
            problems.append(f"{where} must be a mapping")
            continue
        merged = {**{k: v for k, v in defaults.items() if k in DEFAULT_KEYS}, **entry}
        problems += [f"{where}: unknown key '{k}' (valid: {', '.join(sorted(SEQUENCE_KEYS))})"
                     for k in entry if k not in SEQUENCE_KEYS]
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
        seq_path = _resolve(seq_root, merged["path"])
        if not seq_path.is_dir():
            problems.append(f"{name}: sequence folder {seq_path} does not exist")
        gt = _resolve(seq_path, merged["gt"]) if merged.get("gt") else None
        if gt is not None and seq_path.is_dir() and not gt.is_file():  # (a missing folder is one problem)
            problems.append(f"{name}: GT file {gt} does not exist")
        reference = merged.get("reference")
        if reference == GT_DEPTH_REFERENCE:
            ref_value: Path | str | None = GT_DEPTH_REFERENCE
        else:
            ref_value = _resolve(base, reference) if reference else None
        optional = {k: _resolve(base, merged[k]) if merged.get(k) else None for k in ("calib", "config")}
        optional["reference"] = ref_value if isinstance(ref_value, Path) else None
        problems += [f"{name}: {k} file {p} does not exist" for k, p in optional.items() if p is not None and not p.is_file()]
        every = merged.get("reference_every", 20)
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            problems.append(f"{name}: 'reference_every' must be an integer >= 1")
            every = 20
        stride = merged.get("stride")
        if stride is not None and (isinstance(stride, bool) or not isinstance(stride, int) or stride < 1):
            problems.append(f"{name}: 'stride' must be an integer >= 1")
        sets = merged.get("set") or []
        if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
            problems.append(f"{name}: 'set' must be a list of 'section.key=value' strings")
            sets = []
        align = merged.get("align", "sim3") if align_override is None else align_override
        if align not in ALIGNMENTS:
            problems.append(f"{name}: 'align' must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
            align = "sim3"
        seq = PanelSequence(name, seq_path, str(merged.get("dataset", "panel")), gt, merged.get("format"),
                            optional["calib"], ref_value, every, merged.get("model"), optional["config"], stride,
                            tuple(sets), align)
        problems += [f"{name}: {p}" for p in _config_problems(seq)]
        sequences.append(seq)
    if wanted is not None:
        problems += [f"--only: no sequence named '{w}'" for w in wanted if w not in seen]
    if not problems and not sequences:
        problems.append("no sequence selected")
    if problems:
        raise PanelError("; ".join(problems), path)
    return str(tree.get("name") or path.stem), sequences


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
