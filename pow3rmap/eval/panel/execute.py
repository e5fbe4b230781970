"""Running panel sequences: one sequence as a ``pow3rmap run`` process, and the local pool of them.

`run_sequence` is the unit of work both executors call (the local pool here, the Ray cluster in `ray.py`),
so their rows are identical. Each run is its own process, started as ``python -m pow3rmap run``: the
panel never imports the SLAM pipeline, and a run that crashes or is killed takes only its own row with it.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

from ...errors import Pow3rmapError, Terminated
from .score import SequenceResult, evaluate_run
from .spec import PanelSequence

# What `run_panel` hands the sequences to: (sequences, their run folders, force, done) -> their rows, in
# order; `done` is called with each row as it finishes (progress, and the tables of a Ctrl-C).
Executor = Callable[[list[PanelSequence], list[Path], bool, Callable[[SequenceResult], None]], list[SequenceResult]]


class RunningRuns:
    """The `pow3rmap run` processes a pool has started and not yet reaped, so that a SIGTERM of the panel can be
    passed on to them: a terminal's Ctrl-C reaches a whole process group, a scheduler's SIGTERM only the panel."""

    def __init__(self) -> None:
        self._procs: set[subprocess.Popen] = set()
        self._lock = threading.Lock()

    def add(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.add(proc)

    def discard(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.discard(proc)

    def terminate(self, timeout: float = 300.0) -> None:
        """SIGTERM every run, then wait for each to write its outputs and exit (a run stops like on Ctrl-C)."""
        with self._lock:
            procs = list(self._procs)
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()


def run_sequence(seq: PanelSequence, run_dir: Path, force: bool = False, gpu: str | None = None,
                 runs: RunningRuns | None = None) -> SequenceResult:
    """Run `seq` into `run_dir` (unless a finished run is there) and evaluate it; never raises for the sequence.

    `gpu`: the CUDA device the run gets (its ``CUDA_VISIBLE_DEVICES``); None leaves the environment as it is
    (on Ray, the task's own GPU). `runs`: where the run's process is registered while it runs (the local pool's,
    which passes a SIGTERM on).

    The reference cloud of a ``gt-depth`` sequence is cached beside the run (``run_dir.parent.parent /
    references``), so a forced re-run does not rebuild it.
    """
    if not seq.path.is_dir():  # on a Ray worker: the data must be on a filesystem every node mounts
        return SequenceResult(seq.name, seq.dataset, "failed",
                              error=f"sequence folder {seq.path} is not visible on {platform.node()}")
    env = None if gpu is None else {**os.environ, "CUDA_VISIBLE_DEVICES": gpu}
    error = _run(seq, run_dir, force, env, runs)
    if error:
        result = SequenceResult(seq.name, seq.dataset, "failed", error=error)
    else:
        try:
            result = evaluate_run(seq, run_dir, run_dir.parent.parent / "references")
        except (Pow3rmapError, OSError, ValueError) as exc:  # recorded: one sequence never stops the panel
            result = SequenceResult(seq.name, seq.dataset, "failed", error=f"evaluation: {exc}")
    # Where it ran (a Ray task gets one GPU through CUDA_VISIBLE_DEVICES, which the run process inherits).
    result.extra.update(node=platform.node(), cuda_visible_devices=(env or os.environ).get("CUDA_VISIBLE_DEVICES"))
    return result


def _run(seq: PanelSequence, out: Path, force: bool, env: dict | None = None, runs: RunningRuns | None = None) -> str:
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
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) as proc:
        if runs is not None:
            runs.add(proc)
        try:
            _, stderr = proc.communicate()
        finally:
            if runs is not None:
                runs.discard(proc)
    if proc.returncode != 0:
        # The run's CLI ends a failure with one `pow3rmap: error: ...` line: that line is the row's error.
        lines = [line for line in stderr.strip().splitlines() if line.strip()]
        return lines[-1] if lines else f"exit code {proc.returncode}"
    return ""


def _finished(run_dir: Path) -> bool:
    """A run to reuse: it wrote its summary, was not interrupted and wrote every output (one that was, or whose
    disk was full, runs again: its folder holds the small files only)."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return not summary.get("interrupted", False) and not summary.get("output_errors")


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

    runs = RunningRuns()

    def one(seq, run_dir, force):
        if free is None:
            return run_sequence(seq, run_dir, force, runs=runs)
        gpu = free.get()
        try:
            return run_sequence(seq, run_dir, force, gpu, runs=runs)
        finally:
            free.put(gpu)

    def execute(sequences, run_dirs, force, done):
        results: list[SequenceResult | None] = [None] * len(sequences)
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            futures = {pool.submit(one, s, d, force): i for i, (s, d) in enumerate(zip(sequences, run_dirs))}
            try:
                for future in as_completed(futures):
                    results[futures[future]] = future.result()
                    done(results[futures[future]])
            except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (Terminated)
                for future in futures:
                    future.cancel()  # sequences not started stay for the next time
                if isinstance(exc, Terminated):  # Ctrl-C reached the runs already; a scheduler's SIGTERM did not
                    runs.terminate()
                raise
        return results

    return execute
