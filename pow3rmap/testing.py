"""Shared test harness (as kornia.testing): device × dtype parametrisations and data locations.

Lives in the package so every test module, and downstream tests, import the same definitions. pytest is
imported only when a parametrisation (``CUDA``, ``DEVICES``, ``DTYPES``) is first used, so importing this
module (for the data locations) does not need the test extra.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

import torch

F64, F32 = torch.float64, torch.float32


def __getattr__(name: str):
    """``CUDA``, ``DEVICES`` and ``DTYPES``, built on first use (PEP 562) so pytest stays a test dependency."""
    if name not in ("CUDA", "DEVICES", "DTYPES"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import pytest

    cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available on this machine")
    values = {
        "CUDA": cuda,
        "DEVICES": [pytest.param("cpu", id="cpu"), pytest.param("cuda", id="cuda", marks=cuda)],
        "DTYPES": [pytest.param(F64, id="f64"), pytest.param(F32, id="f32")],
    }
    globals().update(values)  # later lookups find them without calling this again
    return values[name]

REPO = Path(__file__).resolve().parents[1]
BUNDLED_SAMPLE = Path(__file__).resolve().parent / "data" / "sample_icl_livingroom1"
# ../shared beside a checkout, as in CI; POW3RMAP_SHARED points elsewhere (e.g. a copy on a GPU machine).
SHARED = Path(os.environ.get("POW3RMAP_SHARED") or REPO.parent / "shared")
SHARED_DATA = SHARED / "data"
SHARED_FIXTURES = SHARED / "fixtures"


# Tensor methods that bring a device value to the host (a synchronisation on an accelerator), and the call
# forms of nonzero that need one (its size is data-dependent; ``torch.nonzero(x, as_tuple=False)`` too).
HOST_READS = ("item", "tolist", "cpu", "numpy", "__bool__", "__float__", "__int__", "__index__", "nonzero")


class HostReads:
    """Counts of host reads by method name (`count_host_reads`); ``total`` sums them, ``sites`` by call site."""

    def __init__(self) -> None:
        from collections import Counter

        self.by_method: Counter = Counter()
        self.sites: Counter = Counter()  # (method, "path:line function") of the nearest pow3rmap frame

    @property
    def total(self) -> int:
        return sum(self.by_method.values())

    def __repr__(self) -> str:
        return f"HostReads({self.total}: {dict(self.by_method)})"


@contextlib.contextmanager
def count_host_reads(accelerator_policy: bool = True):
    """Within the block, count the calls that read a tensor's value on the host (`HOST_READS`) made from
    pow3rmap's code (calls from torch or other libraries' internals are not ours to budget).

    With ``accelerator_policy`` the code runs as it would on a GPU although the tensors are on the CPU:
    `pow3rmap.device.host_reads_are_free` answers False, so the counts are those a CUDA run makes. A ``.cpu()``
    of a CPU tensor counts as on CUDA, where it is a transfer. Yields a `HostReads`.
    """
    import traceback
    from unittest import mock

    from . import device as device_module

    reads = HostReads()
    busy = threading.local()  # a read inside a counted read (torch's own) is not counted again
    package = str(Path(__file__).resolve().parent)

    def wrap(name, original):
        def counted(self, *args, **kwargs):
            if getattr(busy, "on", False):
                return original(self, *args, **kwargs)
            frames = traceback.extract_stack(limit=8)[:-1]
            ours = [f for f in frames if f.filename.startswith(package) and not f.filename.endswith("testing.py")]
            if ours:
                site = ours[-1]
                reads.by_method[name] += 1
                reads.sites[(name, f"{Path(site.filename).relative_to(package)}:{site.lineno} {site.name}")] += 1
            busy.on = True
            try:
                return original(self, *args, **kwargs)
            finally:
                busy.on = False
        return counted

    patches = [mock.patch.object(torch.Tensor, name, wrap(name, getattr(torch.Tensor, name))) for name in HOST_READS]
    patches.append(mock.patch.object(torch, "nonzero", wrap("nonzero", torch.nonzero)))
    if accelerator_policy:
        patches.append(mock.patch.object(device_module, "host_reads_are_free", lambda device: False))
    with contextlib.ExitStack() as stack:
        for patch in patches:
            stack.enter_context(patch)
        yield reads
