#!/usr/bin/env python3
"""Benchmark: where a run's memory is, per map entry and by kind, and how it grows over a long session.

One sequence (default): runs the pipeline (``--model oracle``: exact passes; ``sensor``: the sensor front
end), then prints the bytes it still holds by kind and device (`memory_ledger`), per keyframe and per
map-only entry, against the budget the tests hold it to (`ENTRY_BUDGET`), and the process's peak RSS. The
release network's weights are counted from its definition on the meta device in the dtype a run on that
device stores them in; from the per-keyframe bytes it prints how many keyframes fit beside them in 8 GiB.

A long session (``--ping-pong N``): the sequence played forward, then backward, N times (`PingPong`: 10 round
trips of the 500-frame kitchen are 10,000 frames of the same place), read ahead as ``pow3rmap run`` reads. Per ``--every``
frames (1000): peak RSS so far, RSS now, keyframes, map entries, FPS over those frames, lost frames, and the
ATE of those frames against the repeated ground truth (final poses, one SE(3) alignment of all frames).
``--out DIR`` then writes the run's outputs there (map.npz, cloud, mesh; as ``pow3rmap run``) and prints
map.npz's size and the peak RSS with them; ``--png`` plots the table.

    python -m pow3rmap.tools.bench_memory ../shared/data/7scenes_redkitchen_first500 --model sensor
    python -m pow3rmap.tools.bench_memory ../shared/data/7scenes_redkitchen_first500 --model sensor \\
        --ping-pong 10 --out /tmp/pingpong --png docs/bench_memory_pingpong.png
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pow3rmap.config import load_config
from pow3rmap.device import peak_memory_bytes, reset_peak_memory, resolve_device
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import Pipeline

from .bench_sensor import add_sequence_arguments, sequence_flags
from .memory_ledger import KINDS, account, per_entry

GIB = 2**30
BUDGET = 8 * GIB
# What a map entry may hold, in bytes per pixel of its image, beside a fixed part (docs/map.md §What a map entry
# holds). Keyframe: its frame (colour 3 + depth 4) and 1 MiB for its SIFT and the backend's edges to it; a sensor
# keyframe's pointmap is rebuilt from that depth (`geometry.depth_pointmap.DepthPointmap`), a two-view keyframe's
# holds points 12 + confidence 4 more. Map-only entry: depth 2 + confidence 2 + colour 3.
ENTRY_BUDGET = {"keyframe": (7, 2**20), "two-view keyframe": (23, 2**20), "map-only": (7, 0)}


def keyframe_kind(pipeline: Pipeline) -> str:
    """The `ENTRY_BUDGET` kind of the pipeline's keyframes: a sensor keyframe keeps its depth, a two-view one its
    pointmap."""
    from ..geometry.depth_pointmap import DepthPointmap

    return "keyframe" if isinstance(pipeline.map.keyframes[0].pointmap, DepthPointmap) else "two-view keyframe"


def entry_budget(kind: str, pixels: int) -> int:
    """The bytes an entry of ``kind`` ("keyframe", "map-only") of ``pixels`` pixels may hold."""
    per_pixel, fixed = ENTRY_BUDGET[kind]
    return per_pixel * pixels + fixed


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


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


def held_at_the_end(pipeline: Pipeline):
    """The `Ledger` of the last frame's state: the backend's work joined, before `Pipeline.finish` drops the
    front end's caches."""
    if pipeline.backend is not None:
        pipeline.backend.join()
    ledger = account(pipeline)
    pipeline.finish()
    return ledger


