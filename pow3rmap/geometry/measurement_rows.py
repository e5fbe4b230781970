"""Robustly weighted Jacobian rows of the calibrated measurement (u, v, log z), stored compactly.

The tracker (frame → keyframe) and the backend (keyframe ↔ keyframe) solve for Sim(3) poses from
the same measurement; both write only the structurally non-zero entries of each row (docs/design.md §Geometry formulas)
into a float64 buffer E whose Gram matrix EᵀE, mapped by `entry_selection_matrix`, gives [H, g].
Every function is elementwise over trailing dimensions: E may be (3, 6, n) or (3, 6, edges, n).
"""

from __future__ import annotations

import torch
from torch import Tensor

# Layout of the float64 matrix E (3, 6, n): for residual row r (u, v, log z) and pixel p,
# E[r, :, p] holds that row's non-zero Jacobian entries (robustly weighted), then b = s'·r.
# XI_OF_ENTRY[r][j] is the tangent index (τx τy τz ωx ωy ωz σ = 0..6) of entry j, 7 for b, and
# None for the unused slot of the log z row.
XI_OF_ENTRY = (
    (0, 2, 3, 4, 5, 7),  # u: τx, τz, ωx, ωy, ωz, b
    (1, 2, 3, 4, 5, 7),  # v: τy, τz, ωx, ωy, ωz, b
    (2, 3, 4, 6, None, 7),  # log z: τz, ωx, ωy, σ, -, b
)


def entry_selection_matrix(device: torch.device) -> Tensor:
    """(3, 6, 8) float64 0/1 matrix mapping the entries of E to [ξ (7), b], by fill kernels only."""
    S = torch.zeros(3, 6, 8, dtype=torch.float64, device=device)
    for r, row in enumerate(XI_OF_ENTRY):
        for j, xi in enumerate(row):
            if xi is not None:
                S[r, j, xi] = 1.0
    return S


def write_weighted_jacobian(E: Tensor, geometry: Tensor, s: Tensor) -> None:
    """Write s'·∂(u, v, log z)/∂ξ for a LEFT Sim3 perturbation ξ = [τ, ω, σ] into E (3, 6, n) float64.

    Rows of docs/design.md §Geometry formulas (= project_log_depth_jacobian_left_sim3) with x̄ = x/z, ȳ = y/z:
    u: [fx/z, 0, −fx·x̄/z, −fx·x̄ȳ, fx(1+x̄²), −fx·ȳ, 0], v: [0, fy/z, −fy·ȳ/z, −fy(1+ȳ²), fy·x̄ȳ, fy·x̄, 0],
    log z: [0, 0, 1/z, ȳ, −x̄, 0, 1]. Each weighted by its row's robust sqrt-information. Only the
    non-zero entries are stored, in the order of `XI_OF_ENTRY`.
    geometry (3, n) = (x̄, ȳ, 1/z), s (3, n) = (s'_u·fx, s'_v·fy, s'_z).

    Each entry is computed in the inputs' dtype exactly as ``−su * xb * inv_z`` etc. (same operands,
    same order) and only widened to float64 on the store, so E holds the values the stacked float32
    Jacobian held (and the float64 products of two float32 values in the Gram matrix are exact).
    """
    xb, yb, inv_z = geometry
    su, sv, sz = s
    nsu, nsv = -su, -sv
    xy = xb * yb
    Eu, Ev, Ez = E
    torch.mul(s, inv_z, out=E[:, 0])  # τx (u), τy (v), τz (log z)
    torch.mul(nsu * xb, inv_z, out=Eu[1])  # τz
    torch.mul(nsu, xy, out=Eu[2])  # ωx
    torch.mul(su, 1.0 + xb * xb, out=Eu[3])  # ωy
    torch.mul(nsu, yb, out=Eu[4])  # ωz
    torch.mul(nsv * yb, inv_z, out=Ev[1])  # τz
    torch.mul(nsv, 1.0 + yb * yb, out=Ev[2])  # ωx
    torch.mul(sv, xy, out=Ev[3])  # ωy
    torch.mul(sv, xb, out=Ev[4])  # ωz
    torch.mul(sz, yb, out=Ez[1])  # ωx
    torch.mul(-sz, xb, out=Ez[2])  # ωy
    Ez[3] = sz  # σ: scale leaves u, v unchanged and shifts log z by σ
