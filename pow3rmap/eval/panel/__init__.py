"""``pow3rmap eval panel PANEL.yaml --out DIR``: run a list of sequences and tabulate them as the paper does.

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

Every problem of the file (unknown keys, missing sequences, duplicate names) is reported together, before
anything runs. Each sequence runs as its own ``pow3rmap run`` process, then is evaluated, in one unit of work
(`run_sequence`) that both executors call: a local pool (``--jobs``) or a Ray cluster (``--ray ADDRESS``, one
GPU per run, `ray.py`). A sequence that fails is recorded with its error and the panel goes on.
Finished runs are reused unless ``--force``.

Per sequence: keyframe and all-frame ATE (Sim3 and SE3, via `eval.trajectory.ape`), completion (all keyframe
poses finite and the trajectory's extent within 2× the ground truth's, paper Sec. IV-A; extent = diagonal
of the positions' bounding box, over the time the ground truth covers), Chamfer where ``reference`` is given
(the map moved by the Sim(3) that aligns the trajectory to the GT, as ``eval geometry --est-traj``), wall
time and FPS. Outputs: ``results.csv``, ``results.json`` and ``results.md`` (per dataset: the rows, mean and
median over completed sequences, and the ETH3D-style AUC of success vs threshold up to 0.5 m:
∫₀^0.5 #{ATE ≤ t} dt, so N sequences give at most N/2).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import platform
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import yaml

from ...errors import Pow3rmapError, TrajectoryError
from ...io.atomic import atomic_path

log = logging.getLogger(__name__)

SEQUENCE_KEYS = {"name", "path", "dataset", "gt", "format", "calib", "reference", "reference_every", "align", "model",
                 "config", "stride", "set"}
DEFAULT_KEYS = {"model", "config", "stride", "set", "format", "calib", "dataset", "reference", "reference_every",
                "align"}
ALIGNMENTS = ("sim3", "se3", "none")
TOP_KEYS = {"name", "root", "defaults", "sequences"}
GT_DEPTH_REFERENCE = "gt-depth"  # `reference:` value for the paper's reference cloud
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
    reference: Path | str | None = None  # a cloud file, or GT_DEPTH_REFERENCE
    reference_every: int = 20
    model: str | None = None
    config: Path | None = None
    stride: int | None = None
    set: tuple[str, ...] = ()
    align: str = "sim3"  # how the all-frame trajectory aligns the map for Chamfer (ALIGNMENTS)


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
    chamfer_align: str = ""  # the alignment the Chamfer was computed after ('' when there is none)
    extra: dict = field(default_factory=dict)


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
    """What `pow3rmap run` would refuse in the sequence's configuration (model, format, preset, --set)."""
    from ...config import load_config
    from ...errors import ConfigError

    if seq.config is not None and not seq.config.is_file():
        return []  # already reported as a missing file
    flags = {"model.name": seq.model, "data.format": seq.format, "data.stride": seq.stride}
    try:
        load_config(seq.config, seq.set, flags)
    except ConfigError as exc:
        return [str(exc)]
    return []


def _resolve(base: Path, value) -> Path:
    p = Path(str(value)).expanduser()
    return p if p.is_absolute() else (base / p).resolve()


# ------------------------------------------------------------------------------------------------
# One sequence: run, then evaluate. Both executors call run_sequence, so results are identical.


def run_sequence(seq: PanelSequence, run_dir: Path, force: bool = False, gpu: str | None = None) -> SequenceResult:
    """Run `seq` into `run_dir` (unless a finished run is there) and evaluate it; never raises for the sequence.

    `gpu`: the CUDA device the run gets (its ``CUDA_VISIBLE_DEVICES``); None leaves the environment as it is
    (on Ray, the task's own GPU).

    The reference cloud of a ``gt-depth`` sequence is cached beside the run (``run_dir.parent.parent /
    references``), so a forced re-run does not rebuild it.
    """
    if not seq.path.is_dir():  # on a Ray worker: the data must be on a filesystem every node mounts
        return SequenceResult(seq.name, seq.dataset, "failed",
                              error=f"sequence folder {seq.path} is not visible on {platform.node()}")
    env = None if gpu is None else {**os.environ, "CUDA_VISIBLE_DEVICES": gpu}
    error = _run(seq, run_dir, force, env)
    if error:
        result = SequenceResult(seq.name, seq.dataset, "failed", error=error)
    else:
        try:
            result = _evaluate(seq, run_dir, run_dir.parent.parent / "references")
        except (Pow3rmapError, OSError, ValueError) as exc:  # recorded: one sequence never stops the panel
            result = SequenceResult(seq.name, seq.dataset, "failed", error=f"evaluation: {exc}")
    # Where it ran (a Ray task gets one GPU through CUDA_VISIBLE_DEVICES, which the run process inherits).
    result.extra.update(node=platform.node(), cuda_visible_devices=(env or os.environ).get("CUDA_VISIBLE_DEVICES"))
    return result


