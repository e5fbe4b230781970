"""``pow3rmap eval panel PANEL.yaml --out DIR``: run a list of sequences and tabulate them as the paper does.

Panel file (YAML; relative paths are relative to the panel file)::

    name: tum_fr1                       # optional, for the tables
    defaults:                           # optional, applied to every sequence
      model: pow3r
      config: ../ablation/L5.yaml
      stride: 2
      set: ["backend.mode=single"]     # extra --set overrides
    sequences:
      - name: fr1_desk                  # unique
        path: /data/tum/rgbd_dataset_freiburg1_desk
        dataset: TUM                    # table the row goes to
        gt: groundtruth.txt             # optional: relative to the sequence folder; default: the sequence's own GT
        format: tum                     # optional, like run --format
        calib: ...                      # optional, like run --calib
        reference: room.ply             # optional GT geometry: Chamfer against it

Every problem of the file (unknown keys, missing sequences, duplicate names) is reported together, before
anything runs. Each sequence runs as its own ``pow3rmap run`` process (a local pool, ``--jobs``); one that
fails is recorded with its error and the panel goes on. Finished runs are reused unless ``--force``.

Per sequence: keyframe and all-frame ATE (Sim3 and SE3, via `eval.trajectory.ape`), completion (all keyframe
poses finite and the trajectory's extent within 2× the ground truth's, paper Sec. IV-A; extent = diagonal
of the positions' bounding box, over the time the ground truth covers), Chamfer where ``reference`` is given, wall time and FPS. Outputs:
``results.csv``, ``results.json`` and ``results.md`` (per dataset: the rows, mean and median over completed
sequences, and the ETH3D-style AUC of success vs threshold up to 0.5 m: ∫₀^0.5 #{ATE ≤ t} dt, so N
sequences give at most N/2).
"""

from __future__ import annotations

import csv
import json
import math
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..errors import Pow3rmapError, TrajectoryError
from ..io.atomic import atomic_path

SEQUENCE_KEYS = {"name", "path", "dataset", "gt", "format", "calib", "reference", "model", "config", "stride", "set"}
DEFAULT_KEYS = {"model", "config", "stride", "set", "format", "calib", "dataset"}
TOP_KEYS = {"name", "defaults", "sequences"}
AUC_MAX_THRESHOLD = 0.5  # metres
COMPLETION_EXTENT_RATIO = 2.0


class PanelError(Pow3rmapError):
    """A panel file that breaks its rules; the message lists every problem."""


@dataclass(frozen=True)
class PanelSequence:
    name: str
    path: Path
    dataset: str
    gt: Path | None = None
    format: str | None = None
    calib: Path | None = None
    reference: Path | None = None
    model: str | None = None
    config: Path | None = None
    stride: int | None = None
    set: tuple[str, ...] = ()


@dataclass
class SequenceResult:
    name: str
    dataset: str
    status: str  # "ok", "failed", "incomplete"
    error: str = ""
    frames: int = 0
    keyframes: int = 0
    wall_s: float = float("nan")
    fps: float = float("nan")
    ate_kf_sim3: float = float("nan")
    ate_kf_se3: float = float("nan")
    ate_all_sim3: float = float("nan")
    ate_all_se3: float = float("nan")
    chamfer: float = float("nan")
    extra: dict = field(default_factory=dict)


def load_panel(path: str | Path) -> tuple[str, list[PanelSequence]]:
    """Read and check a panel file; every problem is collected and raised together."""
    path = Path(path)
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PanelError("panel file does not exist", path) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise PanelError(f"cannot read the panel ({exc})".replace("\n", " "), path) from None
    if not isinstance(tree, dict):
        raise PanelError("a panel is a mapping with 'sequences' (and optional 'name', 'defaults')", path)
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
        if "path" not in merged:
            problems.append(f"{name}: needs a 'path'")
            continue
        seq_path = _resolve(base, merged["path"])
        if not seq_path.is_dir():
            problems.append(f"{name}: sequence folder {seq_path} does not exist")
        gt = _resolve(seq_path, merged["gt"]) if merged.get("gt") else None
        if gt is not None and not gt.is_file():
            problems.append(f"{name}: GT file {gt} does not exist")
        optional = {k: _resolve(base, merged[k]) if merged.get(k) else None for k in ("calib", "reference", "config")}
        problems += [f"{name}: {k} file {p} does not exist" for k, p in optional.items() if p is not None and not p.is_file()]
        sets = merged.get("set") or []
        if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
            problems.append(f"{name}: 'set' must be a list of 'section.key=value' strings")
            sets = []
        sequences.append(PanelSequence(name, seq_path, str(merged.get("dataset", "panel")), gt, merged.get("format"),
                                       optional["calib"], optional["reference"], merged.get("model"),
                                       optional["config"], merged.get("stride"), tuple(sets)))
    if problems:
        raise PanelError("; ".join(problems), path)
    return str(tree.get("name") or path.stem), sequences


