"""Predictors: the front ends that produce pointmaps (see `base.Predictor`)."""

from __future__ import annotations

import torch

from ..config import Config
from ..errors import ConfigError
from ..types import Pointmap
from .base import Predictor


def make_predictor(cfg: Config, device: torch.device) -> Predictor:
    """Build the predictor named by ``cfg.model.name``.

    Raises:
        ConfigError: the named front end is not available in this version.
    """
    if cfg.model.name == "sensor":
        from .sensor import SensorPredictor

        return SensorPredictor(device, depth_max=cfg.icp.depth_max)
    if cfg.model.name == "oracle":
        from .oracle import OraclePredictor

        return OraclePredictor(cfg.oracle, device)
    if cfg.model.name == "pow3r":
        from .pow3r_predictor import Pow3rPredictor

        return Pow3rPredictor.from_config(cfg.model, device)
    raise ConfigError(
        f"--model {cfg.model.name}: this front end is not available in this version of pow3rmap "
        "(use --model sensor or oracle; see the README's 'Not yet available' list)"
    )


__all__ = ["Pointmap", "Predictor", "make_predictor"]
