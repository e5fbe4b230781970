"""Shared test harness (as kornia.testing): device × dtype parametrisations, data locations and a counter of
host reads (`count_host_reads`).

Lives in the package so every test module, and downstream tests, import the same definitions. pytest is
imported only when a parametrisation (``CUDA``, ``DEVICES``, ``DTYPES``) is first used, so importing this
module (for the data locations) does not need the test extra.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import os
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import Tensor

from .device import ACCELERATOR
from .geometry.camera import broadcast_intrinsics, check_K, check_trailing, format_shape, safe_z

F64, F32 = torch.float64, torch.float32


def __getattr__(name: str):
    """``CUDA``, ``DEVICES`` and ``DTYPES``, built on first use (PEP 562) so pytest stays a test dependency."""
    if name not in ("CUDA", "DEVICES", "DTYPES"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import pytest

    cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available on this machine")
    values = {
        "CUDA": cuda,
        "DEVICES": [pytest.param("cpu", id="cpu"), pytest.param(ACCELERATOR, id=ACCELERATOR, marks=cuda)],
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


# Tensor methods that bring a value to the host: on a GPU each one waits for the device (a sync).
HOST_READ_METHODS = ("item", "tolist", "cpu", "numpy", "__bool__", "__float__", "__int__", "__index__", "nonzero")
# torch functions that read the device inside: nonzero (its output size is data-dependent; nonzero_static is not
# counted, it does not sync), and the linalg calls that raise on a failed factorisation, which must read its info flag
# (their *_ex variants do not).
HOST_READ_FUNCTIONS = ("nonzero", "inverse", "linalg.solve", "linalg.inv", "linalg.cholesky", "linalg.lu_factor",
                       "linalg.eigh", "linalg.eigvalsh", "linalg.svd")


@contextlib.contextmanager
def count_host_reads(accelerator_policy: bool = True) -> Iterator[collections.Counter]:
    """Count the calls that would read a device value on the host, while the block runs; works on the CPU.

    Yields a `collections.Counter` filled as the block runs, keyed by what was called: the Tensor method
    names of ``HOST_READ_METHODS`` (``"item"``, ``"__bool__"`` for ``if t:``, ``"numpy"``, which
    ``np.asarray(t)`` calls, ...) and ``"torch.<name>"`` for the functions of ``HOST_READ_FUNCTIONS``
    (``"torch.linalg.solve"``, ...). ``counts.total()`` is the number of reads. On the CPU none of them
    waits for anything, but each marks a place that syncs on a GPU, so a CPU test can hold code to a
    budget of syncs. The methods are patched on ``torch.Tensor`` and the functions on their torch module
    for the duration of the block, in every thread, and restored afterwards, however the block ends.

    Not seen: reads inside torch's C++ code with no Python call (boolean-mask indexing ``x[mask]``,
    ``torch.masked_select``, ``torch.unique``, one-argument ``torch.where``, ``repeat_interleave`` without
    ``output_size``), ``.to("cpu")`` and ``copy_`` into host tensors, and functions bound by name before
    the block (``from torch.linalg import solve``).

    With ``accelerator_policy`` (the default) the code also runs as it would on a GPU although its tensors are on
    the CPU: `pow3rmap.device.host_reads_are_free` answers False, so code that reads freely on the CPU only (an
    early return, a convergence test every iteration) takes its accelerator path, whose reads are then counted.
    """
    import pow3rmap.device as device_module  # the module itself (its functions are patched), not the root package

    counts: collections.Counter = collections.Counter()
    patched: list[tuple[object, str, object, bool]] = []

    def patch(owner: object, attr: str, key: str) -> None:
        original = getattr(owner, attr)

        @functools.wraps(original)
        def counted(*args, **kwargs):
            counts[key] += 1
            return original(*args, **kwargs)

        patched.append((owner, attr, original, attr in vars(owner)))
        setattr(owner, attr, counted)

    try:
        for name in HOST_READ_METHODS:
            patch(torch.Tensor, name, name)
        for dotted in HOST_READ_FUNCTIONS:
            *path, attr = dotted.split(".")
            patch(functools.reduce(getattr, path, torch), attr, f"torch.{dotted}")
        if accelerator_policy:
            original_policy = device_module.host_reads_are_free
            device_module.host_reads_are_free = lambda device: False
            patched.append((device_module, "host_reads_are_free", original_policy, True))
        yield counts
    finally:
        for owner, attr, original, own in reversed(patched):
            if own:
                setattr(owner, attr, original)
            else:  # inherited (from torch._C.TensorBase): removing the wrapper uncovers it again
                delattr(owner, attr)


def synthetic_frames(n: int = 2, h: int = 64, w: int = 96, seed: int = 0, focal: float = 0.8,
                     noise: float = 10.0) -> list:
    """``n`` smooth random RGB-D `Frame`s of (h, w): textured images with Gaussian noise of std ``noise`` (of 255),
    depth 1–3 m with 20 % holes, and a 640×480-like K of focal ``focal``·w, centred (values are only plausible)."""
    import numpy as np

    from .frames import Frame

    rng = np.random.default_rng(seed)
    K = np.array([[focal * w, 0, (w - 1) / 2], [0, focal * w, (h - 1) / 2], [0, 0, 1]])
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    frames = []
    for i in range(n):
        rgb = np.stack([np.sin(6 * xx + i + c) * np.cos(5 * yy - c) for c in range(3)], -1) * 100 + 128
        rgb = (rgb + rng.normal(0, noise, rgb.shape)).clip(0, 255).astype(np.uint8)
        depth = (1.5 + 0.5 * np.sin(3 * xx + i) + yy).astype(np.float32)
        depth[rng.random((h, w)) < 0.2] = 0
        frames.append(Frame(index=i, timestamp=float(i), rgb=rgb, depth=depth, K=K))
    return frames


def deterministic_run(frames, *overrides: str, device: torch.device | None = None):
    """A `pow3rmap.pipeline.Pipeline` (default config with ``overrides``, ``section.key=value``) fed ``frames`` and
    finished, with Open3D on one thread as `pow3rmap run` has it (``runtime.deterministic``): its threaded sums
    would make two runs that a test compares differ by themselves."""
    from .config import load_config
    from .device import deterministic_open3d
    from .pipeline import Pipeline

    with deterministic_open3d(True):
        pipeline = Pipeline(load_config(None, list(overrides)), device or torch.device("cpu"))
        for frame in frames:
            pipeline.step(frame)
        pipeline.finish()
    return pipeline


def held_run_env(event: Path, after: int = 1, release: Path | None = None) -> dict[str, str]:
    """Environment for a subprocess whose ``pow3rmap run`` processes ``after`` frames, creates ``event`` and then
    waits for a signal (tests/hooks/sitecustomize.py): a test interrupts it inside its frame loop by waiting for
    ``event`` to exist, on a loaded machine as on an idle one. With ``release``, the run waits for that file
    instead and then finishes. Needs the repository's tests/ folder."""
    hooks = REPO / "tests" / "hooks"
    path = os.pathsep.join(p for p in (str(hooks), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": path, "POW3RMAP_TEST_HOLD_EVENT": str(event),
           "POW3RMAP_TEST_HOLD_AFTER": str(after)}
    if release is not None:
        env["POW3RMAP_TEST_RELEASE_EVENT"] = str(release)
    return env


def small_disk(monkeypatch, root: Path, capacity: int) -> None:
    """Make `shutil.disk_usage` (through ``monkeypatch``, a pytest fixture) report every folder on a disk of
    ``capacity`` bytes that holds the files under ``root``: the free-space checks before a large write then
    refuse what would not fit, as on a real disk that small, without root."""
    import shutil

    usage_type = collections.namedtuple("usage", "total used free")  # as shutil's own

    def usage(path):
        used = sum(f.stat().st_size for f in Path(root).rglob("*") if f.is_file())
        return usage_type(capacity, used, max(0, capacity - used))

    monkeypatch.setattr(shutil, "disk_usage", usage)


def full_disk_env(file_size_limit: int) -> dict[str, str]:
    """Environment for a subprocess in which no file may grow past ``file_size_limit`` bytes (RLIMIT_FSIZE, set
    by tests/hooks/sitecustomize.py): a write past it fails as on a full disk, in Python's writers and Open3D's
    alike, without root. Needs the repository's tests/ folder."""
    hooks = REPO / "tests" / "hooks"
    path = os.pathsep.join(p for p in (str(hooks), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "POW3RMAP_TEST_FILE_SIZE_LIMIT": str(file_size_limit)}


def wait_for_file(path: Path, proc, deadline_s: float = 300.0) -> None:
    """Block until ``path`` exists; fails if ``proc`` (a `subprocess.Popen`) ends first or ``deadline_s`` passes
    (a hang, not a slow machine: the event comes after a few frames)."""
    import time

    deadline = time.monotonic() + deadline_s
    while not path.exists():
        assert proc.poll() is None, f"the process ended (exit {proc.returncode}) before {path.name} appeared"
        assert time.monotonic() < deadline, f"{path.name} did not appear within {deadline_s:.0f} s"
        time.sleep(0.05)


def mesh_defects(path: Path, min_component_fraction: float = 0.05) -> dict[str, int]:
    """What the mesh clean-up (`pow3rmap.mapping.tsdf.clean_mesh`) removes, counted in a PLY mesh file as read
    by plyfile (a reader other than Open3D, which wrote it): ``duplicate_vertices`` (equal positions),
    ``unreferenced_vertices``, ``degenerate_faces`` (a repeated index), ``small_components`` (pieces whose
    bounding-box diagonal is under ``min_component_fraction`` of the mesh's), and ``colours_out_of_range``
    (float colour channels outside [0, 1]; integer channels cannot be). All zero for a cleaned mesh."""
    import numpy as np
    import plyfile
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    ply = plyfile.PlyData.read(str(path))
    vertex = ply["vertex"]
    V = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    F = np.stack(ply["face"]["vertex_indices"]).astype(np.int64).reshape(-1, 3)
    referenced = np.zeros(len(V), dtype=bool)
    referenced[F.ravel()] = True
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(V), len(V)))
    _, label = connected_components(graph, directed=False)
    whole = np.linalg.norm(V.max(axis=0) - V.min(axis=0)) if len(V) else 0.0
    small = 0
    for component in np.unique(label[referenced]):
        P = V[label == component]
        small += int(np.linalg.norm(P.max(axis=0) - P.min(axis=0)) < min_component_fraction * whole)
    colours = [vertex[c] for c in ("red", "green", "blue") if c in vertex.data.dtype.names]
    out_of_range = sum(int(((c < 0) | (c > 1)).sum()) for c in colours if c.dtype.kind == "f")
    return {"duplicate_vertices": len(V) - len(np.unique(V, axis=0)),
            "unreferenced_vertices": int((~referenced).sum()),
            "degenerate_faces": int(((F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])).sum()),
            "small_components": small, "colours_out_of_range": out_of_range}


