"""The per-frame path's budget of host reads (issue: "no stalls in the per-frame path").

Each read of a device value on the host (``.item()``, ``.tolist()``, ``.cpu()``, ``.numpy()``, ``bool()``,
``float()``, ``int()``, ``nonzero``) makes a GPU run wait for its queue to drain. Steady-state tracking is
run here with those calls counted (`pow3rmap.testing.count_host_reads`) under the accelerator's policy
(`pow3rmap.device.host_reads_are_free` answers False, as on CUDA, so the CPU run takes the CUDA code paths):

- a tracked frame reads at most twice: the solve's convergence test once and its result once;
- a frame that starts a keyframe reads more (the keyframe's bookkeeping and the backend's solve), within the
  budget below, which is what it reads today: it catches a read added to the per-keyframe path.

On CUDA, the same run counts the synchronisations torch itself reports (``torch.cuda.set_sync_debug_mode``
"warn": one warning per synchronising call), which also catches implicit syncs no Python method shows.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from pow3rmap.testing import CUDA, SHARED_DATA, SHARED_FIXTURES, count_host_reads

TUM = SHARED_DATA / "tum_fr1_rpy_first30"
TINY = SHARED_FIXTURES / "pow3r_reference" / "tiny_inject0_cls.pth"
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason=f"shared data {TUM} is not there")

READS_PER_TRACKED_FRAME = 2  # the budget: the convergence test and the result
# A frame that starts a keyframe with the backend's solve on the device (`backend.solve_on: device`, CUDA's
# default): 12 measured on these frames (the solve's convergence and summary, the edges' counts, the keyframe's
# relative pose); 16 leaves room for a second edge to the new keyframe, and catches a read per pixel or per edge.
READS_PER_KEYFRAME = 16
WARMUP = 3  # frames before the steady state: the first keyframe, the first tracked frames


def _pipeline(model: str, device: str):
    from pow3rmap.config import load_config
    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.pipeline import Pipeline

    overrides = [f"model.name={model}", f"runtime.device={device}", "backend.solve_on=device"]
    if model == "pow3r":
        overrides.append(f"model.checkpoint={TINY}")
    frames = [read.frame for read in open_sequence(TUM, max_frames=12).reads()]
    return Pipeline(load_config(None, overrides), torch.device(device)), frames


def _steady_state_reads(model: str, device: str = "cpu") -> tuple[list[int], list[int], list]:
    """Reads of each tracked frame and of each keyframe-starting frame after the warm-up."""
    pipeline, frames = _pipeline(model, device)
    for frame in frames[:WARMUP]:
        pipeline.step(frame)
    tracked, keyframes, details = [], [], []
    for frame in frames[WARMUP:]:
        with count_host_reads() as reads:
            result = pipeline.step(frame)
        (keyframes if result.keyframe else tracked).append(reads.total())
        details.append((result.status, result.keyframe, reads))
    return tracked, keyframes, details


@needs_tum
def test_a_tracked_oracle_frame_reads_the_host_at_most_twice():
    tracked, keyframes, details = _steady_state_reads("oracle")
    assert len(tracked) >= 5, f"too few tracked frames to measure: {details}"
    over = [dict(reads) for _, keyframe, reads in details if not keyframe and reads.total() > READS_PER_TRACKED_FRAME]
    assert max(tracked) <= READS_PER_TRACKED_FRAME, f"per tracked frame {tracked}; over budget: {over}"
    assert keyframes, f"no keyframe among the measured frames: {details}"
    assert max(keyframes) <= READS_PER_KEYFRAME, [dict(r) for _, keyframe, r in details if keyframe]


@needs_tum
@pytest.mark.skipif(not TINY.is_file(), reason="../shared/fixtures/pow3r_reference is not present")
def test_the_network_tracking_path_reads_the_host_at_most_twice():
    # The tiny checkpoint's random weights lose every frame, which the pipeline then tries to relocalise; the
    # per-frame path itself (the pass against the keyframe, its scale, the solve) is counted here directly.
    pipeline, frames = _pipeline("pow3r", "cpu")
    pipeline.step(frames[0])  # the first keyframe
    keyframe, frontend = pipeline.map.latest, pipeline.frontend
    counts = []
    for frame in frames[1:4]:
        with count_host_reads() as reads:
            prediction = frontend.scale(frontend.predict(frame, keyframe), frame)
            frontend.track(prediction, keyframe, np.eye(4), np.eye(4))
        counts.append(reads)
    assert max(r.total() for r in counts) <= READS_PER_TRACKED_FRAME, [dict(r) for r in counts]


@CUDA
@needs_tum
def test_on_cuda_torch_reports_at_most_two_syncs_per_tracked_frame():
    # torch's own count: with the sync debug mode at "warn", each synchronising call (a read, an implicit
    # sync inside an op, a blocking copy) warns once. "error" would refuse the two reads the budget allows.
    pipeline, frames = _pipeline("oracle", "cuda")
    for frame in frames[:WARMUP]:
        pipeline.step(frame)
    per_frame = []
    for frame in frames[WARMUP:]:
        torch.cuda.synchronize()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
            try:
                result = pipeline.step(frame)
            finally:
                torch.cuda.set_sync_debug_mode("default")
        syncs = [str(w.message) for w in caught if "synchroniz" in str(w.message).lower()]
        if not result.keyframe:
            per_frame.append(len(syncs))
    print("CUDA synchronisations per tracked frame:", per_frame)
    assert per_frame and max(per_frame) <= READS_PER_TRACKED_FRAME, per_frame