def _run(seq: PanelSequence, out: Path, force: bool, env: dict | None = None) -> str:
    """Run the sequence (unless a finished run is there); '' or the error's last line."""
    if not force and _finished(out):
        return ""
    cmd = [sys.executable, "-m", "pow3rmap", "-q", "run", str(seq.path), "--out", str(out), "--overwrite"]
    for flag, value in (("--model", seq.model), ("--config", seq.config), ("--stride", seq.stride),
                        ("--format", seq.format), ("--calib", seq.calib)):
        if value is not None:
            cmd += [flag, str(value)]
    for s in seq.set:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
        return lines[-1] if lines else f"exit code {proc.returncode}"
    return ""


def _finished(run_dir: Path) -> bool:
    """A run to reuse: it wrote its summary and was not interrupted (an interrupted one runs again)."""
    try:
        return not json.loads((run_dir / "summary.json").read_text()).get("interrupted", False)
    except (OSError, ValueError):
        return False


def _extent(positions: np.ndarray) -> float:
    return float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0))) if len(positions) else 0.0


def _evaluate(seq: PanelSequence, out: Path, references: Path) -> SequenceResult:
    from ..trajectory import ape
    from ...io.datasets import open_sequence
    from ...io.trajectory import Trajectory, read_trajectory, read_tum

    result = SequenceResult(seq.name, seq.dataset, "ok")
    summary = json.loads((out / "summary.json").read_text())
    result.frames, result.keyframes = summary.get("frames", 0), summary.get("keyframes", 0)
    result.wall_s, result.fps = summary.get("wall_s", float("nan")), summary.get("fps", float("nan"))
    keyframes, frames = read_tum(out / "keyframes.txt"), read_tum(out / "trajectory.txt")
    sequence = None
    if seq.gt is not None:
        gt = read_trajectory(seq.gt)
    else:
        sequence = open_sequence(seq.path, format=seq.format, calib=seq.calib)
        if not sequence.has_gt:
            result.extra["note"] = "no ground truth"
            return result
        ok = np.all(np.isfinite(sequence.gt_poses.reshape(len(sequence), -1)), axis=1)
        gt = Trajectory.from_matrices(sequence.stamps[ok], sequence.gt_poses[ok])
    finite = bool(np.isfinite(keyframes.positions).all())
    # Extents over the time the ground truth covers (a GT may cover only part of the run).
    covered = (frames.stamps >= gt.stamps.min() - 0.02) & (frames.stamps <= gt.stamps.max() + 0.02)
    complete = finite and _extent(frames.positions[covered]) <= COMPLETION_EXTENT_RATIO * _extent(gt.positions)
    if not complete:
        result.status = "incomplete"
        result.extra["note"] = "trajectory not finite or extent > 2x the ground truth's"
    alignments = {}
    for traj, key in ((keyframes, "kf"), (frames, "all")):
        for align in ("sim3", "se3"):
            try:
                alignments[key, align] = ape(gt, traj, align=align, max_diff=0.02)
                setattr(result, f"ate_{key}_{align}", alignments[key, align].rmse)
            except TrajectoryError as exc:  # e.g. fewer than 3 keyframes to align: that number is absent
                result.extra[f"ate_{key}_{align}"] = str(exc)
    if seq.reference is not None and complete:
        if seq.align == "none":
            alignments["all", "none"] = ape(gt, frames, align="none", max_diff=0.02)
        if ("all", seq.align) in alignments:
            _chamfer(seq, out, gt, frames, alignments["all", seq.align], sequence, references, result)
        else:
            result.extra["chamfer_error"] = result.extra[f"ate_all_{seq.align}"]
    return result


