"""ASMK database: the score formula of docs/backend.md §Retrieval on a hand-made case,
incremental == batch == the asmk package, caller ids, exclusion, k and min_score."""

import math

import numpy as np
import pytest

from pow3rmap.retrieval import Codebook, LocalFeatures, RetrievalDatabase

D = 32  # one packed 32-bit word of residual signs


def _identity_codebook(centroids):
    centroids = np.asarray(centroids, dtype=np.float32)
    d = centroids.shape[1]
    return Codebook("pow3r-tokens", np.zeros(d, np.float32), np.eye(d, dtype=np.float32), centroids)


def _features(descriptors):
    """Descriptors already in the codebook's whitened space (no further normalisation)."""
    return LocalFeatures(np.asarray(descriptors, dtype=np.float32), None, "pow3r-tokens", whitened=True)


def _hand_made():
    """5 words c_w = 2 e_w. Image A: x1 = c0 + 0.1 s1, x2 = c1 + 0.05 s2. Image B: x3 = c3 − 0.1 s1."""
    e = np.eye(D, dtype=np.float32)
    centroids = 2.0 * e[:5]
    s1 = np.ones(D, np.float32)
    s1[1] = -1.0
    s2 = s1.copy()
    s2[2:8] = -1.0  # s2 differs from s1 on coordinates 2..7; s2[0] = +1, s2[1] = -1
    a = [centroids[0] + 0.1 * s1, centroids[1] + 0.05 * s2]
    b = [centroids[3] - 0.1 * s1]
    return _identity_codebook(centroids), _features(a), _features(b)


def test_hand_made_scores_follow_the_spec_formula():
    """Query = image A itself, query multiple assignment 5 = all 5 words, database assignment 1.

    A is stored under words {0, 1}; the query uses all 5 words, so |W_A| = 2 and |W_q| = 5.
    Word 0: database bits sign(0.1 s1); query residual x1 + x2 − 2 c0 = 0.1 s1 + 0.05 s2 + 2 e1 − 2 e0 has the
    bits of s1 except coordinate 0 (now 0) and 1 (now 1): Hamming 2, sim = 1 − 2·2/32 = 0.875.
    Word 1: database bits sign(s2); query residual 0.1 s1 + 0.05 s2 + 2 e0 − 2 e1 has the bits of s1 (coordinate
    0 stays 1, 1 stays 0), which differ from s2 on coordinates 2..7: Hamming 6, sim = 1 − 2·6/32 = 0.625.
    score(A) = (0.875³ + 0.625³) / sqrt(2) / sqrt(5).
    B is stored under word 3 with bits sign(−s1) = only coordinate 1 set; the query's word-3 residual
    0.1 s1 + 0.05 s2 + 2 e0 + 2 e1 − 4 e3 has every bit set but coordinate 3: Hamming 30, sim = −0.875 < 0,
    dropped by the similarity threshold 0: score(B) = 0, so B is never returned (scores must be > min_score).
    """
    codebook, a, b = _hand_made()
    db = RetrievalDatabase(codebook)
    db.add(7, a)
    db.add(3, b)
    expected = (0.875**3 + 0.625**3) / math.sqrt(2) / math.sqrt(5)
    scores = db.scores(a)
    assert scores[7] == pytest.approx(expected, abs=1e-6)
    assert scores[3] == 0.0
    assert db.query(a, k=3, min_score=0.0) == [(7, pytest.approx(expected, abs=1e-6))]
    assert db.query(a, k=3, min_score=expected + 1e-6) == []


def test_self_score_is_one_with_equal_assignments():
    """With the same (single) assignment for query and database, an image's own words and residual signs
    are identical: each shared word scores 1, so s = |W| / sqrt(|W|·|W|) = 1."""
    rng = np.random.default_rng(0)
    codebook = _identity_codebook(rng.normal(size=(64, D)))
    images = {i: _features(rng.normal(size=(30, D))) for i in range(4)}
    db = RetrievalDatabase(codebook, query_assignment=1)
    for i, f in images.items():
        db.add(i, f)
    for i, f in images.items():
        best = db.query(f, k=4, min_score=0.0)
        assert best[0] == (i, pytest.approx(1.0, abs=1e-6))
        assert all(score < 1.0 - 1e-3 for _, score in best[1:])