def _resolve(base: Path, value) -> Path:
    p = Path(str(value)).expanduser()
    return p if p.is_absolute() else (base / p).resolve()


def _run_one(seq: PanelSequence, out: Path, force: bool) -> str:
    """Run the sequence (unless a finished run is there); '' or the error's last line."""
    if (out / "summary.json").is_file() and not force:
        return ""
    cmd = [sys.executable, "-m", "pow3rmap", "-q", "run", str(seq.path), "--out", str(out), "--overwrite"]
    for flag, value in (("--model", seq.model), ("--config", seq.config), ("--stride", seq.stride),
                        ("--format", seq.format), ("--calib", seq.calib)):
        if value is not None:
            cmd += [flag, str(value)]
    for s in seq.set:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
        return lines[-1] if lines else f"exit code {proc.returncode}"
    return ""


def _extent(positions: np.ndarray) -> float:
    return float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0))) if len(positions) else 0.0


def _evaluate(seq: PanelSequence, out: Path) -> SequenceResult:
    from ..eval.trajectory import ape
    from ..io.datasets import open_sequence
    from ..io.trajectory import Trajectory, read_trajectory, read_tum

    result = SequenceResult(seq.name, seq.dataset, "ok")
    summary = json.loads((out / "summary.json").read_text())
    result.frames, result.keyframes = summary.get("frames", 0), summary.get("keyframes", 0)
    result.wall_s, result.fps = summary.get("wall_s", float("nan")), summary.get("fps", float("nan"))
    keyframes, frames = read_tum(out / "keyframes.txt"), read_tum(out / "trajectory.txt")
    if seq.gt is not None:
        gt = read_trajectory(seq.gt)
    else:
        s = open_sequence(seq.path, format=seq.format, calib=seq.calib)
        if not s.has_gt:
            result.extra["note"] = "no ground truth"
            return result
        ok = np.all(np.isfinite(s.gt_poses.reshape(len(s), -1)), axis=1)
        gt = Trajectory.from_matrices(s.stamps[ok], s.gt_poses[ok])
    finite = bool(np.isfinite(keyframes.positions).all())
    # Extents over the time the ground truth covers (a GT may cover only part of the run).
    covered = (frames.stamps >= gt.stamps.min() - 0.02) & (frames.stamps <= gt.stamps.max() + 0.02)
    complete = finite and _extent(frames.positions[covered]) <= COMPLETION_EXTENT_RATIO * _extent(gt.positions)
    if not complete:
        result.status = "incomplete"
        result.extra["note"] = "trajectory not finite or extent > 2x the ground truth's"
    for traj, key in ((keyframes, "kf"), (frames, "all")):
        for align in ("sim3", "se3"):
            try:
                setattr(result, f"ate_{key}_{align}", ape(gt, traj, align=align, max_diff=0.02).rmse)
            except TrajectoryError as exc:  # e.g. fewer than 3 keyframes to align: that number is absent
                result.extra[f"ate_{key}_{align}"] = str(exc)
    if seq.reference is not None:
        proc = subprocess.run([sys.executable, "-m", "pow3rmap", "-q", "eval", "geometry", "--est",
                               str(out / "pointcloud.ply"), "--ref", str(seq.reference), "--est-traj",
                               str(out / "trajectory.txt"), "--gt-traj", str(seq.gt), "--json"],
                              capture_output=True, text=True)
        if proc.returncode == 0:
            result.chamfer = json.loads(proc.stdout)["chamfer"]
        else:
            result.extra["chamfer_error"] = proc.stderr.strip().splitlines()[-1:]
    return result