def print_ledger(ledger, pipeline: Pipeline, device: torch.device, model_cfg) -> None:
    """The ledger by kind, the bytes per entry against `ENTRY_BUDGET`, and what fits in 8 GiB."""
    kfs, mos = len(pipeline.map.keyframes), len(pipeline.map.map_only)
    h, w = pipeline.map.keyframes[0].pointmap.C.shape
    print(f"{'kind':<20} {'device':<7} {'MiB':>9} {'per entry MiB':>14}")
    for kind in KINDS:
        for (k, dev), b in sorted(ledger.bytes.items()):
            if k == kind:
                n = mos if kind == "map-only images" else kfs
                print(f"{kind:<20} {dev:<7} {b / 2**20:9.1f} {b / 2**20 / max(n, 1):14.2f}")
    entry = per_entry(ledger, kfs, mos)
    for kind, n in (("keyframe", kfs), ("map-only", mos)):
        budget = entry_budget(keyframe_kind(pipeline) if kind == "keyframe" else kind, h * w)
        print(f"per {kind} entry: {entry[kind] / 2**20:.2f} MiB ({entry[kind] / (h * w):.1f} B/px), budget "
              f"{budget / 2**20:.2f} MiB; {n} entries")
    dev = "host" if device.type == "cpu" else str(device)
    on_device = ledger.total(device=dev) / kfs
    n_params, weights, weights_dtype = network_weight_bytes(model_cfg, device)
    print(f"release network: {n_params / 1e6:.0f} M parameters, {weights / GIB:.2f} GiB of weights on {device.type} "
          f"({str(weights_dtype).removeprefix('torch.')}, heads float32; model.weights_dtype)")
    print(f"map on {dev}: {on_device / 2**20:.2f} MiB per keyframe with its share of map-only entries and edges; "
          f"keyframes that fit in 8 GiB beside the weights (activations aside): {int((BUDGET - weights) // on_device)}")


def long_session(pipeline: Pipeline, frames, every: int) -> tuple[list[dict], object]:
    """Run ``frames`` (a `PingPong`) through ``pipeline``, read ahead on a thread: a row per ``every`` frames,
    and the ledger at the end (`held_at_the_end`)."""
    from pow3rmap.io.prefetch import Prefetcher

    rows: list[dict] = []
    t_block = time.perf_counter()
    with Prefetcher(frames.reads()) as reads:
        for read in reads:
            pipeline.process(read)
            done = read.position + 1
            if done % every == 0 or done == len(frames):
                now = time.perf_counter()
                rows.append({"frames": done, "peak_rss_mib": peak_rss_mib(), "rss_mib": rss_mib(),
                             "keyframes": len(pipeline.map), "entries": len(pipeline.map) + len(pipeline.map.map_only),
                             "fps": (done - (rows[-1]["frames"] if rows else 0)) / (now - t_block),
                             "lost": pipeline.stats.lost_frames})
                t_block = now
    return rows, held_at_the_end(pipeline)


def block_ate(pipeline: Pipeline, gt: np.ndarray, rows: list[dict]) -> float:
    """Adds each row's ``ate_cm`` (its frames with a ground-truth pose, final poses, one SE(3) alignment of all of
    them, as ``eval traj`` computes it; nan for a row without one); returns the all-frame ATE (cm, nan without
    ground truth)."""
    from pow3rmap.eval.trajectory import ape
    from pow3rmap.geometry.lie import rigid_matrices
    from pow3rmap.io.trajectory import Trajectory

    stamps = np.array([r.timestamp for r in pipeline.results])
    with_gt = np.flatnonzero(np.isfinite(gt[:len(stamps)].reshape(len(stamps), -1)).all(axis=1))
    if len(with_gt) < 3:
        for row in rows:
            row["ate_cm"] = float("nan")
        return float("nan")
    all_poses = pipeline.poses()
    poses = rigid_matrices([all_poses[i] for i in with_gt])
    result = ape(Trajectory.from_matrices(stamps[with_gt], gt[with_gt]),
                 Trajectory.from_matrices(stamps[with_gt], poses), align="se3")
    err = result.errors  # one per frame of with_gt, in its order (the stamps are the same and increase)
    start = 0
    for row in rows:
        block = err[(with_gt >= start) & (with_gt < row["frames"])]
        row["ate_cm"] = 100 * float(np.sqrt(np.mean(block ** 2))) if block.size else float("nan")
        start = row["frames"]
    return 100 * result.rmse