def _chamfer(seq, out, gt, frames, alignment, sequence, references, result) -> None:
    """Chamfer of the run's map against the reference, after `alignment` (the all-frame trajectory's Sim(3)
    to the GT)."""
    from ..geometry import (align_points, alignment_problem, build_reference, evaluate_geometry, read_cloud,
                                 write_cloud)
    from ...io.datasets import open_sequence

    if seq.reference == GT_DEPTH_REFERENCE:
        ref_path = references / f"{seq.name}_every{seq.reference_every}.ply"
        if not ref_path.is_file():
            sequence = sequence or open_sequence(seq.path, format=seq.format, calib=seq.calib)
            points, colours = build_reference(sequence, every=seq.reference_every)  # the paper's cull per format
            ref_path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(ref_path) as tmp:
                write_cloud(tmp, points, colours)
    else:
        ref_path = seq.reference
    # a rotation-only run cannot place a map (unless it is not moved at all)
    problem = alignment_problem(gt, frames, alignment, max_diff=0.02) if seq.align != "none" else ""
    if problem:
        result.extra["chamfer_error"] = problem
        return
    est, _ = read_cloud(out / "pointcloud.ply")
    ref, _ = read_cloud(ref_path)
    geometry = evaluate_geometry(align_points(est, alignment), ref, est_path=out / "pointcloud.ply", ref_path=ref_path)
    result.chamfer = geometry.chamfer
    result.chamfer_align = seq.align
    result.extra.update(accuracy=geometry.accuracy, completion=geometry.completion, fscore=geometry.fscore,
                        reference=str(ref_path))


def auc(ates: list[float], max_threshold: float = AUC_MAX_THRESHOLD) -> float:
    """∫₀^max #{ATE ≤ t} dt (failed sequences: NaN, never a success) = Σ max(0, max − ATE)."""
    return float(sum(max(0.0, max_threshold - a) for a in ates if math.isfinite(a)))


# ------------------------------------------------------------------------------------------------
# The panel: executors and tables.

Executor = Callable[[list[PanelSequence], list[Path], bool, Callable[[SequenceResult], None]], list[SequenceResult]]


def local_pool(jobs: int, gpus: list[str] | None = None) -> Executor:
    """Threads that each drive one `pow3rmap run` process (the work happens in those processes).

    With `gpus` (CUDA device ids), each running sequence holds one of them for its process, so `jobs`
    runs share len(gpus) GPUs (a GPU gets several runs at once when jobs > len(gpus)).
    """
    import queue

    free: queue.Queue[str] | None = None
    if gpus:
        free = queue.Queue()
        for k in range(max(1, jobs)):
            free.put(gpus[k % len(gpus)])

    def one(seq, run_dir, force):
        if free is None:
            return run_sequence(seq, run_dir, force)
        gpu = free.get()
        try:
            return run_sequence(seq, run_dir, force, gpu)
        finally:
            free.put(gpu)

    def execute(sequences, run_dirs, force, done):
        results: list[SequenceResult | None] = [None] * len(sequences)
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            futures = {pool.submit(one, s, d, force): i for i, (s, d) in enumerate(zip(sequences, run_dirs))}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                done(results[futures[future]])
        return results

    return execute


def run_panel(panel: str | Path, out: str | Path, jobs: int = 1, force: bool = False, *,
              ray_address: str | None = None, gpus: list[str] | None = None, root: str | Path | None = None,
              only: Iterable[str] | None = None, show_progress: bool = False,
              align: str | None = None) -> list[SequenceResult]:
    """Run and evaluate every sequence of a panel; write results.csv/json/md into ``out``.

    With `ray_address` the sequences go to that Ray cluster (one GPU each) instead of a local pool of
    `jobs` (sharing `gpus`, CUDA device ids, one per running sequence); the rows and tables are the same
    either way. `align` overrides every sequence's Chamfer alignment (the panel's ``align`` keys).
    """
    from ...outputs import check_output_dir

    name, sequences = load_panel(panel, root=root, only=only, align_override=align)
    out = Path(out).resolve()
    check_output_dir(out, overwrite=True)  # a file, or not writable: one line, before anything runs
    if ray_address is not None:
        from .ray import ray_cluster

        execute = ray_cluster(ray_address)  # connects first: a bad address fails before anything runs
    else:
        execute = local_pool(jobs, gpus)
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise Pow3rmapError(f"cannot create the output folder ({exc.strerror})", out) from None
    run_dirs = [out / "runs" / s.name for s in sequences]

    from tqdm import tqdm

    bar = tqdm(total=len(sequences), unit="seq", disable=not show_progress, desc=name)

    finished: dict[str, SequenceResult] = {}

    def done(r: SequenceResult) -> None:
        finished[r.name] = r
        bar.update(1)
        bar.set_postfix_str(f"{r.name}: {r.status}" + (f" {r.ate_kf_sim3 * 100:.2f} cm" if math.isfinite(r.ate_kf_sim3) else ""))
        if r.status == "failed":
            log.warning("panel: %s failed: %s", r.name, r.error)

    try:
        results = execute(sequences, run_dirs, force, done)
    except KeyboardInterrupt:  # keep the tables of what finished; the rest runs next time
        _write(out, name, [finished.get(s.name) or SequenceResult(s.name, s.dataset, "failed", error="interrupted")
                           for s in sequences])
        raise
    finally:
        bar.close()
    _write(out, name, results)
    return results