# --------------------------------------------------------------------------------------------------
# Reference formulas of the camera model (docs/design.md §Geometry formulas) that only tests use: the
# kernels (geometry.measurement_rows, tracking.matching) are checked against them.
# --------------------------------------------------------------------------------------------------


def backproject(uv: Tensor, z: Tensor, K: Tensor) -> Tensor:
    """Point at depth z on the ray of pixel uv: z·[(u - cx)/fx, (v - cy)/fy, 1].

    uv (..., 2), z (...) (broadcastable with uv[..., 0]), K (3, 3) or (..., 3, 3) -> P (..., 3).
    """
    check_trailing("backproject", uv, (2,), "uv")
    if not isinstance(z, torch.Tensor):
        raise TypeError(f"backproject: expected a torch.Tensor for z, got {type(z).__name__}")
    check_K("backproject", K)
    u, v = uv.unbind(dim=-1)
    try:
        lead = torch.broadcast_shapes(u.shape, z.shape)
    except RuntimeError:
        raise ValueError(
            f"backproject: z of shape {format_shape(z.shape)} does not broadcast with uv of shape "
            f"{format_shape(uv.shape)} (expected z (...) matching uv (..., 2))"
        ) from None
    fx, fy, cx, cy = broadcast_intrinsics(K, len(lead))
    x = (u - cx) / fx * z
    y = (v - cy) / fy * z
    x, y, z = torch.broadcast_tensors(x, y, z)
    return torch.stack([x, y, z], dim=-1)