def plot(path: str, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["frames"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    axes[0].plot(x, [r["peak_rss_mib"] / 1024 for r in rows], "o-", label="peak RSS")
    axes[0].plot(x, [r["rss_mib"] / 1024 for r in rows], "s--", label="RSS")
    axes[0].set_ylabel("GiB")
    axes[1].plot(x, [r["keyframes"] for r in rows], "o-", label="keyframes")
    axes[1].plot(x, [r["entries"] for r in rows], "s--", label="map entries")
    axes[2].plot(x, [r["fps"] for r in rows], "o-", label="FPS")
    axes[2].plot(x, [r["ate_cm"] for r in rows], "s--", label="ATE (cm)")
    for ax in axes:
        ax.set_xlabel("frames")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_sequence_arguments(p)
    p.add_argument("--model", choices=("oracle", "sensor"), default="oracle")
    p.add_argument("--ping-pong", type=int, metavar="N", help="play the sequence forward, then backward, N times")
    p.add_argument("--every", type=int, default=1000, help="frames per row of the long-session table (1000)")
    p.add_argument("--out", help="long session: write the run's outputs into this folder")
    p.add_argument("--png", help="long session: plot the table into this PNG")
    args = p.parse_args()

    cfg = load_config(overrides=[f"model.name={args.model}", *args.set], flags=sequence_flags(args))
    device = resolve_device(args.device)
    seq = open_sequence(args.seq, format=cfg.data.format, calib=cfg.data.calib, stride=cfg.data.stride,
                        max_frames=cfg.data.max_frames)
    reset_peak_memory(device)
    pipeline = Pipeline(cfg, device)
    h, w = seq.out_shape
    if args.ping_pong:
        from pow3rmap.io.datasets.pingpong import PingPong

        frames = PingPong(seq, args.ping_pong)
        rows, ledger = long_session(pipeline, frames, args.every)
        gt = frames.gt_poses
        ate = block_ate(pipeline, gt, rows) if gt is not None else float("nan")
        print(f"{args.seq}: {len(frames)} frames ({frames.passes} passes of {len(seq)}) at {w}x{h}, model "
              f"{args.model}, device {device}")
        print("| frames | peak RSS (GiB) | RSS (GiB) | keyframes | map entries | FPS | ATE (cm) | lost |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['frames']} | {r['peak_rss_mib'] / 1024:.2f} | {r['rss_mib'] / 1024:.2f} | {r['keyframes']} | "
                  f"{r['entries']} | {r['fps']:.1f} | {r.get('ate_cm', float('nan')):.2f} | {r['lost']} |")
        backend = pipeline.backend.summary() if pipeline.backend is not None else {}
        revisit_edges = backend.get("revisit_edges", 0)
        first_pass = next((r for r in rows if r["frames"] >= len(seq)), rows[-1])
        print(f"all-frame ATE {ate:.2f} cm; keyframes after the first pass {first_pass['keyframes']}, at the end "
              f"{rows[-1]['keyframes']} ({rows[-1]['keyframes'] / first_pass['keyframes']:.2f}x); FPS of the last "
              f"block / the first {rows[-1]['fps'] / rows[0]['fps']:.2f}; revisits {pipeline.stats.revisits} "
              f"({revisit_edges} revisit edges), redundant map-only candidates {pipeline.stats.map_only_redundant}; lost "
              f"{pipeline.stats.lost_frames}")
        if args.png:
            plot(args.png, rows, f"{Path(args.seq).name}: forward, then backward, {args.ping_pong} times")
            print(f"plot: {args.png}")
    else:
        for i in range(len(seq)):
            pipeline.step(seq[i])
        ledger = held_at_the_end(pipeline)
        kfs, mos = len(pipeline.map.keyframes), len(pipeline.map.map_only)
        edges = len(pipeline.backend.graph.edges) if pipeline.backend is not None else 0
        print(f"{args.seq}: {len(seq)} frames at {w}x{h}, model {args.model}, device {device}: {kfs} keyframes, "
              f"{mos} map-only entries, {edges} edges; peak RSS {peak_rss_mib():.0f} MiB after the loop")
    print_ledger(ledger, pipeline, device, cfg.model)
    if args.out:
        from pow3rmap.runner import write_outputs

        t0 = time.perf_counter()
        write_outputs(Path(args.out), cfg, pipeline, {})
        size = (Path(args.out) / "map.npz").stat().st_size
        print(f"outputs in {args.out}: {time.perf_counter() - t0:.1f} s, map.npz {size / 1e6:.0f} MB")
    peak = peak_memory_bytes(device)
    if peak is not None:
        print(f"peak {device.type} allocation of the run: {peak / GIB:.2f} GiB")
    print(f"peak RSS {peak_rss_mib():.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
