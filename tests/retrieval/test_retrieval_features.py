"""Local features: RootSIFT on a real frame; Pow3R tokens kept by whitened norm (random tokens, no checkpoint)."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from pow3rmap.io.datasets import open_sequence
from pow3rmap.retrieval import Codebook, Retrieval, extract_sift, token_features
from pow3rmap.testing import BUNDLED_SAMPLE


@pytest.fixture(scope="module")
def frame():
    return open_sequence(BUNDLED_SAMPLE, max_frames=1)[0]


def test_sift_is_rootsift_strongest_first(frame):
    f = extract_sift(frame, 200)
    assert f.kind == "sift" and not f.whitened
    assert 100 < len(f) <= 200
    assert f.descriptors.shape == (len(f), 128) and f.descriptors.dtype == np.float32
    assert f.keypoints.shape == (len(f), 2) and f.keypoints.dtype == np.float32
    h, w = frame.shape
    assert (f.keypoints[:, 0] >= 0).all() and (f.keypoints[:, 0] <= w - 1).all()
    assert (f.keypoints[:, 1] >= 0).all() and (f.keypoints[:, 1] <= h - 1).all()
    assert (f.descriptors >= 0).all()  # square roots of L1-normalised histograms
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert np.allclose((f.descriptors**2).sum(1), 1.0, atol=1e-5)
    assert (np.diff(f.strength) <= 0).all()
    fewer = extract_sift(frame, 20)
    assert len(fewer) == 20 and np.allclose(fewer.strength, f.strength[:20])  # the same strongest (ties aside)


def _token_codebook(E=48, d=32, seed=0):
    rng = np.random.default_rng(seed)
    return Codebook("pow3r-tokens", rng.normal(size=E).astype(np.float32),
                    rng.normal(size=(E, d)).astype(np.float32), rng.normal(size=(8, d)).astype(np.float32))


def test_tokens_keep_the_top_by_whitened_norm():
    cb = _token_codebook()
    tokens = torch.randn(6 * 8, 48, generator=torch.Generator().manual_seed(0))
    f = token_features(tokens, cb, max_features=10, grid=(6, 8), patch_size=16)
    projected = (tokens.numpy() - cb.mean) @ cb.projection
    attention = np.linalg.norm(projected, axis=1)
    top = np.argsort(-attention)[:10]
    assert f.kind == "pow3r-tokens" and f.whitened and len(f) == 10
    assert np.allclose(f.strength, attention[top], rtol=1e-5)
    assert np.allclose(f.descriptors, projected[top] / attention[top, None], atol=1e-5)
    rows, cols = np.divmod(top, 8)
    assert np.allclose(f.keypoints, np.stack([cols * 16 + 7.5, rows * 16 + 7.5], axis=1))
    assert token_features(tokens, cb, max_features=10).keypoints is None
    raw = token_features(tokens.numpy(), None, max_features=5)  # while fitting: raw tokens by raw norm
    raw_top = np.argsort(-np.linalg.norm(tokens.numpy(), axis=1))[:5]
    assert not raw.whitened and np.allclose(raw.descriptors, tokens.numpy()[raw_top])


def test_retrieval_with_token_features_from_a_predictor(frame):
    """Retrieval.describe asks the predictor for encoder tokens; tokens give no relative pose."""
    cb = _token_codebook()
    h, w = frame.shape
    grid = (h // 16, w // 16)
    generator = torch.Generator().manual_seed(1)
    tokens = torch.randn(grid[0] * grid[1], 48, generator=generator)
    predictor = SimpleNamespace(retrieval_tokens=lambda f: tokens,
                                model=SimpleNamespace(config=SimpleNamespace(patch_size=16)))
    retrieval = Retrieval(cb, max_features=30, k=2, min_score=0.0, predictor=predictor)
    features = retrieval.describe(frame)
    assert len(features) == 30 and features.keypoints is not None
    retrieval.add(12, features)
    assert retrieval.query(features)[0][0] == 12 and len(retrieval) == 1
    assert retrieval.relative_pose(features, frame, features, frame) is None
