"""Device resolution: the one module that names CUDA.

torch is imported inside the functions that need it, so the configuration and the CLI, which take their
device names from here, start without it.

Everything else receives a `torch.device` and allocates on it, so the same code runs on CPU and GPU.
"""

from __future__ import annotations

import ctypes
import os
import threading
from contextlib import contextmanager
from typing import Literal, get_args

from .errors import DeviceError


#: The device names a user may give (``--device``, ``runtime.device``); ``cuda:N`` is accepted as well.
DeviceName = Literal["auto", "cpu", "cuda"]
DEVICE_NAMES: tuple[str, ...] = get_args(DeviceName)
#: The accelerator's device name, for code that parametrises over devices (`pow3rmap.testing.DEVICES`).
ACCELERATOR = "cuda"


def resolve_device(name: str = "auto") -> torch.device:
    """Map a configured device name to a `torch.device`.

    Args:
        name: ``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``.

    Raises:
        DeviceError: CUDA asked for but not available, or an unknown name.
    """
    import torch

    if name == "auto":
        return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise DeviceError(f"--device {name}: CUDA is not available on this machine (use --device cpu or auto)")
        return torch.device(name)
    raise DeviceError(f"unknown device {name!r}; valid: auto, cpu, cuda")


def is_cuda(device: torch.device) -> bool:
    """True for a CUDA device (lets other modules branch without naming the backend)."""
    return device.type == "cuda"


def host_reads_are_free(device: torch.device) -> bool:
    """True where reading a tensor's value on the host costs no synchronisation (the CPU): code may then test
    convergence every iteration or return early. Elsewhere it keeps to its budget of reads (docs/performance.md,
    "Host reads"); `pow3rmap.testing.count_host_reads` checks that budget on the CPU by patching this to False."""
    return device.type == "cpu"


def reset_peak_memory(device: torch.device) -> None:
    """Start counting the peak of the device's allocations afresh (`peak_memory_bytes`); nothing on the CPU."""
    import torch

    if is_cuda(device):
        torch.cuda.reset_peak_memory_stats(device)


def release_free_host_memory() -> None:
    """Hand the host heap's free pages back to the system (glibc's ``malloc_trim``; nothing elsewhere).

    A run frees the per-frame buffers it allocated (pyramids, images) into the allocator, which keeps them
    (on a long run, a large part of the loop's resident set). The map products then allocate large arrays of
    their own; trimmed first, the process's peak is that much lower (docs/performance.md §Figures behind the
    code)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: nothing to trim
        return
    libc.malloc_trim(0)


def peak_memory_bytes(device: torch.device) -> int | None:
    """The device's peak allocation since `reset_peak_memory`, in bytes; None on the CPU (no allocator count)."""
    import torch

    return int(torch.cuda.max_memory_allocated(device)) if is_cuda(device) else None


def synchronize(device: torch.device) -> None:
    """Wait until the work queued on ``device`` has run (CUDA kernels are asynchronous); on the CPU every op has
    finished when it returns, so there is nothing to wait for. `StageTimer` calls it under ``runtime.profile``."""
    import torch

    if is_cuda(device):
        torch.cuda.synchronize(device)


_tf32_lock = threading.Lock()
_tf32_holders = 0
_tf32_before = False


@contextmanager
def tf32_matmuls(device: torch.device):
    """Within the block, float32 matmuls on a CUDA ``device`` may run on TF32 tensor cores (inputs rounded to
    a 10-bit mantissa, float32 accumulation); on the CPU it changes nothing.

    Used around the network's fp32 heads only. The switch (``torch.backends.cuda.matmul.allow_tf32``) is
    process-wide, so it is scoped instead of set when the device is chosen: the tracker's and the backend's
    float32 Gram products on the device must keep their full mantissa. Nested and concurrent holders are
    counted under a lock, and the last one out restores the setting found by the first. While a holder is
    inside, a float32 matmul launched by another thread (a `backend.mode: thread` solve) also may use TF32.
    cuDNN convolutions are left alone: PyTorch already allows TF32 there by default.
    """
    global _tf32_holders, _tf32_before
    import torch

    if not is_cuda(device):
        yield
        return
    with _tf32_lock:
        if _tf32_holders == 0:
            _tf32_before = torch.backends.cuda.matmul.allow_tf32
            torch.backends.cuda.matmul.allow_tf32 = True
        _tf32_holders += 1
    try:
        yield
    finally:
        with _tf32_lock:
            _tf32_holders -= 1
            if _tf32_holders == 0:
                torch.backends.cuda.matmul.allow_tf32 = _tf32_before


def open3d_device(device: torch.device):
    """The Open3D `o3d.core.Device` matching a torch device (Open3D imported lazily: it is heavy)."""
    import open3d as o3d

    if device.type == "cuda":
        return o3d.core.Device(f"CUDA:{device.index or 0}")
    return o3d.core.Device("CPU:0")


@contextmanager
def deterministic_open3d(enabled: bool):
    """Within the block, Open3D runs its CPU kernels on one thread when ``enabled``: its threaded ICP and
    reductions sum in a varying order (two runs differ by ~1e-7 m), one thread sums in one order, so CPU runs
    are byte-identical. The previous thread count is restored afterwards."""
    if not enabled:
        yield
        return
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


@contextmanager
def open3d_threads(threads: int | None):
    """Within the block, Open3D's CPU kernels may use ``threads`` threads (None: one per core), whatever an
    enclosing `deterministic_open3d` set; for work whose result does not depend on the thread count."""
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(int(threads) if threads else (os.cpu_count() or 1))
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)
