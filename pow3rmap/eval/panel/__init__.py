"""``pow3rmap eval panel PANEL.yaml --out DIR``: run a list of sequences and tabulate them as the paper does.

Each sequence runs as its own ``pow3rmap run`` process, then is evaluated, in one unit of work
(`execute.run_sequence`) that both executors call: a local pool (``--jobs``) or a Ray cluster (``--ray
ADDRESS``, one GPU per run). A sequence that fails is recorded with its error and the panel goes on.
Finished runs are reused unless ``--force``. Outputs: ``results.csv``, ``results.json`` and ``results.md``
(per dataset: the rows, mean and median over completed sequences, and the ETH3D-style AUC of success vs
threshold up to 0.5 m).

Modules, each importing only those above it (no import circle)::

    spec.py     the panel file: its format, PanelSequence, load_panel (every problem in one PanelError)
    score.py    SequenceResult; a finished run's ATE, completion, Chamfer; per-dataset summaries and AUC
    execute.py  run_sequence (one `pow3rmap run` process, then score it); the local pool executor
    report.py   results.csv / results.json / results.md
    ray.py      the Ray cluster executor (optional extra `ray`; imported only for --ray)
    __init__    run_panel, which ties them together, and the names callers import from here

The library does not print: `run_panel` returns the rows (and raises `Pow3rmapError` for a bad panel or
output folder); the CLI reports them. Its progress bar is tqdm on stderr, off unless `show_progress`.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Iterable

from ...errors import Pow3rmapError
from ...outputs import check_output_dir
from .execute import Executor, local_pool, run_sequence
from .report import markdown, write_tables
from .score import (AUC_MAX_THRESHOLD, COMPLETION_EXTENT_RATIO, SUMMARY_KEYS, SequenceResult, auc,
                    dataset_summaries, evaluate_run)
from .spec import (ALIGNMENTS, DEFAULT_KEYS, GT_DEPTH_REFERENCE, SEQUENCE_KEYS, TOP_KEYS, PanelError, PanelSequence,
                   load_panel)

__all__ = [
    "ALIGNMENTS", "AUC_MAX_THRESHOLD", "COMPLETION_EXTENT_RATIO", "DEFAULT_KEYS", "GT_DEPTH_REFERENCE",
    "SEQUENCE_KEYS", "SUMMARY_KEYS", "TOP_KEYS", "Executor", "PanelError", "PanelSequence", "SequenceResult", "auc",
    "dataset_summaries", "evaluate_run", "load_panel", "local_pool", "markdown", "run_panel", "run_sequence",
    "write_tables",
]

log = logging.getLogger(__name__)


def run_panel(panel: str | Path, out: str | Path, jobs: int = 1, force: bool = False, *,
              ray_address: str | None = None, gpus: list[str] | None = None, root: str | Path | None = None,
              only: Iterable[str] | None = None, show_progress: bool = False,
              align: str | None = None) -> list[SequenceResult]:
    """Run and evaluate every sequence of a panel; write results.csv/json/md into ``out``.

    With `ray_address` the sequences go to that Ray cluster (one GPU each) instead of a local pool of
    `jobs` (sharing `gpus`, CUDA device ids, one per running sequence); the rows and tables are the same
    either way. `align` overrides every sequence's Chamfer alignment (the panel's ``align`` keys).
    """
    name, sequences = load_panel(panel, root=root, only=only, align_override=align)
    out = Path(out).resolve()
    check_output_dir(out, overwrite=True)  # a file, or not writable: one line, before anything runs
    if ray_address is not None:
        from .ray import ray_cluster  # here, not at the top: Ray is an optional extra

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
        write_tables(out, name, [finished.get(s.name) or SequenceResult(s.name, s.dataset, "failed", error="interrupted")
                                 for s in sequences])
        raise
    finally:
        bar.close()
    write_tables(out, name, results)
    return results
