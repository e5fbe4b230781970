"""Wall-clock stage timers for summaries and benchmarks (the pipeline's stages, the backend's parts)."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Iterator


@dataclass
class StageTimer:
    """Accumulates wall-clock milliseconds per named stage.

    ``sync``, when given, is called at both boundaries of every stage (`pow3rmap.device.synchronize` bound to
    the run's device, under ``runtime.profile``): CUDA kernels run asynchronously, so without it a stage's GPU
    work is counted in whichever later stage first waits for its results. Without ``sync`` nothing waits, and
    stage times mean their stage only on the CPU.
    """

    totals_ms: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    sync: Callable[[], None] | None = None

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        if self.sync is not None:
            self.sync()  # the work queued before the stage is not the stage's
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.sync is not None:
                self.sync()
            self.totals_ms[stage] += (time.perf_counter() - t0) * 1e3
            self.counts[stage] += 1

    def means_ms(self) -> dict[str, float]:
        return {k: self.totals_ms[k] / self.counts[k] for k in self.totals_ms}
