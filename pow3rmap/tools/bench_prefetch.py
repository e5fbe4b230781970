#!/usr/bin/env python3
"""Benchmark: a run with frames read ahead on a background thread against one reading on the tracking thread.

The same sequence runs through `pow3rmap.runner.run_sequence` with ``source.prefetch`` 0 (every frame read,
decoded, undistorted and resized on the tracking thread) and 4 (the default), alternating, ``--repeats`` times
each, in one process. Also measures the read alone (every frame decoded once, nothing tracked), which is the
most prefetching can save. Prints the median wall time of the frame loop, FPS, the saving against the read
time, and peak resident memory. The outputs of both settings are byte-identical (the order of frames does not
change), so only the time differs.

    python -m pow3rmap.tools.bench_prefetch ../shared/data/7scenes_redkitchen_first500
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from pow3rmap.config import load_config
from pow3rmap.io.datasets import open_sequence
from pow3rmap.runner import run_sequence


def read_seconds(seq: Path, flags: dict) -> float:
    """Seconds to read every frame once (decode, undistort, resize): the work prefetching moves off the loop."""
    sequence = open_sequence(seq, **{k.split(".", 1)[1]: v for k, v in flags.items() if v is not None})
    t0 = time.perf_counter()
    for read in sequence.reads():
        assert read.frame is not None, read.error
    return time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("seq", type=Path)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--max-frames", type=int)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--set", action="append", default=[], help="section.key=value for both runs")
    args = p.parse_args()
    flags = {"data.stride": args.stride, "data.max_frames": args.max_frames}
    rows: dict[int, list[dict]] = {0: [], 4: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for prefetch in (0, 4):
                cfg = load_config(None, [*args.set, f"source.prefetch={prefetch}", "tsdf.mesh_at_end=false"], flags)
                report = run_sequence(cfg, str(args.seq), str(Path(tmp) / f"p{prefetch}-{r}"), overwrite=True)
                s = report.summary
                rows[prefetch].append({"wall_s": s["wall_s"], "fps": s["fps"], "frames": s["frames"]})
    read_s = statistics.median(read_seconds(args.seq, flags) for _ in range(args.repeats))
    med = {k: statistics.median(r["wall_s"] for r in v) for k, v in rows.items()}
    frames = rows[0][0]["frames"]
    out = {
        "sequence": str(args.seq), "frames": frames, "repeats": args.repeats,
        "read_only_s": round(read_s, 2),
        "loop_s_prefetch_0": round(med[0], 2), "loop_s_prefetch_4": round(med[4], 2),
        "fps_prefetch_0": round(frames / med[0], 2), "fps_prefetch_4": round(frames / med[4], 2),
        "saved_s": round(med[0] - med[4], 2), "saved_share_of_read": round((med[0] - med[4]) / read_s, 2),
        "speedup": round(med[0] / med[4], 3),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
