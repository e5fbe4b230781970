"""``pow3rmap fit-codebook``: fit the PCA whitening and k-means visual words of an ASMK codebook.

Training-free, as the paper refits MASt3R's retrieval head to Pow3R: local features are extracted from
the frames of one or more sequences (RootSIFT, or tokens of an unconditioned Pow3R encoder pass), the
PCA whitening is fitted by an SVD of a seeded subsample, and ``--size`` centroids by faiss k-means
(seeded) on the whitened features that retrieval will see at run time (for tokens: the top
``retrieval.max_features`` by whitened norm). The codebook is written atomically; any error is one line,
exit 2, and nothing is written.
"""

from __future__ import annotations

import datetime
import logging
from pathlib import Path

import numpy as np

from .codebook import SIFT_DIM, Codebook
from .features import SIFT, TOKENS, extract_sift, token_features

log = logging.getLogger(__name__)

DEFAULT_SIZE = {"sift": 1024, "tokens": 16384}  # tokens: the paper's 16384 words
DEFAULT_PCA_DIM = 128
PCA_SAMPLES = 200_000  # rows of the seeded subsample the whitening is fitted on
KMEANS_ITERATIONS = 20
_WHITENING_REGULARISER = 1e-6  # relative to the largest eigenvalue: keeps null directions finite


def fit_codebook_file(cfg, seqs: list[str], out: str | Path, features: str = "sift", size: int | None = None,
                      max_features: int | None = None, pca_dim: int | None = None, seed: int = 0) -> Codebook:
    """The ``fit-codebook`` sub-command: fit on every frame of ``seqs`` and write the codebook to ``out``.

    ``cfg`` is the resolved `Config` (its ``data`` section opens the sequences; ``model`` and ``runtime``
    build the predictor for ``features='tokens'``). None for ``size``, ``max_features`` or ``pca_dim``:
    the defaults (`DEFAULT_SIZE`, ``retrieval.max_features``, `DEFAULT_PCA_DIM`). Returns the codebook
    written; any error is a `Pow3rmapError` and nothing is written.
    """
    from ..device import resolve_device
    from ..errors import Pow3rmapError
    from ..io.datasets import open_sequence

    size = DEFAULT_SIZE[features] if size is None else size
    max_features = cfg.retrieval.max_features if max_features is None else max_features
    pca_dim = DEFAULT_PCA_DIM if pca_dim is None else pca_dim
    if size < 1 or max_features < 1:
        raise Pow3rmapError("--size and --max-features must be >= 1")
    if pca_dim < 32 or pca_dim % 32:
        raise Pow3rmapError(f"--pca-dim {pca_dim}: must be a positive multiple of 32 (binary residuals are packed "
                            "in 32-bit words)")
    out = _checked_output(Path(out))

    d = cfg.data
    sequences = [open_sequence(path, format=d.format, calib=d.calib, stride=d.stride, max_frames=d.max_frames,
                               long_side=d.long_side, multiple=d.multiple) for path in seqs]
    predictor = None
    if features == "tokens":
        from ..models.pow3r_predictor import Pow3rPredictor

        predictor = Pow3rPredictor.from_config(cfg.model, resolve_device(cfg.runtime.device))
    codebook = fit_codebook(sequences, features, size, max_features=max_features, pca_dim=pca_dim,
                            seed=seed, predictor=predictor)
    codebook.provenance.update({"stride": str(d.stride), "max_frames": str(d.max_frames), "long_side": str(d.long_side)})
    if predictor is not None:
        codebook.provenance["checkpoint"] = Path(cfg.model.checkpoint).name
    codebook.save(out)
    return codebook


