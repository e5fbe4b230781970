"""The presets pow3rmap ships (``pow3rmap/presets/``, in the wheel too), found by name from any folder.

A preset is named by its path under ``pow3rmap/presets/``, with or without ``.yaml``:

- ``default`` — every section and key with its default (users copy from it);
- ``backend_paper``, ``icp_paper_hybrid`` — the paper's backend and hybrid ICP settings;
- ``ablation/L1`` … ``ablation/L7``, ``ablation/map_only_off``, ``ablation/hybrid`` — Table IV's rows;
- ``datasets/<name>`` — a dataset's protocol (stride, format, calibration);
- ``calib/<name>`` — the published cameras of datasets without a calibration file of their own;
- ``panels/<name>`` — evaluation panels (``pow3rmap eval panel``).

``configs/<name>`` (the checkout's folder before the presets moved into the package) names the same preset.
Wherever a command takes a file (``--config``, ``--calib``, ``--colour-calib``, a panel), a path that exists
is that file; a preset is looked up only where no such file exists, so a user's own ``default.yaml`` in
the working folder always wins.
"""

from __future__ import annotations

from pathlib import Path

PRESET_DIR = Path(__file__).resolve().parents[1] / "presets"
_OLD_FOLDER = "configs/"  # the spelling of the docs and scripts written before the move


def preset_names() -> list[str]:
    """Every shipped preset's name (``ablation/L4``), sorted."""
    return sorted(p.relative_to(PRESET_DIR).with_suffix("").as_posix() for p in PRESET_DIR.rglob("*.yaml"))


def find_preset(name: str | Path) -> Path | None:
    """The shipped file that ``name`` names (see the module docstring), or None where none does."""
    text = Path(name).as_posix()
    if text.startswith(_OLD_FOLDER):
        text = text[len(_OLD_FOLDER):]
    if not text or text.startswith(("/", "../")) or "/../" in text:
        return None  # an absolute or escaping path is never a preset
    candidate = PRESET_DIR / (text if text.endswith(".yaml") else text + ".yaml")
    return candidate if candidate.is_file() else None


def resolve_file(path: str | Path) -> Path:
    """``path`` where it exists (or names no preset), else the preset it names.

    Callers read the result as before, so a path that is neither a file nor a preset fails where it is read,
    with that reader's own message naming the path.
    """
    given = Path(path).expanduser()
    if given.exists():
        return given
    return find_preset(path) or given
