"""The backend settings whose configured value is ``auto`` (or unset), resolved against the front end and device.

One pure function, `resolve_settings`: the ``backend`` section and what the front end declares of itself
(`tracking.protocols.PairSource`: ``solve_policy``, ``metric_depth``, ``pixel_stride``, ``correspondences``)
and the solve's device in, the values a run uses out. The backend keeps them (`Backend.resolved`) so that a
run's summary can say what ``auto`` became.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from ..config import BackendConfig
from ..errors import ConfigError
from .solver import solves_on_device


@dataclass(frozen=True)
class ResolvedSettings:
    """What the backend runs with.

    Attributes:
        mode: ``single``, ``deferred`` or ``thread`` (``backend.mode``; auto = deferred on a CPU when the front end's
            keyframe work may run beside its tracking, else single).
        solve: ``every_keyframe`` or ``on_loop`` (``backend.solve``; auto = the front end's ``solve_policy``).
        scale: ``fixed`` (SE(3), every scale held) or ``free`` (Sim(3)) (``backend.scale``; auto = fixed for
            metric depth).
        pixel_stride: correspondences on every n-th pixel row and column (``backend.pixel_stride``; unset = the
            front end's).
        max_correspondences: correspondences kept per edge direction, None = all (``backend.max_correspondences``;
            unset = the front end's; 0 = all).
        solve_on: ``host`` or ``device``: where a solve assembles and factorises its system (``backend.solve_on``;
            auto = device on CUDA).
    """

    mode: str
    solve: str
    scale: str
    pixel_stride: int
    max_correspondences: int | None
    solve_on: str

    @property
    def every_keyframe(self) -> bool:
        return self.solve == "every_keyframe"

    @property
    def fix_scale(self) -> bool:
        return self.scale == "fixed"

    def as_dict(self) -> dict:
        """Setting name → resolved value (JSON-serialisable: str, int or None)."""
        return asdict(self)


def resolve_settings(cfg: BackendConfig, *, solve_policy: str, metric_depth: bool, pixel_stride: int,
                     correspondences: int | None, concurrent: bool, device: torch.device) -> ResolvedSettings:
    """The ``backend`` section's ``auto`` and unset values resolved; no side effects.

    Args:
        cfg: the ``backend`` section.
        solve_policy, metric_depth, pixel_stride, correspondences, concurrent: what the front end declares
            (`tracking.protocols.PairSource`; ``concurrent`` is its ``concurrent_backend``).
        device: where the solves run.

    Raises:
        ConfigError: ``mode: deferred`` with a front end whose keyframe work cannot run beside its tracking.
    """
    if cfg.mode == "deferred" and not concurrent:
        raise ConfigError("backend.mode deferred needs a front end whose keyframe work runs without the network and "
                          "whose tracking reads no keyframe's world pose (the sensor front end with icp.target "
                          "keyframe); use single or thread")
    # auto: the two cores of a CPU are what deferred work is for (measured there); CUDA runs keep single until a GPU
    # measurement says otherwise.
    mode = ("deferred" if concurrent and device.type == "cpu" else "single") if cfg.mode == "auto" else cfg.mode
    solve = solve_policy if cfg.solve == "auto" else cfg.solve
    fixed = metric_depth if cfg.scale == "auto" else cfg.scale == "fixed"
    stride = cfg.pixel_stride if cfg.pixel_stride is not None else pixel_stride
    budget = cfg.max_correspondences if cfg.max_correspondences is not None else correspondences
    return ResolvedSettings(mode=mode, solve=solve, scale="fixed" if fixed else "free", pixel_stride=stride,
                            max_correspondences=budget or None,  # 0: every correspondence
                            solve_on="device" if solves_on_device(cfg, device) else "host")
