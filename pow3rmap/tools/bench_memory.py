#!/usr/bin/env python3
"""Benchmark: what the map costs in memory per keyframe, and how many keyframes fit on an 8 GiB GPU.

Runs the pipeline on a sequence (``--model oracle`` by default: exact passes, the two-view estimator's own
state; ``sensor`` for the sensor front end), then accounts the bytes of every tensor the run still holds, by
owner and device: keyframe pointmaps, map-only keyframe pointmaps, backend edges (both directions'
correspondences), and keyframe source frames (host). Shared tensors are counted once. The release
network's weights are counted from its definition on the meta device, in the dtype a run on that device stores
them in (``model.weights_dtype``: bfloat16 on CUDA by default, heads float32; float32 on the CPU). On CUDA the peak allocation of the run (activations included) is
printed too; on a CPU activations are not measured.

From the per-keyframe averages (keyframe, its share of edges and of map-only keyframes) it prints the number
of keyframes that fit beside the weights in 8 GiB, and compares with a fixed 512-keyframe buffer of 8.7 MB
each (4.4 GB whether or not it is used; MASt3R-SLAM's design, docs/design.md §Known upstream bugs).

    python -m pow3rmap.tools.bench_memory ../shared/data/tum_fr1_rpy_first30 [--model oracle|sensor] [--stride 1]
"""

from __future__ import annotations

import argparse
import resource
import sys
from collections import defaultdict

import numpy as np
import torch

from pow3rmap.config import load_config
from pow3rmap.device import peak_memory_bytes, reset_peak_memory, resolve_device
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import Pipeline

from .bench_sensor import add_sequence_arguments, sequence_flags

GIB = 2**30
BUDGET = 8 * GIB
FIXED_BUFFER_KF, FIXED_BUFFER_BYTES_PER_KF = 512, 8.7e6


class Ledger:
    """Bytes per (owner, device), each tensor storage counted once."""

    def __init__(self) -> None:
        self.bytes: dict[tuple[str, str], int] = defaultdict(int)
        self._seen: set[tuple[str, int]] = set()

    def add(self, owner: str, obj) -> None:
        if isinstance(obj, torch.Tensor):
            key = (str(obj.device), obj.untyped_storage().data_ptr())
            if key not in self._seen:
                self._seen.add(key)
                self.bytes[(owner, obj.device.type)] += obj.untyped_storage().nbytes()
        elif isinstance(obj, np.ndarray):
            key = ("host-np", obj.__array_interface__["data"][0])
            if key not in self._seen:
                self._seen.add(key)
                self.bytes[(owner, "host")] += obj.nbytes

    def total(self, owner: str | None = None, device: str | None = None) -> int:
        return sum(b for (o, d), b in self.bytes.items() if (owner is None or o == owner) and (device is None or d == device))


def account(pipeline: Pipeline) -> Ledger:
    ledger = Ledger()
    for kf in pipeline.map.keyframes:
        for t in (kf.pointmap.X, kf.pointmap.C, kf.pointmap.rgb):
            ledger.add("keyframe pointmaps", t)
        if kf.frame is not None:
            ledger.add("keyframe frames", kf.frame.rgb)
            ledger.add("keyframe frames", kf.frame.depth)
    for mo in pipeline.map.map_only:
        for t in (mo.pointmap.X, mo.pointmap.C, mo.pointmap.rgb):
            ledger.add("map-only pointmaps", t)
    if pipeline.backend is not None:
        for edge in pipeline.backend.graph.edges:
            for d in (edge.forward, edge.backward):
                for t in (d.pix_j, d.pix_i, d.q):
                    ledger.add("edges", t)
    return ledger


