#!/usr/bin/env python3
"""Benchmark: one Pow3R forward (real ViT-L/ViT-B 512-linear configuration, random weights) on a
512×384 pair with depth + intrinsics priors on both views.

Modes: CPU ``fp32``, ``bf16`` (CPU autocast) and ``bf16w`` (weights stored in bf16, heads still fp32);
CUDA ``fp32``, ``fp16``, ``bf16`` (autocast). Modes run interleaved (one pass of each per round, after
a warm-up round), so a noisy neighbour slows all modes alike. Reports the median and best ms/pair,
peak memory (resident set on CPU, ``torch.cuda.max_memory_allocated`` on CUDA), the error of each
reduced-precision mode against fp32 (max |Δ| / max |fp32| per output, worst output), the ratio to
upstream's CPU time from the fixture, and a GEMM probe (GFLOP/s of a fixed fp32 matmul measured
between passes) that tells how loaded the machine was.

    python -m pow3rmap.tools.bench_network                    # CPU, 2 threads, fp32 + bf16 + bf16w
    python -m pow3rmap.tools.bench_network --device cuda --compile
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]  # the checkout (configs/, ../shared)

from pow3rmap.models.pow3r import RELEASE_DEFINITION, Pow3R, make_priors
from pow3rmap.testing import SHARED_FIXTURES

UPSTREAM_TIMING = SHARED_FIXTURES / "pow3r_reference" / "timing_cpu_real_config.json"
H, W = 384, 512


def make_views(device: torch.device, seed: int = 0):
    """Two views with smooth random images, depth with 20 % holes and a 640×480-like K scaled to 512."""
    rng = np.random.default_rng(seed)
    K = np.array([[420.0, 0, 255.6], [0, 420.0, 191.6], [0, 0, 1]], np.float32)
    yy, xx = np.mgrid[0:H, 0:W] / max(H, W)
    views = []
    for i in range(2):
        img = np.stack([np.sin(6 * xx + i + c) * np.cos(5 * yy - c) for c in range(3)]) * 0.8
        img += 0.2 * rng.standard_normal(img.shape)
        depth = (1.5 + 0.5 * np.sin(3 * xx + i) + yy).astype(np.float32)
        depth[rng.random((H, W)) < 0.2] = 0
        view = {"img": torch.from_numpy(img[None].clip(-1, 1).astype(np.float32)), "true_shape": torch.tensor([[H, W]])}
        view |= make_priors(depth=depth, K=K)
        views.append({k: v.to(device) for k, v in view.items()})
    return views


class PeakRSS:
    """Samples the resident set size in a background thread (ru_maxrss cannot be reset per mode)."""

    def __init__(self, period_s: float = 0.005):
        self.period_s, self.peak, self._stop = period_s, 0, threading.Event()
        self._page = resource.getpagesize()

    def _rss(self) -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * self._page
        except OSError:
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            time.sleep(self.period_s)

    def __enter__(self):
        self.peak = self._rss()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._stop.clear()


def gemm_probe(device: torch.device) -> float:
    """GFLOP/s of a fixed fp32 (1536×1024)·(1024×4096) matmul: a load indicator, not a result."""
    a = torch.randn(1536, 1024, device=device)
    b = torch.randn(1024, 4096, device=device)
    _sync(device)
    t = time.perf_counter()
    for _ in range(3):
        a @ b
    _sync(device)
    return 3 * 2 * 1536 * 1024 * 4096 / (time.perf_counter() - t) / 1e9


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads (upstream's timing used 2)")
    ap.add_argument("--runs", type=int, default=4, help="timed rounds (one pass of every mode per round)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    ap.add_argument("--modes", default=None, help="comma list; default fp32,bf16,bf16w (CPU) / fp32,fp16,bf16 (CUDA)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the model (CUDA mainly)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)

    if args.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    modes = (args.modes or ("fp32,fp16,bf16" if device.type == "cuda" else "fp32,bf16,bf16w")).split(",")
    if "fp32" not in modes:
        modes.insert(0, "fp32")  # the reference for the errors

    t0 = time.perf_counter()
    torch.manual_seed(0)
    model = Pow3R.from_definition(RELEASE_DEFINITION, device=device)
    build_s = time.perf_counter() - t0
    models = {"fp32": model}
    if "bf16w" in modes:
        with torch.device("meta"):
            low = Pow3R(model.config)
        low.load_state_dict({k: v.to(torch.bfloat16) for k, v in model.state_dict().items()}, assign=True)
        models["bf16w"] = low.eval()
    if args.compile:
        models = {k: torch.compile(m) for k, m in models.items()}
    views = make_views(device)
    baseline_rss = PeakRSS()._rss() if device.type == "cpu" else 0

    def run(mode):
        net = models.get(mode, models["fp32"])
        amp = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(mode)
        with torch.inference_mode(), torch.autocast(device.type, dtype=amp or torch.float32, enabled=amp is not None):
            _sync(device)
            t = time.perf_counter()
            out = net(*views)
            _sync(device)
        return time.perf_counter() - t, out

    times = {m: [] for m in modes}
    peaks = {m: 0 for m in modes}
    outputs, probes = {}, []
    for round_ in range(args.warmup + args.runs):
        for mode in modes:
            if round_ >= args.warmup:
                probes.append(gemm_probe(device))
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
                dt, out = run(mode)
                peaks[mode] = max(peaks[mode], torch.cuda.max_memory_allocated(device))
            else:
                with PeakRSS() as rss:
                    dt, out = run(mode)
                peaks[mode] = max(peaks[mode], rss.peak)
            if round_ >= args.warmup:
                times[mode].append(dt)
            outputs[mode] = out
            tag = " (warm-up)" if round_ < args.warmup else ""
            print(f"  round {round_}{tag} {mode:6s} {dt * 1e3:9.1f} ms", flush=True)

    upstream_s = None
    if device.type == "cpu" and UPSTREAM_TIMING.exists():
        up = json.loads(UPSTREAM_TIMING.read_text())
        if up.get("threads") == args.threads:
            upstream_s = up["times_s"]["K12_D12"][-1]  # steady-state pass with K + depth on both views

    def rel_error(mode):
        """Per output: (max |Δ| / max |ref|, median of |Δ| / |ref| over elements)."""
        errs = {}
        for ref, low in zip(outputs["fp32"], outputs[mode]):
            for key in ref:
                diff = (low[key] - ref[key]).abs()
                errs[key] = (
                    float(diff.max() / ref[key].abs().max()),
                    float((diff / ref[key].abs().clamp_min(1e-12)).median()),
                )
        return errs

    results = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu x{args.threads} threads",
        "torch": torch.__version__,
        "compile": args.compile,
        "build_s": build_s,
        "gemm_probe_gflops_median": statistics.median(probes) if probes else None,
        "upstream_cpu_s": upstream_s,
        "baseline_rss_bytes": baseline_rss,
        "modes": {},
    }
    print(f"\nPow3R 512x384, K + depth priors, B=1, {results['device']}, torch {torch.__version__}"
          f"{', compiled' if args.compile else ''}; model built in {build_s:.1f} s")  # fmt: skip
    print(f"GEMM probe between passes: median {results['gemm_probe_gflops_median']:.0f} GFLOP/s "
          f"(min {min(probes):.0f}, max {max(probes):.0f}); a quiet 2-core machine here gives ~320")  # fmt: skip
    mem_name = "peak CUDA alloc" if device.type == "cuda" else "peak RSS"
    if device.type == "cpu":
        print(f"resident before the passes (fp32 weights{' + bf16 copy' if 'bf16w' in models else ''}): "
              f"{baseline_rss / 1e9:.2f} GB")  # fmt: skip
    print(f"{'mode':6s} {'median ms':>10s} {'best ms':>9s} {mem_name + ' GB':>18s} {'vs upstream':>12s}  "
          "error vs fp32: worst output max|Δ|/max|ref|, median |Δ|/|ref|")  # fmt: skip
    for mode in modes:
        med, best = statistics.median(times[mode]) * 1e3, min(times[mode]) * 1e3
        err = rel_error(mode) if mode != "fp32" else {}
        ratio = med / 1e3 / upstream_s if upstream_s else None
        results["modes"][mode] = {
            "median_ms": med, "best_ms": best, "times_ms": [t * 1e3 for t in times[mode]],
            "peak_mem_bytes": peaks[mode], "ratio_vs_upstream_median": ratio,
            "ratio_vs_upstream_best": best / 1e3 / upstream_s if upstream_s else None, "rel_err": err,
        }  # fmt: skip
        key = max(err, key=lambda k: err[k][0]) if err else None
        worst = f"{key}: {err[key][0]:.2e}, {err[key][1]:.2e}" if err else "-"
        ratio_s = f"{ratio:.2f}x" if ratio else "n/a"
        print(f"{mode:6s} {med:10.1f} {best:9.1f} {peaks[mode] / 1e9:18.2f} {ratio_s:>12s}  {worst}")
    if upstream_s:
        print(f"(upstream, same machine, {args.threads} threads, fp32: {upstream_s * 1e3:.0f} ms per pair)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