SUMMARY_KEYS = ("ate_kf_sim3", "ate_kf_se3", "ate_all_sim3", "ate_all_se3", "chamfer", "fps", "wall_s")


def dataset_summaries(results: list[SequenceResult]) -> dict[str, dict]:
    """Per dataset, over its completed sequences: mean and median of every number in `SUMMARY_KEYS` (NaN
    where none is finite), counts, and the AUC over all its sequences (failed ones count as never succeeding)."""
    out = {}
    for dataset in dict.fromkeys(r.dataset for r in results):
        rs = [r for r in results if r.dataset == dataset]
        completed = [r for r in rs if r.status == "ok"]
        summary = {"sequences": len(rs), "completed": len(completed),
                   "auc": auc([r.ate_kf_sim3 if r.status == "ok" else math.nan for r in rs]),
                   "auc_max": len(rs) * AUC_MAX_THRESHOLD}
        for key in SUMMARY_KEYS:
            vals = [getattr(r, key) for r in completed if math.isfinite(getattr(r, key))]
            summary[f"mean_{key}"] = statistics.mean(vals) if vals else math.nan
            summary[f"median_{key}"] = statistics.median(vals) if vals else math.nan
        out[dataset] = summary
    return out


def _write(out: Path, name: str, results: list[SequenceResult]) -> None:
    rows = [asdict(r) for r in results]
    columns = [k for k in rows[0] if k != "extra"]
    with atomic_path(out / "results.csv") as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    with atomic_path(out / "results.json") as tmp:
        Path(tmp).write_text(json.dumps({"panel": name, "datasets": dataset_summaries(results), "sequences": rows},
                                        indent=2, allow_nan=True) + "\n", encoding="utf-8")
    with atomic_path(out / "results.md") as tmp:
        Path(tmp).write_text(markdown(name, results), encoding="utf-8")


def _fmt(x: float, unit: float = 1.0, digits: int = 4) -> str:
    return f"{x * unit:.{digits}f}" if math.isfinite(x) else "X"


def markdown(name: str, results: list[SequenceResult]) -> str:
    """Paper-style tables, one per dataset (X: failed or incomplete, means over completed sequences)."""
    lines = [f"# Panel {name}", ""]
    for dataset, summary in dataset_summaries(results).items():
        rs = [r for r in results if r.dataset == dataset]
        lines += [f"## {dataset}", "", "| sequence | ATE KF Sim3 (m) | ATE KF SE3 (m) | ATE all Sim3 (m) | ATE all SE3 (m) "
                  "| Chamfer (cm) | keyframes | FPS | status |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rs:
            done = r.status == "ok"
            cells = [_fmt(r.ate_kf_sim3 if done else math.nan), _fmt(r.ate_kf_se3 if done else math.nan),
                     _fmt(r.ate_all_sim3 if done else math.nan), _fmt(r.ate_all_se3 if done else math.nan),
                     _fmt(r.chamfer, 100, 2) if math.isfinite(r.chamfer) or "chamfer_error" in r.extra else "—",
                     str(r.keyframes), _fmt(r.fps, 1, 1), r.status + (f": {r.error}" if r.error else "")]
            lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
        has_chamfer = any(math.isfinite(r.chamfer) for r in rs)
        for stat in ("mean", "median"):
            cells = [_fmt(summary[f"{stat}_{k}"]) for k in ("ate_kf_sim3", "ate_kf_se3", "ate_all_sim3", "ate_all_se3")]
            cells += [_fmt(summary[f"{stat}_chamfer"], 100, 2) if has_chamfer else "—", "",
                      _fmt(summary[f"{stat}_fps"], 1, 1), ""]
            label = f"**mean ({summary['completed']}/{summary['sequences']} completed)**" if stat == "mean" else "**median**"
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines += ["", f"AUC of success vs threshold up to {AUC_MAX_THRESHOLD} m (keyframe Sim3 ATE, max "
                      f"{summary['auc_max']:g}): {summary['auc']:.3f}", ""]
    return "\n".join(lines)