def fit_codebook(sequences, features: str, size: int, *, max_features: int, pca_dim: int = DEFAULT_PCA_DIM,
                 seed: int = 0, predictor=None) -> Codebook:
    """Fit a codebook on every frame of ``sequences`` (`pow3rmap.io.datasets.Sequence` objects).

    Args:
        features: ``'sift'`` or ``'tokens'`` (the latter needs ``predictor``, a `Pow3rPredictor`).
        size: number of visual words; there must be at least that many descriptors.
        max_features: features kept per frame, as retrieval keeps at run time.
        pca_dim: whitened dimension d (a multiple of 32; at most the input dimension).
        seed: seeds the PCA subsample and k-means.

    Raises:
        Pow3rmapError: fewer descriptors than needed (one line, saying how many there are).
    """
    from ..errors import Pow3rmapError

    frames = 0
    per_frame: list[np.ndarray] = []
    for sequence in sequences:
        for frame in sequence:
            frames += 1
            if features == "sift":
                per_frame.append(extract_sift(frame, max_features).descriptors)
            else:
                tokens = predictor.retrieval_tokens(frame)
                per_frame.append(tokens.detach().to("cpu").half().numpy())  # float16: ~1.5 MB per frame
            log.info("fit-codebook: %s frame %d: %d descriptors", sequence.path.name, frame.index, len(per_frame[-1]))
    raw = np.concatenate(per_frame).astype(np.float32) if per_frame else np.zeros((0, SIFT_DIM), np.float32)
    in_dim = raw.shape[1]
    out_dim = min(pca_dim, (in_dim // 32) * 32)
    if len(raw) <= out_dim:
        raise Pow3rmapError(f"{len(raw)} descriptors from {frames} frames are too few to fit a {out_dim}-dim "
                            "PCA whitening; use more frames")
    mean, projection = fit_whitening(raw, out_dim, seed)
    kind = SIFT if features == "sift" else TOKENS
    provisional = Codebook(kind, mean, projection, np.zeros((1, out_dim), np.float32))
    if features == "sift":
        whitened = provisional.whiten(raw)
    else:  # keep, per frame, the tokens retrieval will keep: top max_features by whitened norm
        whitened = np.concatenate([token_features(t.astype(np.float32), provisional, max_features).descriptors
                                   for t in per_frame])
    if len(whitened) < size:
        raise Pow3rmapError(f"{len(whitened)} descriptors from {frames} frames are fewer than --size {size} "
                            "centroids; use a smaller --size or more frames")
    if len(whitened) < 39 * size:
        log.warning("fit-codebook: %d descriptors for %d centroids (k-means wants >= 39 per centroid)",
                    len(whitened), size)
    centroids = fit_kmeans(whitened, size, seed)
    provenance = {
        "sequences": ", ".join(f"{s.path.name} ({len(s)} frames, {s.format})" for s in sequences),
        "frames": str(frames),
        "descriptors": str(len(whitened)),
        "features": kind,
        "max_features": str(max_features),
        "seed": str(seed),
        "created": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "pow3rmap_version": _version(),
        "method": f"PCA whitening (SVD of <= {PCA_SAMPLES} rows) + faiss k-means ({KMEANS_ITERATIONS} iterations)",
    }
    if kind == TOKENS:
        provenance["encoder_dim"] = str(in_dim)
    return Codebook(kind, mean, projection, centroids, provenance)


def fit_whitening(x: np.ndarray, out_dim: int, seed: int, max_samples: int = PCA_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """PCA whitening of ``x`` (N, D): mean (D,) and projection (D, out_dim), from a seeded subsample.

    The projection holds the top principal directions divided by the square roots of their variances
    (plus a tiny regulariser relative to the largest), so ``(x − mean)·projection`` has unit variance per
    component; signs are fixed (largest entry of each direction positive) so a refit is reproducible.
    """
    x = np.asarray(x, dtype=np.float64)
    if len(x) > max_samples:
        x = x[np.sort(np.random.default_rng(seed).choice(len(x), max_samples, replace=False))]
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    variance = s**2 / max(len(x) - 1, 1)
    directions = vt[:out_dim]
    signs = np.sign(directions[np.arange(len(directions)), np.abs(directions).argmax(axis=1)])
    directions = directions * signs[:, None]
    scale = 1.0 / np.sqrt(variance[:out_dim] + _WHITENING_REGULARISER * variance[0])
    return mean.astype(np.float32), (directions.T * scale[None, :]).astype(np.float32)


def fit_kmeans(x: np.ndarray, size: int, seed: int, iterations: int = KMEANS_ITERATIONS) -> np.ndarray:
    """(size, d) float32 centroids of ``x`` by faiss k-means, seeded."""
    import faiss

    x = np.ascontiguousarray(x, dtype=np.float32)
    # min_points_per_centroid=1: faiss would print its own warning for thin data; fit_codebook logs one instead.
    kmeans = faiss.Kmeans(x.shape[1], int(size), niter=int(iterations), seed=int(seed), verbose=False,
                          min_points_per_centroid=1)
    kmeans.train(x)
    return np.ascontiguousarray(kmeans.centroids, dtype=np.float32)


def _checked_output(out: Path) -> Path:
    import os

    from ..errors import Pow3rmapError

    if out.is_dir():
        raise Pow3rmapError("--out must be a file, this is a folder", out)
    if not out.parent.is_dir():
        raise Pow3rmapError("the folder of --out does not exist", out.parent)
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise Pow3rmapError("the folder of --out is not writable", out.parent)
    return out


def _version() -> str:
    from ..version import __version__

    return __version__