def auc(ates: list[float], max_threshold: float = AUC_MAX_THRESHOLD) -> float:
    """∫₀^max #{ATE ≤ t} dt (failed sequences: NaN, never a success) = Σ max(0, max − ATE)."""
    return float(sum(max(0.0, max_threshold - a) for a in ates if math.isfinite(a)))


def run_panel(panel: str | Path, out: str | Path, jobs: int = 1, force: bool = False) -> list[SequenceResult]:
    """Run and evaluate every sequence of a panel; write results.csv/json/md into ``out``."""
    name, sequences = load_panel(panel)
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)

    def one(seq: PanelSequence) -> SequenceResult:
        run_dir = out / "runs" / seq.name
        error = _run_one(seq, run_dir, force)
        if error:
            return SequenceResult(seq.name, seq.dataset, "failed", error=error)
        try:
            return _evaluate(seq, run_dir)
        except (Pow3rmapError, OSError, ValueError) as exc:  # recorded: one sequence never stops the panel
            return SequenceResult(seq.name, seq.dataset, "failed", error=f"evaluation: {exc}")

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:  # each worker drives one `pow3rmap run` process
        results = list(pool.map(one, sequences))
    _write(out, name, results)
    return results


def _write(out: Path, name: str, results: list[SequenceResult]) -> None:
    rows = [asdict(r) for r in results]
    columns = [k for k in rows[0] if k != "extra"]
    with atomic_path(out / "results.csv") as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    with atomic_path(out / "results.json") as tmp:
        Path(tmp).write_text(json.dumps({"panel": name, "sequences": rows}, indent=2, allow_nan=True) + "\n",
                             encoding="utf-8")
    with atomic_path(out / "results.md") as tmp:
        Path(tmp).write_text(markdown(name, results), encoding="utf-8")


def _fmt(x: float, unit: float = 1.0, digits: int = 4) -> str:
    return f"{x * unit:.{digits}f}" if math.isfinite(x) else "X"


def markdown(name: str, results: list[SequenceResult]) -> str:
    """Paper-style tables, one per dataset (X: failed or incomplete, means over completed sequences)."""
    lines = [f"# Panel {name}", ""]
    for dataset in dict.fromkeys(r.dataset for r in results):
        rs = [r for r in results if r.dataset == dataset]
        lines += [f"## {dataset}", "", "| sequence | ATE KF Sim3 (m) | ATE KF SE3 (m) | ATE all Sim3 (m) | ATE all SE3 (m) "
                  "| Chamfer (cm) | keyframes | FPS | status |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rs:
            done = r.status == "ok"
            cells = [_fmt(r.ate_kf_sim3 if done else math.nan), _fmt(r.ate_kf_se3 if done else math.nan),
                     _fmt(r.ate_all_sim3 if done else math.nan), _fmt(r.ate_all_se3 if done else math.nan),
                     _fmt(r.chamfer, 100, 2), str(r.keyframes), _fmt(r.fps, 1, 1), r.status + (f": {r.error}" if r.error else "")]
            lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
        completed = [r for r in rs if r.status == "ok"]
        means, medians = [], []
        for key in ("ate_kf_sim3", "ate_kf_se3", "ate_all_sim3", "ate_all_se3"):
            vals = [getattr(r, key) for r in completed if math.isfinite(getattr(r, key))]
            means.append(_fmt(statistics.mean(vals)) if vals else "X")
            medians.append(_fmt(statistics.median(vals)) if vals else "X")
        lines += [f"| **mean ({len(completed)}/{len(rs)} completed)** | " + " | ".join(means) + " | | | | |",
                  "| **median** | " + " | ".join(medians) + " | | | | |", "",
                  f"AUC of success vs threshold up to {AUC_MAX_THRESHOLD} m (keyframe Sim3 ATE, max {len(rs) * AUC_MAX_THRESHOLD:g}): "
                  f"{auc([r.ate_kf_sim3 if r.status == 'ok' else math.nan for r in rs]):.3f}", ""]
    return "\n".join(lines)