def in_image(uv: Tensor, H: int, W: int, border: int = 0) -> Tensor:
    """Mask of pixels strictly inside the image: border < u < W-1-border, border < v < H-1-border.

    Strict, so bilinear sampling has all four neighbours (docs/design.md §Geometry formulas). uv (..., 2) -> (...) bool.
    """
    check_trailing("in_image", uv, (2,), "uv")
    u, v = uv[..., 0], uv[..., 1]
    return (u > border) & (u < W - 1 - border) & (v > border) & (v < H - 1 - border)


def project_jacobian(P: Tensor, K: Tensor) -> Tensor:
    """∂π/∂P = [[fx/z, 0, -fx·x/z²], [0, fy/z, -fy·y/z²]]. P (..., 3), K -> (..., 2, 3)."""
    check_trailing("project_jacobian", P, (3,), "P")
    check_K("project_jacobian", K)
    fx, fy, _, _ = broadcast_intrinsics(K, P.dim() - 1)
    x, y, z = P.unbind(dim=-1)
    inv_z = 1.0 / safe_z(z)
    zero = torch.zeros_like(x * fx)
    row_u = [fx * inv_z, zero, -fx * x * inv_z * inv_z]
    row_v = [zero, fy * inv_z, -fy * y * inv_z * inv_z]
    rows = torch.broadcast_tensors(*row_u, *row_v)
    return torch.stack(rows, dim=-1).reshape(rows[0].shape + (2, 3))


