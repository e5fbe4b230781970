"""Global Sim(3) Gauss-Newton over keyframe poses (paper Sec. III-E, Eq. 5-6; docs/backend.md §Linear system).

Unknowns: the world poses T_WC of all keyframes, LEFT updates ``T ← Exp(δ)·T``; the gauge keyframes
(`graph.gauge_keyframes`: keyframe 0, and the first of any component cut off from it) are fixed.
For every directed edge i ← j and correspondence (m, n), with x̂_m = z_j[m]·ray[m] and ŷ_n the
anchored points (ray-constrained: Π(ŷ_n) is pixel n itself):

    r = [(u_n, v_n) − Π(T_ij·x̂_m);  log z_i[n] − log z(T_ij·x̂_m)],   T_ij = T_i⁻¹·T_j

whitened by √w/σ_px on the pixel rows and √w/σ_z^g on the log-depth row, w = Q_mn·C̃_i[n]·C̃_j[m]
(Eq. 7), with an IRLS Huber weight per component (threshold 1.345). Invalid (weight 0): T_ij·x̂_m
behind the camera or more than `PROJECTION_MARGIN_PX` outside the image, z below ``min_depth``.

Linearisation: per directed edge the 7×7 ``M = Σ J_hᵀΩJ_h`` and ``v = Σ J_hᵀΩr`` in the relative
tangent space (J_h = ∂(u, v, log z)/∂ξ, docs/design.md §Geometry formulas), batched over chunks of edges
padded to a common length (sorted by length, so little padding). Chained to world poses with
A = Adj(T_i⁻¹): H_jj = H_ii = AᵀMA, H_ij = H_ji = −AᵀMA, g_j = Aᵀv, g_i = −g_j (docs/backend.md §Linear system).

Streaming: each chunk's padded planes are built from the edges' compact correspondences when the
linearisation reaches the chunk. Its fixed planes (28 B per padded correspondence) are kept for the next
iterations while ``backend.solve_cache_mb`` allows and rebuilt otherwise; the per-iteration planes
(~320 B per padded correspondence, one shared Jacobian buffer among them) live for one chunk only. A
solve's working memory is therefore the chunk budget (``backend.chunk_correspondences``) plus at most the
cache budget, whatever the graph.

Convergence: Gauss-Newton stops after ``max_iter`` steps, when a step changes the robust cost by less
than ``cost_tol`` of its value, when the update is below ``step_tol``, or when a step raises the cost
(that step is undone: the last iterate is returned).

Solve (``backend.solve_on``): on the host path (the CPU's default) the block-sparse system is assembled
with SciPy and goes to CHOLMOD through ``cholespy`` in float64 (measured faster on the CPU than a dense
Cholesky from 50 keyframes up, and than SciPy's SuperLU: ``pow3rmap/tools/bench_backend.py``). On the device
path (a GPU's default) the same system is assembled with torch on the keyframes' device and factorised there
by a dense Cholesky up to ``backend.dense_solve_max_dim`` unknowns, else by cholespy on device tensors
(`DeviceSystem`; the host path's is `HostSystem`, with the same interface, so `solve_graph` has one loop for
both); the two paths agree to rounding (~1e-13 m on the synthetic graphs, ``tests/backend/test_device_solve.py``).
A system that does not factorise is the status ``singular`` (poses left at the last good iterate) and a
warning, never an exception.

Precision: per-correspondence work in float32 (the pointmaps' precision), the 8×8 Gram matrices
accumulated in float64, poses and the linear system in float64.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from ..config import BackendConfig
from ..device import is_cuda
from ..geometry.lie import Sim3
from ..geometry.measurement_rows import entry_selection_matrix, write_weighted_jacobian
from ..geometry.robust import huber_cost, huber_sqrt_weight
from .graph import DirectedEdge

log = logging.getLogger(__name__)

Tensor = torch.Tensor

# As in tracking: a prediction may land this far outside the image and still count; the
# measurement is the matched pixel itself, nothing is sampled at the predicted location.
PROJECTION_MARGIN_PX = 10.0

# Relative diagonal loading of the normal matrix before factorisation: far below any observable
# curvature, it only keeps rounding from turning an exactly flat direction (e.g. a pure-rotation
# edge's depth) into a failed factorisation. An unconstrained pose is fixed instead (graph.py).
DIAGONAL_LOADING = 1e-9

OK, SINGULAR, NO_EDGES = "", "singular", "no edges"

# Padded correspondences per chunk of edges (edges × longest edge). On the CPU small enough for the
# chunk's planes to stay in cache, and large enough that ~40 kernel launches per chunk do not dominate
# short edges (docs/performance.md §Figures behind the code); on a GPU
# large, to fill the device. ``backend.edge_chunk`` caps the edges per chunk either way.
_CPU_CHUNK_BUDGET = 1 << 16
_GPU_CHUNK_BUDGET = 1 << 21


@dataclass(frozen=True)
class KeyframeData:
    """What the solve reads of the keyframes, fixed during one solve (the anchored copy, paper Sec. III-E).

    Attributes:
        depth: (N, P) float32 anchored depths z along each pixel's ray (0 = no point).
        confidence: (N, P) float32 canonical confidences C̃ (0 = no point).
        rays: (P, 3) float32 K⁻¹·[u, v, 1] of every pixel (all keyframes share K).
        K: (3, 3) float32 intrinsics at (H, W).
        H, W: pointmap size; P = H·W.
        rows: (N,) int64 row of ``depth`` and ``confidence`` that holds each keyframe of the solve, when those
            planes are a resident store with more rows than the solve's keyframes (`planes.AnchoredPlanes`);
            None = row k is keyframe k.
    """

    depth: Tensor
    confidence: Tensor
    rays: Tensor
    K: Tensor
    H: int
    W: int
    rows: Tensor | None = None


@dataclass(frozen=True)
class GraphSolution:
    """Outcome of one backend solve.

    Attributes:
        poses: (N, 8) float64 Sim(3) T_WC of every keyframe (fixed ones unchanged).
        status: '' (ok), 'singular' or 'no edges'.
        iterations: Gauss-Newton steps applied.
        initial_cost, final_cost: robust cost Σρ at the first and the returned poses.
        fixed: keyframes held fixed (the gauge).
        correspondences: number of directed correspondences in the problem.
    """

    poses: Tensor
    status: str
    iterations: int
    initial_cost: float
    final_cost: float
    fixed: tuple[int, ...]
    correspondences: int

    @property
    def ok(self) -> bool:
        return self.status == OK


class _Chunk:
    """Directed edges padded to a common length L, built from their compact correspondences when the
    linearisation first reaches them (28 B per padded correspondence: kept for the solve's later iterations
    while the problem's cache budget allows, else dropped and rebuilt).

    Structure of arrays (every elementwise op runs over contiguous (E, L) planes): x̂_m as (E, 3, L),
    the target pixel and log z_i[n] as (3, E, L) measurement rows, the base information w (E, L)
    (0 on padding and on pixels without a point).
    """

    BYTES_PER_SLOT = 28  # points_j (12), measurement (12), weight (4)

    def __init__(self, group: "_Group", data: KeyframeData, min_depth: float):
        device = data.depth.device
        self.i, self.j = group.i, group.j
        pix_j, pix_i, q = group.padded(device)
        P = data.depth.shape[1]
        row_j, row_i = (self.j, self.i) if data.rows is None else (data.rows[self.j], data.rows[self.i])
        flat_j = row_j[:, None] * P + pix_j  # into the flattened (rows·P,) planes: no (E, P) row copies
        flat_i = row_i[:, None] * P + pix_i
        depth, conf = data.depth.reshape(-1), data.confidence.reshape(-1)
        z_j, z_i = depth[flat_j], depth[flat_i]
        w = q * conf[flat_i] * conf[flat_j]
        present = (z_j > min_depth) & (z_i > min_depth) & (w > 0)
        self.weight = torch.where(present, w, torch.zeros_like(w))
        self.points_j = (data.rays[pix_j] * z_j[..., None]).transpose(1, 2).contiguous()  # x̂_m in camera j
        self.measurement = torch.stack([(pix_i % data.W).float(),
                                        torch.div(pix_i, data.W, rounding_mode="floor").float(),
                                        torch.log(torch.where(present, z_i, torch.ones_like(z_i)))])


class _Group:
    """The edges of one chunk and the chunk's shape (E edges × L, the longest): nothing per correspondence is
    copied until the chunk is built, so a solve holds no more than the stored edges plus one chunk."""

    def __init__(self, edges: list[DirectedEdge], device: torch.device):
        self.edges = edges
        lengths = [len(e) for e in edges]
        self.E, self.L = len(edges), max(max(lengths), 1)
        self.count = sum(lengths)
        # One upload of the chunk's edge table per solve: (3, E) = i, j, length.
        table = torch.tensor([[e.i for e in edges], [e.j for e in edges], lengths], dtype=torch.int64).to(device)
        self.i, self.j, self.lengths = table[0], table[1], table[2]

    def padded(self, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        """pix_j, pix_i (E, L) int64 and q (E, L) float32, zero on padding: one scatter of the concatenated
        edges, its slots computed on the device (no per-edge Python loop, nothing per correspondence uploaded)."""
        E, L = self.E, self.L
        starts = torch.cumsum(self.lengths, 0) - self.lengths
        row = torch.repeat_interleave(torch.arange(E, device=device), self.lengths, output_size=self.count)
        slots = row * L + torch.arange(self.count, device=device) - starts[row]
        out = []
        for values, dtype in ((torch.cat([e.pix_j for e in self.edges]), torch.int64),
                              (torch.cat([e.pix_i for e in self.edges]), torch.int64),
                              (torch.cat([e.q for e in self.edges]), torch.float32)):
            plane = torch.zeros(E * L, dtype=dtype, device=device)
            plane[slots] = values.to(device, dtype)
            out.append(plane.view(E, L))
        return out[0], out[1], out[2]


def chunk_budget(cfg: BackendConfig, device: torch.device) -> int:
    """Padded correspondences per chunk: ``backend.chunk_correspondences`` or the device's default."""
    if cfg.chunk_correspondences is not None:
        return cfg.chunk_correspondences
    return _CPU_CHUNK_BUDGET if device.type == "cpu" else _GPU_CHUNK_BUDGET


class Problem:
    """The fixed data of one solve and its linearisation at given poses.

    Built from directed edges (keyframe indices = rows of ``data``), the keyframes' `KeyframeData` and the
    ``backend`` section; `linearise` gives each directed edge's 7×7 normal block and gradient at given poses,
    `cost` the robust cost alone.
    """

    def __init__(self, edges: list[DirectedEdge], data: KeyframeData, cfg: BackendConfig):
        self.cfg = cfg
        self.data = data
        ordered = sorted(edges, key=len)  # similar lengths share a chunk: little padding
        device = data.depth.device
        self.groups = [_Group(g, device) for g in _chunks(ordered, cfg.edge_chunk, chunk_budget(cfg, device))]
        self.correspondences = sum(g.count for g in self.groups)
        # Built chunks kept for the next iterations, first come first kept, within the cache budget; the rest
        # is rebuilt each time (streamed). One entries buffer serves every chunk: (E, 3, 6, L) float64, the
        # Jacobian entries (see measurement_rows), edge-major so that each (edge, row) block is contiguous for
        # the Gram products; allocated once per solve instead of once per chunk and iteration.
        self._cache: dict[int, _Chunk] = {}
        self._cache_left = (cfg.solve_cache_mb << 20) if cfg.solve_cache_mb else 0
        self._entries = torch.empty(max((g.E * 18 * g.L for g in self.groups), default=0), dtype=torch.float64,
                                    device=device)
        K = data.K
        self.focal = torch.stack([K[0, 0], K[1, 1]])[:, None, None]  # (2, 1, 1)
        self.centre = torch.stack([K[0, 2], K[1, 2]])[:, None, None]
        self.focal3 = torch.cat([self.focal, torch.ones_like(self.focal[:1])])  # (3, 1, 1) = (fx, fy, 1)
        self.hi = (torch.tensor([data.W - 1.0, data.H - 1.0], device=device) + PROJECTION_MARGIN_PX)[:, None, None]
        self.sqrt_info = torch.tensor([1.0 / cfg.sigma_pixel, 1.0 / cfg.sigma_pixel, 1.0 / cfg.sigma_log_depth],
                                      device=device)[:, None, None]
        self.select = entry_selection_matrix(device)

    def _chunks(self):
        """The chunks one at a time: from the cache, or built here (and cached while the budget allows)."""
        for n, group in enumerate(self.groups):
            chunk = self._cache.get(n)
            if chunk is None:
                chunk = _Chunk(group, self.data, self.cfg.min_depth)
                size = _Chunk.BYTES_PER_SLOT * group.E * group.L
                if size <= self._cache_left:
                    self._cache[n] = chunk
                    self._cache_left -= size
            yield chunk

    def _entries_for(self, chunk: _Chunk) -> Tensor:
        E, L = chunk.weight.shape
        entries = self._entries[: E * 18 * L].view(E, 3, 6, L)
        entries[:, 2, 4] = 0.0  # the unused slot of the log z row
        return entries

    def _residuals(self, chunk: _Chunk, poses: Sim3):
        """-> geometry (3, E, L) = (x̄, ȳ, 1/z), r (3, E, L), √w·√info (3, E, L); all 0 where invalid."""
        M = (poses[chunk.i].inv() * poses[chunk.j]).to(torch.float32).matrix()  # T_ij (E, 4, 4)
        P = torch.baddbmm(M[:, :3, 3:], M[:, :3, :3], chunk.points_j).transpose(0, 1)  # (3, E, L)
        z = P[2]
        inv_z = 1.0 / z
        xy = P[:2] * inv_z
        uv = xy * self.focal + self.centre
        inside = ((uv > -PROJECTION_MARGIN_PX) & (uv < self.hi)).all(0)
        valid = (z > self.cfg.min_depth) & inside & (chunk.weight > 0)
        prediction = torch.cat([uv, torch.log(z)[None]])
        r = torch.where(valid, chunk.measurement - prediction, torch.zeros_like(prediction))
        s = torch.where(valid, chunk.weight, torch.zeros_like(chunk.weight)).sqrt() * self.sqrt_info
        geometry = torch.where(valid, torch.cat([xy, inv_z[None]]), torch.zeros_like(P))
        return geometry, r, s

    def cost(self, poses: Sim3) -> float:
        total = torch.zeros((), dtype=torch.float64, device=self.data.K.device)
        for chunk in self._chunks():
            _, r, s = self._residuals(chunk, poses)
            total = total + huber_cost((s * r).abs(), self.cfg.huber)
        return float(total)

    def linearise(self, poses: Sim3):
        """-> per directed edge (i, j, M (7, 7), v (7,)) stacked: i (D,), j (D,), M (D, 7, 7), v (D, 7)
        float64, and the robust cost () float64 (device tensors)."""
        Is, Js, Ms, vs = [], [], [], []
        cost = torch.zeros((), dtype=torch.float64, device=self.data.K.device)
        for chunk in self._chunks():
            geometry, r, s = self._residuals(chunk, poses)
            abs_whitened = (s * r).abs()
            cost = cost + huber_cost(abs_whitened, self.cfg.huber)
            robust = s * huber_sqrt_weight(abs_whitened, self.cfg.huber)  # √Ω per component (3, E, L)
            entries = self._entries_for(chunk)
            E = entries.permute(1, 2, 0, 3)  # (3, 6, E, L) view
            write_weighted_jacobian(E, geometry, robust * self.focal3)  # entries of ∂(u, v, log z)/∂ξ
            torch.mul(robust, r, out=E[:, 5])  # b = √Ω·r
            rows = entries.view(-1, 6, E.shape[-1])  # (E·3, 6, L), no copy
            gram = (rows @ rows.transpose(1, 2)).reshape(-1, 3, 6, 6)
            G = torch.einsum("rai,erab,rbj->eij", self.select, gram, self.select)  # (E, 8, 8) over [ξ, b]
            Is.append(chunk.i)
            Js.append(chunk.j)
            Ms.append(G[:, :7, :7])
            vs.append(G[:, :7, 7])
        return torch.cat(Is), torch.cat(Js), torch.cat(Ms), torch.cat(vs), cost


def _chunks(ordered: list[DirectedEdge], max_edges: int, budget: int) -> list[list[DirectedEdge]]:
    """Consecutive groups of length-sorted edges: at most ``max_edges`` each, and more than one edge only
    while edges × longest edge stays within ``budget``."""
    groups: list[list[DirectedEdge]] = []
    for e in ordered:
        g = groups[-1] if groups else None
        if g is not None and len(g) < max_edges and (len(g) + 1) * max(len(e), 1) <= budget:
            g.append(e)
        else:
            groups.append([e])
    return groups


def assemble(i: Tensor, j: Tensor, M: Tensor, v: Tensor, poses: Sim3,
             variable: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """World-pose normal equations H δ = g on the host (the host path's assembly; `HostSystem`).

    Args:
        i, j: (D,) int64 each directed edge's keyframes, as `Problem.linearise` returns them.
        M: (D, 7, 7) float64 and v: (D, 7) float64 the edges' blocks in their relative tangent space.
        poses: N Sim(3) poses T_WC.
        variable: (N,) int64 keyframe k's block index in the system, −1 for fixed keyframes.

    Returns:
        H (7n, 7n) SciPy CSR and g (7n,) float64, n = the number of variable keyframes.
    """
    A = poses[i].inv().adjoint()  # (D, 7, 7) = Adj(T_i⁻¹)
    H_blk = (A.transpose(1, 2) @ M @ A).cpu().numpy()  # AᵀMA
    g_blk = (A.transpose(1, 2) @ v[..., None])[..., 0].cpu().numpy()  # Aᵀv
    vi, vj = variable[i.cpu().numpy()], variable[j.cpu().numpy()]
    n = int(variable.max()) + 1
    rows, cols, vals = [], [], []
    offs = np.arange(7)
    for a, b, sign in ((vi, vi, 1.0), (vj, vj, 1.0), (vi, vj, -1.0), (vj, vi, -1.0)):
        keep = (a >= 0) & (b >= 0)
        if not keep.any():
            continue
        r = (7 * a[keep])[:, None, None] + offs[None, :, None]
        c = (7 * b[keep])[:, None, None] + offs[None, None, :]
        rows.append(np.broadcast_to(r, (keep.sum(), 7, 7)).ravel())
        cols.append(np.broadcast_to(c, (keep.sum(), 7, 7)).ravel())
        vals.append(sign * H_blk[keep].ravel())
    g = np.zeros(7 * n)
    np.add.at(g, (7 * vj[vj >= 0])[:, None] + offs, g_blk[vj >= 0])
    np.add.at(g, (7 * vi[vi >= 0])[:, None] + offs, -g_blk[vi >= 0])
    if not vals:
        return sp.csr_matrix((7 * n, 7 * n)), g
    H = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(7 * n, 7 * n))
    return H.tocsr(), g


def _without_scale(H: sp.csr_matrix, g: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """The system with every pose's σ (tangent index 6) removed: its row and column zeroed and a unit
    diagonal put in their place, so the solution has δσ = 0 and the other six components solve the
    SE(3) system exactly."""
    keep = np.ones(H.shape[0])
    keep[6::7] = 0.0
    D = sp.diags(keep)
    return (D @ H @ D + sp.diags(1.0 - keep)).tocsr(), g * keep


def _unconstrained(H: sp.csr_matrix) -> np.ndarray:
    """Block indices whose 7×7 diagonal block is zero (no valid residual touches that pose)."""
    return np.flatnonzero(H.diagonal().reshape(-1, 7).sum(axis=1) <= 0.0)


def sparse_cholesky_solve(H: sp.csr_matrix, g: np.ndarray) -> np.ndarray | None:
    """x (n,) float64 with H·x = g for H (n, n) SciPy sparse and g (n,) float64, by CHOLMOD (cholespy), after a
    relative diagonal loading of `DIAGONAL_LOADING`; None when H is not positive definite or anything is not
    finite."""
    from cholespy import CholeskySolverD, MatrixType  # a compiled extension: imported where used

    if not (np.isfinite(H.data).all() and np.isfinite(g).all()):
        return None
    H = (H + sp.diags(DIAGONAL_LOADING * np.maximum(H.diagonal(), 0.0))).tocoo()
    H.sum_duplicates()
    try:
        solver = CholeskySolverD(H.shape[0], torch.from_numpy(H.row.astype(np.int32)),
                                 torch.from_numpy(H.col.astype(np.int32)), torch.from_numpy(H.data),
                                 MatrixType.COO)
    except ValueError:  # cholespy's report of a failed factorisation ("not positive definite")
        return None
    x = torch.zeros(H.shape[0], dtype=torch.float64)
    solver.solve(torch.from_numpy(np.ascontiguousarray(g)), x)
    out = x.numpy()
    return out if np.isfinite(out).all() else None


def solves_on_device(cfg: BackendConfig, device: torch.device) -> bool:
    """Does a solve on ``device`` assemble and factorise its reduced system there (``backend.solve_on``)?"""
    if cfg.solve_on == "auto":
        return is_cuda(device)
    return cfg.solve_on == "device"


@dataclass(frozen=True)
class Step:
    """One Gauss-Newton step of a `HostSystem` or `DeviceSystem`: delta (N, 7) float64 on the poses' device (zero
    on fixed and held keyframes; None when there is nothing to apply), and whether it can be applied."""

    delta: Tensor | None
    ok: bool  # factorised, finite
    norm: float  # ‖x‖ over the free unknowns
    all_held: bool  # every free keyframe is unconstrained: nothing to solve


class DeviceSystem:
    """The reduced (pose) normal equations H δ = g assembled with torch ops on the tensors' device and
    solved there (the host path: `assemble` + `sparse_cholesky_solve`; same system, same rules).

    Built once per solve, for its edge list (the order `Problem.linearise` returns its blocks in, fixed
    during a solve) and its fixed keyframes: where each edge's four 7×7 blocks and two gradient blocks go is
    computed here once, and every iteration only scatters values. Fixed keyframes route their blocks to one
    extra block row and column that is never read, so nothing is compacted on the host.

    Keyframes that no valid residual touches (a zero diagonal block) are held: their rows and columns are
    masked out and their diagonal set to 1, so δ = 0 for them and the other unknowns solve exactly the
    system without them, as the host path's removal does; once held, a keyframe stays held for the solve.
    ``fix_scale`` masks every σ the same way (`_without_scale`).

    Dense (7n ≤ ``backend.dense_solve_max_dim``): the blocks' entries go into a (7n, 7n) matrix by ``index_add_`` and
    ``torch.linalg.cholesky_ex`` + ``cholesky_solve`` factorise and solve it on the device; its ``info`` flag
    (and a finiteness test) turns a failure into the status ``singular``. Sparse: the block pattern (unique
    block coordinates, each edge block's slot in it) is built once per solve and reused by every iteration;
    the values go to CHOLMOD through cholespy as device COO tensors. cholespy offers no refactorisation: each
    construction copies the matrix to the host and runs CHOLMOD's symbolic analysis and numeric factorisation
    there again (then its triangular solves run on the device), so only the index structure is reused.
    """

    def __init__(self, i: Tensor, j: Tensor, N: int, fixed: list[int], cfg: BackendConfig, fix_scale: bool):
        """``i``, ``j``: (D,) int64 each directed edge's keyframes (device), as `Problem.linearise` returns them;
        ``N`` keyframes, ``fixed`` the ones held (the gauge); ``fix_scale``: δσ = 0 for every keyframe."""
        device = i.device
        self.N, self.device, self.i = N, device, i
        self.fixed = sorted(set(fixed))
        free = [k for k in range(N) if k not in set(fixed)]
        self.free = torch.tensor(free, dtype=torch.int64, device=device)
        n = self.n = len(free)
        variable = torch.full((N,), n, dtype=torch.int64)  # fixed keyframes → the dummy block n
        variable[free] = torch.arange(n)
        variable = variable.to(device)
        vi, vj = variable[i], variable[j]
        self.vi, self.vj = vi, vj
        rows, cols = torch.cat([vi, vj, vi, vj]), torch.cat([vi, vj, vj, vi])  # H_ii, H_jj, H_ij, H_ji per edge
        self.sign = torch.cat([torch.ones(2 * i.numel()), -torch.ones(2 * i.numel())]).to(device, torch.float64)
        self.scale_dims = torch.zeros(7 * n, dtype=torch.bool, device=device)
        if fix_scale:
            self.scale_dims[6::7] = True
        self.held = torch.zeros(n, dtype=torch.bool, device=device)
        self.dense = 7 * n <= cfg.dense_solve_max_dim
        if self.dense:
            # Each edge block's 49 entries straight into the row-major (7n, 7n) matrix, the dummy's all into one
            # trailing element that is never read: no block grid, no copy into the matrix's layout.
            offs = torch.arange(7, device=device)
            element = ((7 * rows[:, None, None] + offs[None, :, None]) * (7 * n)
                       + 7 * cols[:, None, None] + offs[None, None, :])
            dummy = ((rows == n) | (cols == n))[:, None, None]
            self.element = torch.where(dummy, torch.full_like(element, 49 * n * n), element).reshape(-1)
            return
        # Sparse pattern: every edge block's key r·n + c, the dummy's blocks all mapped to the key n² (sorted
        # last, dropped), and every diagonal block present (a held keyframe needs its unit diagonal).
        dummy = (rows == n) | (cols == n)
        keys = torch.where(dummy, torch.full_like(rows, n * n), rows * n + cols)
        every = torch.cat([keys, torch.arange(n, device=device) * (n + 1), torch.full((1,), n * n, device=device)])
        unique, inverse = torch.unique(every, sorted=True, return_inverse=True)  # one host sync per solve
        self.slot = inverse[: keys.numel()]  # edge block → block slot (the last slot collects the dummy's)
        self.blocks = unique.numel()  # including the dummy slot
        br, bc = unique[:-1] // n, unique[:-1] % n
        offs = torch.arange(7, device=device)
        elem_r = (7 * br[:, None, None] + offs[None, :, None]).expand(-1, 7, 7).reshape(-1)
        elem_c = (7 * bc[:, None, None] + offs[None, None, :]).expand(-1, 7, 7).reshape(-1)
        self.elem_r, self.elem_c = elem_r, elem_c
        self.coo = (elem_r.to(torch.int32), elem_c.to(torch.int32))
        # The element of unknown d's diagonal, d = 0..7n-1 (blocks are sorted by key, so in increasing d).
        self.diag_pos = torch.nonzero_static(elem_r == elem_c, size=7 * n)[:, 0]

    def step(self, M: Tensor, v: Tensor, poses: Sim3) -> Step:
        """Assemble at ``poses`` (N) from the edges' M (D, 7, 7) and v (D, 7) float64 and solve. The dense path
        reads the host once (status, step norm, whether anything is left to solve); the sparse one also before
        cholespy, which copies the matrix to the host anyway."""
        n, i = self.n, self.i
        A = poses[i].inv().adjoint()  # (D, 7, 7) = Adj(T_i⁻¹)
        H_blk = A.transpose(1, 2) @ M @ A  # AᵀMA
        g_blk = (A.transpose(1, 2) @ v[..., None])[..., 0]  # Aᵀv
        values = H_blk.repeat(4, 1, 1) * self.sign[:, None, None]
        g = torch.zeros(n + 1, 7, dtype=torch.float64, device=self.device)
        g.index_add_(0, self.vj, g_blk).index_add_(0, self.vi, -g_blk)
        g = g[:n].reshape(-1)
        if self.dense:
            flat = torch.zeros(49 * n * n + 1, dtype=torch.float64, device=self.device)
            flat.index_add_(0, self.element, values.reshape(-1))
            H = flat[:-1].view(7 * n, 7 * n)  # contiguous: the factorisation copies nothing
            diagonal = H.diagonal()
        else:
            blocks = torch.zeros(self.blocks, 7, 7, dtype=torch.float64, device=self.device)
            blocks.index_add_(0, self.slot, values)
            H = blocks[:-1].reshape(-1)  # COO values at (elem_r, elem_c)
            diagonal = H[self.diag_pos]
        self.held |= diagonal.view(n, 7).sum(1) <= 0.0  # no valid residual touches the pose (NaN is not ≤ 0)
        masked = self.held.repeat_interleave(7) | self.scale_dims  # unknowns with δ = 0
        keep = (~masked).to(torch.float64)
        finite = torch.isfinite(g).all() & torch.isfinite(H).all()
        g = g * keep
        if self.dense:
            H.mul_(keep[:, None]).mul_(keep[None, :])
            d = H.diagonal()
            d.add_(1.0 - keep)
            d.add_(DIAGONAL_LOADING * d.clamp(min=0.0))
            L, info = torch.linalg.cholesky_ex(H)
            x = torch.cholesky_solve(g[:, None], L)[:, 0]
            ok = finite & (info == 0) & torch.isfinite(x).all()
        else:
            H = H * keep[self.elem_r] * keep[self.elem_c]
            H[self.diag_pos] += 1.0 - keep
            H[self.diag_pos] += DIAGONAL_LOADING * H[self.diag_pos].clamp(min=0.0)
            x = torch.zeros_like(g)
            ok = finite
            if bool(finite):
                x, factorised = _cholespy_solve(7 * n, self.coo, H, g)
                ok = torch.tensor(factorised, device=self.device) & torch.isfinite(x).all()
        flags = torch.stack([ok.to(torch.float64), torch.linalg.vector_norm(x),
                             self.held.all().to(torch.float64)]).tolist()  # the step's one host read
        delta = torch.zeros(self.N, 7, dtype=torch.float64, device=self.device)
        delta.index_copy_(0, self.free, x.view(n, 7))
        return Step(delta, flags[0] == 1.0, flags[1], flags[2] == 1.0)

    def held_keyframes(self) -> list[int]:
        """The keyframes held during the solve (solve indices)."""
        return [k for k, h in zip(self.free.tolist(), self.held.tolist()) if h]

    def fixed_keyframes(self) -> list[int]:
        """The keyframes the solve did not move, increasing: the fixed ones and those held."""
        return sorted(set(self.fixed) | set(self.held_keyframes()))


class HostSystem:
    """The reduced (pose) normal equations H δ = g assembled on the host with SciPy (`assemble`) and solved by
    CHOLMOD (`sparse_cholesky_solve`) in float64: the host path, with `DeviceSystem`'s interface.

    A keyframe that no valid residual touches (a zero diagonal block) is added to the fixed keyframes and the
    system assembled again without it, so the other unknowns solve exactly the system without it; once fixed,
    it stays fixed for the solve. ``fix_scale`` removes every σ (`_without_scale`).
    """

    def __init__(self, i: Tensor, j: Tensor, N: int, fixed: list[int], cfg: BackendConfig, fix_scale: bool):
        """``i``, ``j``: (D,) int64 each directed edge's keyframes, as `Problem.linearise` returns them; ``N``
        keyframes, ``fixed`` the ones held (the gauge); ``fix_scale``: δσ = 0 for every keyframe."""
        self.i, self.j, self.N, self.fix_scale = i, j, N, fix_scale
        self.fixed = sorted(set(fixed))

    def step(self, M: Tensor, v: Tensor, poses: Sim3) -> Step:
        """Assemble at ``poses`` (N) from the edges' M (D, 7, 7) and v (D, 7) float64 and solve."""
        while True:  # a pose that no valid residual touches is held fixed, not solved for
            free = [k for k in range(self.N) if k not in self.fixed]
            variable = np.full(self.N, -1, dtype=np.int64)
            variable[free] = np.arange(len(free))
            H, g = assemble(self.i, self.j, M, v, poses, variable)
            loose = _unconstrained(H) if free else np.zeros(0, dtype=np.int64)
            if len(loose) == 0:
                break
            self.fixed = sorted(set(self.fixed) | {free[b] for b in loose})
        if not free:
            return Step(None, True, 0.0, True)
        if self.fix_scale:
            H, g = _without_scale(H, g)
        x = sparse_cholesky_solve(H, g)
        if x is None:
            return Step(None, False, float("nan"), False)
        device = poses.data.device
        delta = torch.zeros(self.N, 7, dtype=torch.float64, device=device)
        delta[torch.as_tensor(free, device=device)] = torch.from_numpy(x.reshape(-1, 7)).to(device)
        return Step(delta, True, float(np.linalg.norm(x)), False)

    def fixed_keyframes(self) -> list[int]:
        """The keyframes the solve did not move, increasing: the fixed ones and those found unconstrained."""
        return list(self.fixed)


def _cholespy_solve(size: int, coo: tuple[Tensor, Tensor], values: Tensor, g: Tensor) -> tuple[Tensor, bool]:
    """x with H·x = g for H given as COO (rows, cols int32; values float64) on any device, and whether H
    factorised (cholespy raises ValueError for a matrix that is not positive definite)."""
    from cholespy import CholeskySolverD, MatrixType  # a compiled extension: imported where used

    x = torch.zeros_like(g)
    try:
        solver = CholeskySolverD(size, coo[0], coo[1], values.contiguous(), MatrixType.COO)
    except ValueError:
        return x, False
    solver.solve(g.contiguous(), x)
    return x, True


@torch.no_grad()
def median_pixel_error(edges: list[DirectedEdge], poses: Tensor, data: KeyframeData, cfg: BackendConfig) -> float:
    """Median reprojection error (pixels) of the edges' valid correspondences at ``poses`` (N, 8); 0 if none.
    How well the current poses already explain a new edge."""
    problem = Problem(edges, data, cfg)
    T = Sim3(poses)
    errors = []
    for chunk in problem._chunks():
        _, r, s = problem._residuals(chunk, T)
        errors.append(torch.linalg.vector_norm(r[:2], dim=0)[s[0] > 0])
    e = torch.cat(errors) if errors else torch.zeros(0)
    return float(e.median()) if e.numel() else 0.0


@torch.no_grad()
def solve_graph(poses: Tensor, data: KeyframeData, edges: list[DirectedEdge], fixed: list[int],
                cfg: BackendConfig, *, fix_scale: bool = False) -> GraphSolution:
    """Gauss-Newton over all keyframe poses, at most ``cfg.max_iter`` steps.

    Args:
        poses: (N, 8) float64 Sim(3) storage of T_WC (device of ``data``).
        data: the keyframes' anchored depths, confidences and rays.
        edges: directed edges (only those with correspondences).
        fixed: keyframe indices held fixed (the gauge; see `graph.gauge_keyframes`).
        cfg: σ's, Huber threshold, iterations, tolerances.
        fix_scale: hold every keyframe's scale where it is (the σ component of each update is 0), so the solve
            is over SE(3): for metric depth, whose keyframes must all keep scale 1.

    Returns:
        GraphSolution; a non-factorising system is a status, not an exception.
    """
    N = poses.shape[0]
    fixed = sorted(set(fixed))
    T = Sim3(poses.clone())
    if not edges or len(fixed) == N:
        return GraphSolution(T.data, NO_EDGES if not edges else OK, 0, 0.0, 0.0, tuple(fixed), 0)
    problem = Problem(edges, data, cfg)
    System = DeviceSystem if solves_on_device(cfg, poses.device) else HostSystem
    system = None  # built at the first step, for the edge order the linearisation returns
    status, iterations, initial, previous, cost_known = OK, 0, None, None, False
    for _ in range(cfg.max_iter + 1):
        i, j, M, v, cost = problem.linearise(T)
        cost, cost_known = float(cost), True  # one host read per iteration: the convergence test needs it
        if initial is None:
            initial = cost
        if previous is not None:
            T_prev, cost_prev = previous
            if not cost <= cost_prev:  # the step made things worse (or non-finite): keep the last iterate
                T, cost = T_prev, cost_prev
                iterations -= 1
                break
            if cost_prev - cost <= cfg.cost_tol * cost_prev:  # converged: the step changed the cost by little
                break
        if iterations == cfg.max_iter:
            break
        if system is None:
            system = System(i, j, N, fixed, cfg, fix_scale)
        step = system.step(M, v, T)
        if step.all_held:  # no free keyframe is constrained: nothing to solve
            break
        if not step.ok:
            status = SINGULAR
            log.warning("backend: the normal equations of %d keyframes did not factorise; poses kept", N)
            break
        assert step.delta is not None  # None only with all_held, which ended the loop above
        previous = (T, cost)
        T, cost_known = T.retr(step.delta), False
        iterations += 1
        if step.norm < cfg.step_tol:
            break
    final = cost if cost_known else problem.cost(T)
    if system is not None:
        fixed = system.fixed_keyframes()
    return GraphSolution(T.data, status, iterations, initial if initial is not None else final, final,
                         tuple(fixed), problem.correspondences)
