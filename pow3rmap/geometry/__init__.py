"""Geometry: pure functions on tensors. The project's conventions are written here once.

Conventions
-----------
- Frames and poses: ``T_AB`` maps coordinates expressed in frame B into frame A
  (``x_A = T_AB · x_B``). Camera poses are ``T_WC`` (camera → world). Relative pose between
  keyframes i and j: ``T_ij = T_WCi⁻¹ · T_WCj`` (camera j into camera i).
- Camera axes: OpenCV — x right, y down, z forward; a point is in front of the camera iff z > 0.
- Pixels: pixel centres sit at integer coordinates ``(u, v)`` = (column, row); u ∈ [0, W-1],
  v ∈ [0, H-1]; row-major linear index ``n = v·W + u``. Intrinsics K are always given at the
  resolution of the image they are used with.
- Quaternions: Hamilton convention, stored x, y, z, w (w last); every name that holds one says so
  (``q_xyzw``).
- SE(3) storage: 7 floats ``[t (3), q_xyzw (4)]``. Sim(3) storage: 8 floats
  ``[t (3), q_xyzw (4), s (1)]``; action ``T·X = s·R·X + t``.
- Tangent vectors: SE(3) ``[τ (3), ω (3)]``, Sim(3) ``[τ (3), ω (3), σ (1)]`` with ``s = e^σ``.
- Updates are LEFT: ``T ← Exp(δ) · T``; Jacobians are with respect to a left perturbation.
- Units: metres, radians, seconds (timestamps float64).
- Open3D's ``extrinsic`` is ``T_CW``; the conversion from our ``T_WC`` lives in one function,
  ``pow3rmap.geometry.lie.open3d_extrinsic``.

Glossary
--------
``X``: pointmap (…, H, W, 3) in some camera frame; ``C``: per-pixel confidence (…, H, W);
``K``: 3×3 intrinsics; ``idx_f2k``: for each frame pixel, the linear index of its matched keyframe pixel.
"""
