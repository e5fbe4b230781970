#!/usr/bin/env python3
"""Benchmark: a run on a machine busy with other work, with OpenMP's default spin-wait and with pow3rmap's.

`import pow3rmap` sets ``GOMP_SPINCOUNT=10000`` (pow3rmap/__init__.py) where the user set no OpenMP wait
policy; libgomp's own default is 300,000. The runtime reads it once, when torch loads it, so the two settings
cannot share a process: each run is ``pow3rmap run`` in a subprocess, with ``--hogs`` busy Python processes
beside it (or none: the idle baseline), settings alternating, ``--repeats`` times each. Prints the median
frame-loop FPS of each cell, the busy/idle ratio of each setting and pow3rmap's against libgomp's.

    python -m pow3rmap.tools.bench_busy ../shared/data/tum_fr1_rpy_first30 --model oracle --max-frames 10
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

SETTINGS = {"libgomp default (300000)": "300000", "pow3rmap default (10000)": None}


@contextlib.contextmanager
def busy(processes: int):
    """``processes`` Python processes that spin on a core each until the block ends."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def run_fps(args: argparse.Namespace, spin: str | None, out: Path) -> float:
    """Frame-loop FPS of one `pow3rmap run` with ``GOMP_SPINCOUNT=spin`` (None: what pow3rmap sets)."""
    env = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    if spin is not None:
        env["GOMP_SPINCOUNT"] = spin
    command = [sys.executable, "-m", "pow3rmap", "-q", "run", str(args.seq), "--model", args.model, "--no-mesh",
               "--out", str(out), "--overwrite", *(["--max-frames", str(args.max_frames)] if args.max_frames else [])]
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL)
    return float(json.loads((out / "summary.json").read_text())["fps"])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("seq", type=Path)
    p.add_argument("--model", default="oracle", choices=["sensor", "oracle"])
    p.add_argument("--max-frames", type=int, default=10)
    p.add_argument("--hogs", type=int, default=os.cpu_count() or 2, help="busy processes (default: one a core)")
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    fps: dict[tuple[str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for load, hogs in (("idle", 0), ("busy", args.hogs)):
            with busy(hogs):
                for _ in range(args.repeats):
                    for name, spin in SETTINGS.items():
                        fps.setdefault((load, name), []).append(run_fps(args, spin, Path(tmp) / "run"))
    median = {key: statistics.median(values) for key, values in fps.items()}
    print(f"{args.seq}, --model {args.model}, {args.max_frames} frames, {os.cpu_count()} cores, busy = {args.hogs} "
          f"spinning processes; median of {args.repeats} (frame-loop FPS)\n")
    print("| OpenMP spin-wait | idle | busy | busy / idle |\n|---|---|---|---|")
    for name in SETTINGS:
        idle, loaded = median[("idle", name)], median[("busy", name)]
        print(f"| {name} | {idle:.2f} | {loaded:.2f} | {loaded / idle:.2f} |")
    libgomp, ours = SETTINGS
    ratios = {load: median[(load, ours)] / median[(load, libgomp)] for load in ("idle", "busy")}
    print(f"\npow3rmap's / libgomp's: idle {ratios['idle']:.2f}x, busy {ratios['busy']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
