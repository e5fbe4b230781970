#!/usr/bin/env python3
"""Benchmark: the Pow3R network as the pipeline runs it (real ViT-L/ViT-B 512-linear configuration, random
weights) on 512×384 frames with depth + intrinsics priors, in several variants of ``model.*`` settings.

Each variant is a `Pow3rPredictor` built from a `ModelConfig`, so it is exactly what a run with those
settings gets (weights cast at load, heads fp32 with TF32 on CUDA, compiled encoder and decoders):

    fp32           precision fp32, weights float32                  the reference for ratios and errors
    bf16-autocast  precision bf16, weights float32                  the former CUDA default
    bf16           precision bf16, weights bfloat16                 the CUDA default (weights_dtype auto)
    fp16           precision fp16, weights float16
    compiled       bf16 with model.compile (encoder and decoders)   the fast setting
    fp32-compiled  fp32 with model.compile

Two passes are timed per variant:

* ``track``: what the pipeline does per frame, `Pow3rPredictor.predict_pair` of a new frame against a
  keyframe whose encoder tokens are cached: image normalisation and priors, one encoder pass, both
  decoders, both heads (the goal: <= 8 ms in bf16 on an H100);
* ``pair``: `Pow3R.forward` of two views (both encoded, as upstream's CPU timing in the fixture).

Variants run interleaved (one pass of each per round, after warm-up rounds, which also compile), so a
noisy neighbour slows all alike; medians and best times, the ratio to fp32 measured in the same process,
memory (the variant's weights; CUDA: the peak allocation of the pass above what was allocated before it;
CPU: the resident set's rise during the pass), the first pass's time (which compiles a compiled variant), the error against fp32 (max |Δ| / max |fp32| per output, worst
output), and a GEMM probe between passes that tells how loaded the machine was.

    python -m pow3rmap.tools.bench_network                          # CUDA if present, else CPU (2 threads)
    python -m pow3rmap.tools.bench_network --device cpu --variants fp32,bf16,compiled --size 192x256
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import threading
import time
from pathlib import Path

import torch

from pow3rmap.config import ModelConfig
from pow3rmap.device import is_cuda, resolve_device, synchronize
from pow3rmap.frames import Frame
from pow3rmap.models.pow3r import RELEASE_DEFINITION, Pow3R, make_priors
from pow3rmap.models.pow3r_predictor import Pow3rPredictor, network_dtypes
from pow3rmap.testing import SHARED_FIXTURES, synthetic_frames

UPSTREAM_TIMING = SHARED_FIXTURES / "pow3r_reference" / "timing_cpu_real_config.json"

VARIANTS = {
    "fp32": ModelConfig(name="pow3r", precision="fp32", weights_dtype="float32"),
    "bf16-autocast": ModelConfig(name="pow3r", precision="bf16", weights_dtype="float32"),
    "bf16": ModelConfig(name="pow3r", precision="bf16", weights_dtype="bfloat16"),
    "fp16": ModelConfig(name="pow3r", precision="fp16", weights_dtype="float16"),
    "compiled": ModelConfig(name="pow3r", precision="bf16", weights_dtype="bfloat16", compile=True),
    "fp32-compiled": ModelConfig(name="pow3r", precision="fp32", weights_dtype="float32", compile=True),
}
DEFINITIONS = {
    "release": RELEASE_DEFINITION,
    # The fixture's tiny models (4 + 4 blocks, widths 64 and 48): the variants' overheads without the GEMMs.
    "tiny": RELEASE_DEFINITION.replace("enc_embed_dim=1024, enc_depth=24, enc_num_heads=16",
                                       "enc_embed_dim=64, enc_depth=4, enc_num_heads=4")
                              .replace("dec_embed_dim=768, dec_depth=12, dec_num_heads=12",
                                       "dec_embed_dim=48, dec_depth=4, dec_num_heads=4"),
}
PASSES = ("track", "pair")


def make_frames(h: int, w: int, n: int = 2, seed: int = 0) -> list[Frame]:
    """`pow3rmap.testing.synthetic_frames` with a 640×480-like K (focal 0.82 of the width) and noisy images."""
    return synthetic_frames(n, h, w, seed, focal=0.82, noise=25.0)


class PeakRSS:
    """Samples the resident set size in a background thread (ru_maxrss cannot be reset per pass)."""

    def __init__(self, period_s: float = 0.005):
        self.period_s, self.start, self.peak, self._stop = period_s, 0, 0, threading.Event()
        self._page = resource.getpagesize()

    def rss(self) -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * self._page
        except OSError:
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss())
            time.sleep(self.period_s)

    def __enter__(self):
        self.start = self.peak = self.rss()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._stop.clear()
        self.peak = max(self.peak, self.rss())


def gemm_probe(device: torch.device) -> float:
    """GFLOP/s of a fixed fp32 (1536×1024)·(1024×4096) matmul: a load indicator, not a result."""
    a = torch.randn(1536, 1024, device=device)
    b = torch.randn(1024, 4096, device=device)
    synchronize(device)
    t = time.perf_counter()
    for _ in range(3):
        a @ b
    synchronize(device)
    return 3 * 2 * 1536 * 1024 * 4096 / (time.perf_counter() - t) / 1e9


def build_predictors(definition: str, names: list[str], device: torch.device) -> dict[str, Pow3rPredictor]:
    """One predictor per variant over one set of random weights (seed 0). Variants whose weights have the same
    dtype share their storage: each gets its own module (compiling changes an instance) assigned the same tensors."""
    torch.manual_seed(0)
    source = Pow3R.from_definition(definition, device="cpu")
    by_dtype: dict[torch.dtype, dict[str, torch.Tensor]] = {}
    predictors = {}
    for name in names:
        cfg = VARIANTS[name]
        with torch.device("meta"):
            model = Pow3R(source.config)
        weights_dtype = network_dtypes(cfg, device)[1]
        state = by_dtype.get(weights_dtype)
        if state is None:
            model.load_state_dict(source.state_dict(), assign=True)
            predictor = Pow3rPredictor(model, cfg, device)  # casts and moves a copy of its own
            by_dtype[weights_dtype] = predictor.model.state_dict()
        else:
            model.load_state_dict(state, assign=True)
            predictor = Pow3rPredictor(model, cfg, device)  # nothing to cast or move: shared tensors
        predictors[name] = predictor
    return predictors


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads (upstream's timing used 2)")
    ap.add_argument("--runs", type=int, default=5, help="timed rounds (one pass of every variant per round)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed rounds first (the first compiles)")
    ap.add_argument("--variants", default=None,
                    help=f"comma list of {', '.join(VARIANTS)}; default fp32,bf16-autocast,bf16,compiled on CUDA, "
                         "fp32,bf16-autocast,bf16 on the CPU (compiling the release network there takes many minutes)")
    ap.add_argument("--passes", default="track,pair", help="comma list of track (the per-frame pass) and pair")
    ap.add_argument("--definition", default="release",
                    help="release (ViT-L/ViT-B, 556 M parameters), tiny (the fixtures' 4 + 4 blocks) or a Pow3R(...) string")
    ap.add_argument("--size", default="384x512", help="image H×W, multiples of 16 (default 384x512)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)

    device = resolve_device(args.device)
    cuda = is_cuda(device)
    torch.set_num_threads(args.threads)
    names = (args.variants or ("fp32,bf16-autocast,bf16,compiled" if cuda else "fp32,bf16-autocast,bf16")).split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; valid: {', '.join(VARIANTS)}")
    if "fp32" not in names:
        names.insert(0, "fp32")  # the reference for ratios and errors
    passes = args.passes.split(",")
    if not set(passes) <= set(PASSES):
        ap.error(f"--passes takes {', '.join(PASSES)}")
    H, W = (int(v) for v in args.size.lower().split("x"))
    definition = DEFINITIONS.get(args.definition, args.definition)

    t0 = time.perf_counter()
    predictors = build_predictors(definition, names, device)
    build_s = time.perf_counter() - t0
    keyframe, frame = make_frames(H, W)
    setup_s = {}
    for name, p in predictors.items():
        t = time.perf_counter()
        p.keyframe_pointmap(keyframe)  # the keyframe's tokens are cached, as in a run (compiles the compiled)
        synchronize(device)
        setup_s[name] = time.perf_counter() - t
    views = []
    for f in (frame, keyframe):  # the predictor's own input: u8 -> [-1, 1], priors from the frame's depth and K
        img = (torch.from_numpy(f.rgb).to(device).permute(2, 0, 1)[None].float() / 255.0 - 0.5) / 0.5
        priors = make_priors(depth=f.depth, K=f.K, shape=f.shape, device=device)
        views.append({"img": img, "true_shape": torch.tensor([[H, W]])} | priors)
    serial = iter(range(1000, 10**9))  # fresh frame indices: every track pass encodes its frame

    def run(name: str, what: str):
        p = predictors[name]
        synchronize(device)
        t = time.perf_counter()
        if what == "track":
            out = p.predict_pair(dataclasses.replace(frame, index=next(serial)), keyframe)
        else:
            with torch.inference_mode(), torch.autocast(device.type, dtype=p.dtype or torch.float32,
                                                        enabled=p.dtype is not None):
                out = p.model(*views)
        synchronize(device)
        return time.perf_counter() - t, out

    keys = [(n, w) for n in names for w in passes]
    times = {k: [] for k in keys}
    warm = {k: [] for k in keys}
    mem = {k: 0 for k in keys}
    outputs, probes = {}, []
    for round_ in range(args.warmup + args.runs):
        for key in keys:
            timed = round_ >= args.warmup
            if timed:
                probes.append(gemm_probe(device))
            if cuda:
                torch.cuda.reset_peak_memory_stats(device)
                before = torch.cuda.memory_allocated(device)
                dt, out = run(*key)
                mem[key] = max(mem[key], torch.cuda.max_memory_allocated(device) - before)
            else:
                with PeakRSS() as rss:
                    dt, out = run(*key)
                mem[key] = max(mem[key], rss.peak - rss.start)
            (times if timed else warm)[key].append(dt)
            outputs[key] = out
            print(f"  round {round_}{'' if timed else ' (warm-up)'} {key[0]:14s} {key[1]:5s} {dt * 1e3:9.1f} ms",
                  flush=True)

    upstream_s = None
    if not cuda and args.definition == "release" and (H, W) == (384, 512) and UPSTREAM_TIMING.exists():
        up = json.loads(UPSTREAM_TIMING.read_text())
        if up.get("threads") == args.threads:
            upstream_s = up["times_s"]["K12_D12"][-1]  # steady-state pass with K + depth on both views

    def maps(out, what):
        if what == "track":
            return {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}
        return {f"{i}/{k}": v for i, pred in enumerate(out) for k, v in pred.items()}

    def rel_error(name, what):
        """Per output: (max |Δ| / max |ref|, median of |Δ| / |ref| over elements)."""
        ref, low = maps(outputs[("fp32", what)], what), maps(outputs[(name, what)], what)
        return {k: (float((low[k] - r).abs().max() / r.abs().max()),
                    float(((low[k] - r).abs() / r.abs().clamp_min(1e-12)).median())) for k, r in ref.items()}

    weights = {n: sum(t.numel() * t.element_size() for t in predictors[n].model.parameters()) for n in names}
    results = {
        "device": torch.cuda.get_device_name(device) if cuda else f"cpu x{args.threads} threads",
        "torch": torch.__version__,
        "definition": args.definition,
        "size": [H, W],
        "build_s": build_s,
        "gemm_probe_gflops_median": statistics.median(probes) if probes else None,
        "upstream_cpu_s": upstream_s,
        "variants": {},
    }
    print(f"\nPow3R {args.definition} at {H}x{W}, K + depth priors, B=1, {results['device']}, torch {torch.__version__};"
          f" models built in {build_s:.1f} s")
    if probes:
        print(f"GEMM probe between passes: median {statistics.median(probes):.0f} GFLOP/s "
              f"(min {min(probes):.0f}, max {max(probes):.0f})")
    mem_name = "pass peak alloc" if cuda else "pass RSS rise"
    print(f"{'variant':14s} {'pass':5s} {'median ms':>10s} {'best ms':>9s} {'vs fp32':>8s} {'first ms':>10s} "
          f"{'weights MiB':>11s} {mem_name + ' MiB':>20s} {'vs upstream':>11s}  "
          "error vs fp32: worst output max|Δ|/max|ref|, median |Δ|/|ref|")
    for name, what in keys:
        ts = times[(name, what)]
        med, best = statistics.median(ts) * 1e3, min(ts) * 1e3
        ref_med = statistics.median(times[("fp32", what)]) * 1e3
        err = rel_error(name, what) if name != "fp32" else {}
        # The first pass of a variant: for track the keyframe's single-view pass, which compiles a compiled variant.
        first = setup_s[name] * 1e3 if what == "track" else (warm[(name, what)] or [None])[0]
        first = first * 1e3 if what == "pair" and first is not None else first
        up = med / 1e3 / upstream_s if upstream_s and what == "pair" else None
        results["variants"].setdefault(name, {})[what] = {
            "median_ms": med, "best_ms": best, "times_ms": [t * 1e3 for t in ts], "ratio_vs_fp32": med / ref_med,
            "first_ms": first, "weights_bytes": weights[name], "pass_mem_bytes": mem[(name, what)],
            "ratio_vs_upstream": up, "rel_err": err,
        }
        worst = max(err, key=lambda k: err[k][0]) if err else None
        worst_s = f"{worst}: {err[worst][0]:.2e}, {err[worst][1]:.2e}" if worst else "-"
        first_s = f"{first:10.1f}" if first is not None else f"{'-':>10s}"
        up_s = f"{up:.2f}x" if up else "n/a"
        print(f"{name:14s} {what:5s} {med:10.1f} {best:9.1f} {med / ref_med:7.2f}x {first_s} "
              f"{weights[name] / 2**20:11.1f} {mem[(name, what)] / 2**20:20.1f} {up_s:>11s}  {worst_s}")
    if upstream_s:
        print(f"(upstream, same machine, {args.threads} threads, fp32: {upstream_s * 1e3:.0f} ms per pair)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