def network_weight_bytes(cfg=None, device: torch.device | None = None) -> tuple[int, int, torch.dtype]:
    """Parameters, bytes and dtype of the release network's weights as a run with ``cfg`` (a ModelConfig; the
    defaults when None) stores them on ``device`` (the CPU when None)."""
    from pow3rmap.config import ModelConfig
    from pow3rmap.models.pow3r import Pow3R
    from pow3rmap.models.pow3r_config import RELEASE_DEFINITION
    from pow3rmap.models.pow3r_predictor import network_dtypes

    dtype = network_dtypes(cfg or ModelConfig(), device or torch.device("cpu"))[1]
    model = Pow3R.from_definition(RELEASE_DEFINITION, device="meta").cast_weights(dtype)
    n = sum(p.numel() for p in model.parameters())
    return n, sum(p.numel() * p.element_size() for p in model.parameters()), dtype


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_sequence_arguments(p)
    p.add_argument("--model", choices=("oracle", "sensor"), default="oracle")
    p.add_argument("--edges-per-kf", type=float, default=3.0, help="edges per keyframe for the worst case (3)")
    args = p.parse_args()

    cfg = load_config(overrides=[f"model.name={args.model}", *args.set], flags=sequence_flags(args))
    device = resolve_device(args.device)
    seq = open_sequence(args.seq, format=cfg.data.format, calib=cfg.data.calib, stride=cfg.data.stride,
                        max_frames=cfg.data.max_frames)
    reset_peak_memory(device)
    pipeline = Pipeline(cfg, device)
    for i in range(len(seq)):
        pipeline.step(seq[i])
    pipeline.finish()
    ledger = account(pipeline)

    kfs, mos = len(pipeline.map.keyframes), len(pipeline.map.map_only)
    edges = len(pipeline.backend.graph.edges) if pipeline.backend is not None else 0
    h, w = pipeline.map.keyframes[0].pointmap.C.shape
    print(f"{args.seq}: {len(seq)} frames at {w}x{h}, model {args.model}, device {device}: "
          f"{kfs} keyframes, {mos} map-only keyframes, {edges} edges")
    print(f"{'owner':<22} {'device':<7} {'MiB':>9} {'per keyframe MiB':>17}")
    for (owner, dev), b in sorted(ledger.bytes.items()):
        print(f"{owner:<22} {dev:<7} {b / 2**20:9.1f} {b / 2**20 / kfs:17.2f}")
    dev = device.type
    per_kf = ledger.total(device=dev) / kfs
    n_params, weights, weights_dtype = network_weight_bytes(cfg.model, device)
    print(f"on {dev}: {per_kf / 2**20:.2f} MiB per keyframe (its pointmap, {mos / kfs:.2f} map-only pointmaps, "
          f"{edges / kfs:.2f} edges; correspondences per edge direction: "
          f"{ledger.total('edges') / max(2 * edges, 1) / 10:.0f})")
    print(f"release network: {n_params / 1e6:.0f} M parameters, {weights / GIB:.2f} GiB of weights on {dev} "
          f"({str(weights_dtype).removeprefix('torch.')}, heads float32; model.weights_dtype)")
    fit = int((BUDGET - weights) // per_kf)
    print(f"keyframes that fit in 8 GiB beside the weights (activations aside): {fit}; "
          f"a fixed {FIXED_BUFFER_KF}-keyframe buffer takes {FIXED_BUFFER_KF * FIXED_BUFFER_BYTES_PER_KF / 1e9:.1f} GB "
          f"from the start; this map used {ledger.total(device=dev) / 1e9:.3f} GB for {kfs} keyframes "
          f"({ledger.total(device=dev) / (FIXED_BUFFER_KF * FIXED_BUFFER_BYTES_PER_KF):.3f}x)")
    # Worst case for a long sequence: every edge at full density (every pixel matched both ways, 10 B per
    # correspondence) and --edges-per-kf of them, plus the measured map-only ratio.
    pointmap = ledger.total("keyframe pointmaps", dev) / kfs
    worst = pointmap * (1 + mos / kfs) + args.edges_per_kf * 2 * h * w * 10
    print(f"worst case at {args.edges_per_kf:g} full-density edges per keyframe: {worst / 2**20:.2f} MiB per keyframe, "
          f"{int((BUDGET - weights) // worst)} keyframes in 8 GiB beside the weights")
    peak = peak_memory_bytes(device)
    if peak is not None:
        print(f"peak {dev} allocation of the run: {peak / GIB:.2f} GiB")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
