"""Run a panel's sequences on a Ray cluster (``eval panel --ray ADDRESS``; optional extra ``ray``).

Each sequence is one Ray task that holds one GPU (Ray sets ``CUDA_VISIBLE_DEVICES`` for the task, and the
``pow3rmap run`` process it starts inherits it) and calls the same `execute.run_sequence` as the local pool, so
the rows it returns and the tables written from them are the same. Requirements on the cluster, checked
where they can be:

- pow3rmap (this version) and its dependencies are installed on every node;
- the panel's sequences and ``--out`` are on a filesystem every node mounts at the same path (a task that
  cannot see its sequence fails with the node's name; runs and references are written under ``--out``);
- the cluster has at least one GPU (checked on connecting: a task asking for one would otherwise wait for ever).

The driver's ``POW3RMAP_*`` variables (the checkpoint) are passed to every task; files they name must be
visible on the nodes too.

Nothing imports this module at load time: `run_panel` imports it only for ``--ray``, so Ray stays an
optional extra. (``import ray`` below is Ray itself: imports are absolute, this module is
``pow3rmap.eval.panel.ray``.)
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from ...errors import Pow3rmapError
from .execute import Executor, run_sequence
from .score import SequenceResult
from .spec import PanelSequence

log = logging.getLogger(__name__)

GPUS_PER_RUN = 1


def ray_cluster(address: str) -> Executor:
    """Connect to the cluster at `address` (as ``ray.init(address=...)``: host:port, ``auto``, ``ray://...``)."""
    try:
        import ray
    except ImportError:
        raise Pow3rmapError("--ray needs Ray: pip install 'pow3rmap[ray]'") from None
    owned = not ray.is_initialized()  # a caller's own session is left open
    try:
        if owned:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        gpus = ray.cluster_resources().get("GPU", 0)
    except (ConnectionError, RuntimeError, TimeoutError, ValueError) as exc:
        raise Pow3rmapError(f"cannot connect to the Ray cluster at {address}: {str(exc).splitlines()[0]}") from None
    if gpus < GPUS_PER_RUN:
        if owned:
            ray.shutdown()
        raise Pow3rmapError(f"the Ray cluster at {address} has no GPU; --ray runs each sequence on one GPU "
                            "(use the local pool, --jobs, on CPU machines)")
    log.info("panel: Ray cluster at %s with %g GPUs", address, gpus)
    # Workers have the environment of `ray start` on their node, not this shell's: pass on pow3rmap's own
    # variables (POW3RMAP_CHECKPOINT above all) so a task runs as the same command would here.
    env = {k: v for k, v in os.environ.items() if k.startswith("POW3RMAP_")}
    task = ray.remote(num_gpus=GPUS_PER_RUN, max_retries=0, runtime_env={"env_vars": env} if env else None)(run_sequence)

    def execute(sequences: list[PanelSequence], run_dirs: list[Path], force: bool, done) -> list[SequenceResult]:
        refs = [task.remote(s, d, force) for s, d in zip(sequences, run_dirs)]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[SequenceResult | None] = [None] * len(refs)
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                i = index[ready[0]]
                try:
                    results[i] = ray.get(ready[0])
                except ray.exceptions.RayError as exc:  # a worker or node died: that sequence failed
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    results[i] = SequenceResult(sequences[i].name, sequences[i].dataset, "failed", error=f"ray: {first}")
                done(results[i])
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        finally:
            if owned:
                ray.shutdown()
        return results

    return execute
