"""Retrieval for loop closure and relocalisation, ASMK over local features (paper III-E; docs/backend.md §Retrieval).

`make_retrieval` builds the `Retrieval` object of a run from ``cfg.retrieval`` at start-up: it picks the
features (``auto``: Pow3R encoder tokens for the pow3r model when a token codebook is configured, as in
the paper; SIFT otherwise, with a warning for pow3r, so a fresh checkpoint runs with loop closure
before anyone has fitted a codebook), loads the codebook
(``retrieval.codebook``, or the SIFT codebook shipped with pow3rmap) and checks that it fits the
features, so that a missing or mismatched codebook is a one-line `CodebookError` before the first frame.

Usage by the backend, per new keyframe::

    features = retrieval.describe(frame)
    candidates = retrieval.query(features, exclude=recent_keyframes)   # [(keyframe index, score)]
    retrieval.add(keyframe_index, features)
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

from ..config import RetrievalConfig
from ..errors import ConfigError
from ..frames import Frame
from .codebook import SIFT_DIM, Codebook, CodebookError
from .database import RetrievalDatabase
from .features import SIFT, TOKENS, LocalFeatures, extract_sift, token_features
from .relative_pose import RelativePose, relative_pose

log = logging.getLogger(__name__)

# retrieval.min_score when it is null, per feature kind (see RetrievalConfig.min_score).
DEFAULT_MIN_SCORE = {TOKENS: 0.005, SIFT: 0.002}

__all__ = [
    "Codebook", "CodebookError", "LocalFeatures", "RelativePose", "Retrieval", "RetrievalDatabase",
    "extract_sift", "make_retrieval", "relative_pose", "token_features",
]


class Retrieval:
    """Describe frames, query and grow the keyframe database (ids = the caller's keyframe indices)."""

    def __init__(self, codebook: Codebook, *, max_features: int, k: int, min_score: float, predictor=None):
        if codebook.kind == TOKENS and not hasattr(predictor, "retrieval_tokens"):
            raise ConfigError("retrieval with pow3r-tokens features needs the pow3r model (--model pow3r) or "
                              "retrieval.features=sift")
        self.codebook = codebook
        self.kind = codebook.kind
        self.max_features = int(max_features)
        self.k = int(k)
        self.min_score = float(min_score)
        self.predictor = predictor if self.kind == TOKENS else None
        self.database = RetrievalDatabase(codebook)

    def describe(self, frame: Frame, known: LocalFeatures | None = None) -> LocalFeatures:
        """The frame's local features (SIFT on its image, or tokens of an unconditioned encoder pass).
        ``known``: SIFT of this frame computed elsewhere (the sensor tracker's, strongest first): its strongest
        ``max_features`` are used instead of extracting them again (same keypoints as a fresh extraction)."""
        if self.kind == SIFT and known is not None and known.kind == SIFT:
            n = self.max_features
            return LocalFeatures(known.descriptors[:n], known.keypoints[:n], SIFT, known.whitened,
                                 None if known.strength is None else known.strength[:n])
        if self.kind == SIFT:
            return extract_sift(frame, self.max_features)
        tokens = self.predictor.retrieval_tokens(frame)
        patch = self.predictor.model.config.patch_size
        grid = (frame.shape[0] // patch, frame.shape[1] // patch)
        return token_features(tokens, self.codebook, self.max_features, patch_size=patch,
                              grid=grid if grid[0] * grid[1] == tokens.shape[0] else None)

    def query(self, features: LocalFeatures, k: int | None = None, min_score: float | None = None,
              exclude: Iterable[int] = ()) -> list[tuple[int, float]]:
        """Up to ``k`` (default retrieval.k) keyframes scoring > ``min_score`` (default retrieval.min_score)."""
        return self.database.query(features, self.k if k is None else k,
                                   self.min_score if min_score is None else min_score, exclude)

    def add(self, keyframe_index: int, features: LocalFeatures) -> None:
        self.database.add(keyframe_index, features)

    def relative_pose(self, features_a: LocalFeatures, frame_a: Frame, features_b: LocalFeatures,
                      frame_b: Frame) -> RelativePose | None:
        """``T_ab`` from SIFT matches and b's depth (see `relative_pose`); None for tokens or on failure."""
        if self.kind != SIFT:
            return None
        return relative_pose(features_a, frame_a, features_b, frame_b)

    def __len__(self) -> int:
        return len(self.database)


def make_retrieval(cfg: RetrievalConfig, predictor, device=None) -> Retrieval | None:
    """The run's `Retrieval`, or None when ``cfg.enabled`` is false. Loads and checks the codebook now.

    Raises:
        CodebookError: token features without a codebook (fit one with ``pow3rmap fit-codebook``), an
            unreadable codebook file, or one whose kind/dimension does not fit the features.
        ConfigError: token features without the pow3r model.
    """
    del device  # the features are computed where the predictor runs; quantisation is on the CPU (faiss)
    if not cfg.enabled:
        return None
    features = cfg.features
    if features == "auto":
        has_tokens = hasattr(predictor, "retrieval_tokens")  # a network predictor (Pow3R's encoder)
        features = "tokens" if has_tokens and cfg.codebook is not None else "sift"
        if has_tokens and features == "sift":
            log.warning("retrieval uses SIFT features: no token codebook is configured (the paper retrieves on "
                        "Pow3R encoder tokens; fit one with `pow3rmap fit-codebook --features tokens` and set "
                        "retrieval.codebook)")
    if features == "tokens":
        if not hasattr(predictor, "retrieval_tokens"):
            raise ConfigError("retrieval.features=tokens needs the pow3r model (--model pow3r); use "
                              "retrieval.features=sift with this front end")
        if cfg.codebook is None:
            raise CodebookError(
                "retrieval with Pow3R encoder tokens needs a codebook fitted to them and none ships with pow3rmap: "
                "run `pow3rmap fit-codebook SEQ... --features tokens --checkpoint PTH --out FILE` and set "
                "retrieval.codebook=FILE (or use retrieval.features=sift)")
        codebook = Codebook.load(cfg.codebook)
        codebook.check_compatible(TOKENS, predictor.model.config.enc_embed_dim)
    else:
        codebook = Codebook.default_sift() if cfg.codebook is None else Codebook.load(cfg.codebook)
        codebook.check_compatible(SIFT, SIFT_DIM)
    min_score = cfg.min_score if cfg.min_score is not None else DEFAULT_MIN_SCORE[codebook.kind]
    return Retrieval(codebook, max_features=cfg.max_features, k=cfg.k, min_score=min_score, predictor=predictor)
