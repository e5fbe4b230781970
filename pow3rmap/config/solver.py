"""The settings that frame-to-keyframe tracking's Sim(3) solve and the backend's global solve share: the same
residuals (reprojection and log-depth, whitened, Huber-weighted) minimised by Gauss-Newton, so the same meaning,
unit and admitted values, declared once.

`TrackingConfig` and `BackendConfig` inherit `SolverSettings` and keep their flat keys (``tracking.huber``,
``backend.huber``): each states only its own defaults (`pow3rmap.config.schema.redefault`; the base has none, so
a section that forgot one fails when it is first built), and one rule check (`pow3rmap.config.schema.Section`)
covers both. docs/design.md §Configuration says why a base and not a nested
``solver:`` section.
"""

from __future__ import annotations

from dataclasses import dataclass

from .schema import Section, doc


@dataclass(frozen=True)
class SolverSettings(Section):
    """Gauss-Newton on whitened reprojection and log-depth residuals with a Huber weight (paper Eq. 3-4 and 5-6).
    Not a section of its own but the base of the two whose solvers read these fields (a dataclass lists its
    base's fields first, so these lead both sections' listings)."""

    sigma_pixel: float = doc("Standard deviation of the reprojection residual (pixels; it divides the residual).",
                             gt=0)
    sigma_log_depth: float = doc("σ of the log-depth residual (dimensionless; it divides the residual).", gt=0)
    huber: float = doc("Huber threshold on whitened residuals (standard deviations); a residual is whitened "
                       "before it meets it, so 0 would weigh every residual to nothing.", gt=0)
    max_iter: int = doc("Gauss-Newton iterations at most; 0 = no step (the starting poses stand).", ge=0)
    step_tol: float = doc("Stop when the update's norm is below this (tangent units); 0 = never on the step size.",
                          ge=0)
    min_depth: float = doc("Points closer than this to a camera are not used (metres); the log-depth residual "
                           "needs z > 0, which holds at 0 too.", ge=0)
