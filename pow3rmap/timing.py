"""Wall-clock stage timers for summaries and benchmarks (the pipeline's stages, the backend's parts)."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator


@dataclass
class StageTimer:
    """Accumulates wall-clock milliseconds per named stage."""

    totals_ms: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.totals_ms[stage] += (time.perf_counter() - t0) * 1e3
            self.counts[stage] += 1

    def means_ms(self) -> dict[str, float]:
        return {k: self.totals_ms[k] / self.counts[k] for k in self.totals_ms}
