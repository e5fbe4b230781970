"""The predictor protocol: what the pipeline asks of a front end, whichever produces the pointmaps.

Three predictors implement it: ``sensor`` (back-projected sensor depth, no network), ``oracle``
(exact two-view pointmaps from sensor depth and ground-truth poses, an evaluation tool) and ``pow3r``
(the network). The pipeline only sees `Predictor` and `Pointmap`.
"""

from __future__ import annotations

from typing import Protocol, TypeGuard

from ..frames import Frame
from ..types import PairPrediction, Pointmap


class Predictor(Protocol):
    """A front end that turns frames into pointmaps.

    Declared capabilities (read by the pipeline, never inferred from ``name``):

    - ``two_view``: it runs two-view passes (`PairPredictor`), so frames are tracked by projective
      matching and Sim(3) (paper Sec. III-C); otherwise by ICP of the sensor depth.
    - ``needs_ground_truth``: it builds its predictions from ground-truth poses (the oracle), so frames
      without a GT pose cannot be processed.
    """

    name: str
    two_view: bool
    needs_ground_truth: bool

    def keyframe_pointmap(self, frame: Frame) -> Pointmap:
        """The canonical pointmap of a frame that starts tracking (first keyframe, re-initialisation)."""
        ...


class PairPredictor(Predictor, Protocol):
    """A predictor that also runs two-view passes (``two_view`` True)."""

    def predict_pair(self, frame: Frame, keyframe: Frame) -> PairPrediction:
        """The pass F(I^frame, I^keyframe) with the configured priors."""
        ...


def is_pair_predictor(predictor: Predictor) -> TypeGuard[PairPredictor]:
    """Does ``predictor`` run two-view passes? Its declared ``two_view`` says so (never its ``name``)."""
    return predictor.two_view