def measurement_jacobian_left(P: Tensor, K: Tensor, with_scale: bool, name: str) -> Tensor:
    """∂(u, v, log z)/∂P · [I | -[P]× | P] written out row by row (docs/design.md §Geometry formulas),
    so that the hot path needs no batched 3x3 @ 3x7 product. P (..., 3) -> (..., 3, 7) or (..., 3, 6) without σ."""
    check_trailing(name, P, (3,), "P")
    check_K(name, K)
    fx, fy, _, _ = broadcast_intrinsics(K, P.dim() - 1)
    x, y, z = P.unbind(dim=-1)
    inv_z = 1.0 / safe_z(z)
    xb, yb = x * inv_z, y * inv_z  # normalised image coordinates x̄, ȳ
    zero = torch.zeros_like(xb * fx)
    one = torch.ones_like(zero)
    row_u = [fx * inv_z, zero, -fx * xb * inv_z, -fx * xb * yb, fx * (1.0 + xb * xb), -fx * yb]
    row_v = [zero, fy * inv_z, -fy * yb * inv_z, -fy * (1.0 + yb * yb), fy * xb * yb, fy * xb]
    row_logz = [zero, zero, inv_z, yb, -xb, zero]
    if with_scale:  # scale moves u, v not at all (P/z is scale invariant) and log z by exactly σ
        row_u, row_v, row_logz = row_u + [zero], row_v + [zero], row_logz + [one]
    entries = torch.broadcast_tensors(*row_u, *row_v, *row_logz)
    n = len(row_u)
    return torch.stack(entries, dim=-1).reshape(entries[0].shape + (3, n))


def project_log_depth_jacobian_left_sim3(P: Tensor, K: Tensor) -> Tensor:
    """Jacobian of (u, v, log z) of Exp(ξ)·P w.r.t. a LEFT Sim3 perturbation ξ = [τ, ω, σ] at ξ = 0.

    With x̄ = x/z, ȳ = y/z the rows are (docs/design.md §Geometry formulas)
    u: [fx/z, 0, -fx·x̄/z, -fx·x̄ȳ, fx(1+x̄²), -fx·ȳ, 0],
    v: [0, fy/z, -fy·ȳ/z, -fy(1+ȳ²), fy·x̄ȳ, fy·x̄, 0],
    log z: [0, 0, 1/z, ȳ, -x̄, 0, 1].
    P (..., 3) the (already transformed) camera-frame point, K (3,3) or (..., 3,3) -> (..., 3, 7).
    """
    return measurement_jacobian_left(P, K, True, "project_log_depth_jacobian_left_sim3")


def project_log_depth_jacobian_left_se3(P: Tensor, K: Tensor) -> Tensor:
    """SE3 variant of :func:`project_log_depth_jacobian_left_sim3` (no σ column). -> (..., 3, 6)."""
    return measurement_jacobian_left(P, K, False, "project_log_depth_jacobian_left_se3")


def keyframe_data(keyframes, anchor: bool, device: torch.device):
    """The keyframes' anchored rows (`pow3rmap.backend.planes.anchored_rows`) stacked into the solve's view
    (`pow3rmap.backend.solver.KeyframeData`), row k = keyframe k: the reference the backend's resident planes
    are compared with. ``keyframes``: list of `pow3rmap.mapping.keyframes.Keyframe`, one image size."""
    from .backend.planes import anchored_rows
    from .backend.solver import KeyframeData
    from .geometry.camera import pixel_rays

    rows = [anchored_rows(kf, anchor, device) for kf in keyframes]
    first = keyframes[0]
    H, W = first.pointmap.C.shape
    K = torch.as_tensor(first.K, dtype=torch.float64)
    return KeyframeData(torch.stack([z for z, _ in rows]), torch.stack([C for _, C in rows]),
                        pixel_rays(H, W, K).float().to(device), K.float().to(device), H, W)
