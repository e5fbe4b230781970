"""The panel's tables: ``results.csv`` (one row per sequence), ``results.json`` (rows, their ``extra`` and the
per-dataset summaries) and ``results.md`` (paper-style tables, one per dataset).

Each file is written atomically (`io.atomic`): a reader, or a panel stopped while writing, sees a file's previous
version or its whole new one, never half of it.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict
from pathlib import Path

from ...io.atomic import atomic_path
from ...outputs import disk_errors
from .score import AUC_MAX_THRESHOLD, SequenceResult, dataset_summaries


def write_tables(out: Path, name: str, results: list[SequenceResult]) -> None:
    """Write results.csv, results.json and results.md for the panel `name` into `out`.

    Raises:
        OutputError: a table could not be written (a full disk), naming it and the space left; the tables
            written before it, and every run's folder, stay.
    """
    for table in ("results.csv", "results.json", "results.md"):
        with disk_errors(out / table):
            _write_table(out, table, name, results)


def _write_table(out: Path, table: str, name: str, results: list[SequenceResult]) -> None:
    rows = [asdict(r) for r in results]
    if table == "results.csv":
        columns = [k for k in rows[0] if k != "extra"]
        with atomic_path(out / table) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    elif table == "results.json":
        with atomic_path(out / table) as tmp:
            Path(tmp).write_text(json.dumps({"panel": name, "datasets": dataset_summaries(results), "sequences": rows},
                                            indent=2, allow_nan=True) + "\n", encoding="utf-8")
    else:
        with atomic_path(out / table) as tmp:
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