def _random_setup(seed=0, images=6, words=32, dim=64):
    rng = np.random.default_rng(seed)
    centroids = rng.normal(size=(words, dim)).astype(np.float32)
    codebook = _identity_codebook(centroids)
    ids = [3, 10, 11, 40, 41, 100][:images]  # caller ids: gaps, not from 0
    feats = {}
    for i in ids:  # descriptors near a random subset of the words, so images share words
        chosen = rng.choice(words, 12)
        feats[i] = _features(centroids[chosen] + 0.5 * rng.normal(size=(12, dim)))
    return codebook, ids, feats


def test_incremental_equals_batch_equals_asmk_package():
    from asmk import ASMKMethod
    from asmk import codebook as asmk_codebook
    from asmk import index as asmk_index

    codebook, ids, feats = _random_setup()
    incremental = RetrievalDatabase(codebook)
    for i in ids:
        incremental.add(i, feats[i])
    batch = RetrievalDatabase(codebook)
    batch.add_batch([(i, feats[i]) for i in ids])
    assert len(incremental) == len(batch) == len(ids) and incremental.ids == tuple(ids)

    # The asmk package's own batch pipeline with our parameters (docs/backend.md §Retrieval; consecutive image ids 0..n-1).
    params = {
        "index": {"gpu_id": None},
        "build_ivf": {"kernel": {"binary": True}, "ivf": {"use_idf": False},
                      "quantize": {"multiple_assignment": 1}, "aggregate": {}},
        "query_ivf": {"quantize": {"multiple_assignment": 5}, "aggregate": {},
                      "search": {"topk": None}, "similarity": {"similarity_threshold": 0.0, "alpha": 3.0}},
    }
    words = asmk_codebook.Codebook(asmk_index.FaissL2Index(), size=codebook.size)
    words.index(np.ascontiguousarray(codebook.centroids))
    method = ASMKMethod(params, {}, codebook=words)
    vecs = np.concatenate([feats[i].descriptors for i in ids])
    imids = np.concatenate([np.full(len(feats[i]), n) for n, i in enumerate(ids)])
    method = method.build_ivf(vecs, imids)
    _, _, ranks, scores = method.query_ivf(vecs, imids)

    for n, q in enumerate(ids):
        a, b = incremental.scores(feats[q]), batch.scores(feats[q])
        reference = {ids[r]: s for r, s in zip(ranks[n], scores[n])}
        for i in ids:
            assert a[i] == pytest.approx(b[i], abs=1e-6)
            assert a[i] == pytest.approx(reference[i], abs=1e-6)
        assert max(a, key=a.get) == q  # each image is its own best match


def test_exclude_k_min_score_and_empty():
    codebook, ids, feats = _random_setup(seed=1)
    db = RetrievalDatabase(codebook)
    query = feats[ids[0]]
    assert db.query(query, k=3, min_score=0.0) == []  # empty database
    for i in ids:
        db.add(i, feats[i])
    everything = db.query(query, k=len(ids), min_score=-1.0)
    assert [i for i, _ in everything][0] == ids[0]
    values = [s for _, s in everything]
    assert values == sorted(values, reverse=True)
    assert len(db.query(query, k=2, min_score=-1.0)) == 2
    threshold = values[2]
    assert all(s > threshold for _, s in db.query(query, k=10, min_score=threshold))
    assert len(db.query(query, k=10, min_score=threshold)) == 2
    excluded = {ids[0], ids[1]}
    hits = db.query(query, k=len(ids), min_score=-1.0, exclude=excluded)
    assert hits and not excluded & {i for i, _ in hits}
    assert db.query(query, k=3, min_score=0.0, exclude=ids) == []
    assert db.query(_features(np.zeros((0, 64))), k=3, min_score=0.0) == []  # a query without features


def test_ids_are_the_callers_and_unique():
    codebook, ids, feats = _random_setup(seed=2)
    db = RetrievalDatabase(codebook)
    db.add(41, feats[41])
    db.add(5, _features(np.zeros((0, 64))))  # an image without features is in the database, scoring 0
    db.add(3, feats[3])
    assert len(db) == 3 and db.ids == (41, 5, 3) and 5 in db
    assert db.scores(feats[3])[5] == 0.0
    assert db.query(feats[3], k=1, min_score=0.0)[0][0] == 3
    assert db.query(feats[41], k=1, min_score=0.0)[0][0] == 41
    with pytest.raises(ValueError, match="already"):
        db.add(41, feats[41])
    with pytest.raises(ValueError, match="already"):
        db.add_batch([(7, feats[3]), (7, feats[3])])
    assert len(db) == 3  # nothing of a refused batch went in
