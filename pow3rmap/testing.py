"""Shared test harness (as kornia.testing): device × dtype parametrisations and data locations.

Lives in the package so every test module, and downstream tests, import the same definitions. pytest is
imported only when a parametrisation (``CUDA``, ``DEVICES``, ``DTYPES``) is first used, so importing this
module (for the data locations) does not need the test extra.
"""

from __future__ import annotations

import os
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
