"""ASMK codebooks: PCA whitening + k-means visual words, in pow3rmap's own versioned ``.npz`` format.

A codebook file (``np.savez``, read with ``allow_pickle=False``) holds

==================  ===================================================================================
``format_version``  int, 1 (`FORMAT_VERSION`)
``kind``            ``'sift'`` (RootSIFT, 128-d) or ``'pow3r-tokens'`` (Pow3R encoder tokens, E-d)
``dim``             int D, the dimension of the input descriptors
``mean``            (D,) float32, the whitening mean
``projection``      (D, d) float32: whitened = L2-normalise((x − mean) · projection); d % 32 == 0
``centroids``       (k, d) float32 (float16 accepted, loaded as float32): the visual words
``prov_*``          provenance strings (sequences used, date, pow3rmap version, encoder dim, …)
==================  ===================================================================================

d must be a multiple of 32 because ASMK's binary residuals are packed into 32-bit words and the Hamming
similarity is normalised by the packed width (``sim = 1 − 2·hamming/d`` holds only then).

Every problem with a file is a `CodebookError` naming the file and the rule; `make_retrieval` loads and
checks the codebook when the run starts, so a bad codebook never surfaces mid-run.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import Pow3rmapError
from ..io.atomic import atomic_path

FORMAT_VERSION = 1
KINDS = ("sift", "pow3r-tokens")
#: Dimension of the input descriptors of each kind (tokens: the encoder's width, checked at start-up).
SIFT_DIM = 128
_REQUIRED = ("format_version", "kind", "dim", "mean", "projection", "centroids")
_PROVENANCE_PREFIX = "prov_"
_FIT_HINT = "refit it with `pow3rmap fit-codebook`"


class CodebookError(Pow3rmapError):
    """A codebook file that is missing, unreadable, malformed, or does not fit the running features."""


def default_sift_path() -> Path:
    """The SIFT codebook shipped with pow3rmap (``pow3rmap/data/codebooks/sift_default.npz``)."""
    return Path(str(resources.files("pow3rmap") / "data" / "codebooks" / "sift_default.npz"))


class Codebook:
    """PCA whitening and visual words of one descriptor kind.

    Attributes:
        kind: ``'sift'`` or ``'pow3r-tokens'``.
        dim: D, dimension of the input descriptors.
        out_dim: d, dimension after whitening (the space of the centroids).
        size: k, number of visual words.
        mean: (D,) float32; projection: (D, d) float32; centroids: (k, d) float32 (read-only arrays).
        provenance: {name: str} free-form provenance (sequences, date, version, ...).
        path: the file it was loaded from or saved to, or None.
    """

    def __init__(self, kind: str, mean: np.ndarray, projection: np.ndarray, centroids: np.ndarray,
                 provenance: Mapping[str, str] | None = None, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        if kind not in KINDS:
            raise CodebookError(f"kind {kind!r} is unknown (valid kinds: {', '.join(KINDS)})", self.path)
        mean = np.asarray(mean)
        projection = np.asarray(projection)
        centroids = np.asarray(centroids)
        if projection.ndim != 2 or mean.shape != (projection.shape[0],):
            raise CodebookError(f"mean {mean.shape} and projection {projection.shape} must have shapes (D,) and "
                                "(D, d)", self.path)
        if centroids.ndim != 2 or centroids.shape[1] != projection.shape[1] or centroids.shape[0] < 1:
            raise CodebookError(f"centroids {centroids.shape} must have shape (k >= 1, d) with d = {projection.shape[1]}"
                                " (the projection's output)", self.path)
        if projection.shape[1] % 32 or projection.shape[1] == 0:
            raise CodebookError(f"whitened dimension d = {projection.shape[1]} must be a positive multiple of 32 "
                                "(binary residuals are packed in 32-bit words)", self.path)
        if kind == "sift" and mean.shape[0] != SIFT_DIM:
            raise CodebookError(f"a sift codebook has dim {SIFT_DIM}, this one {mean.shape[0]}", self.path)
        for name, array in (("mean", mean), ("projection", projection), ("centroids", centroids)):
            if not np.issubdtype(array.dtype, np.floating) or not np.isfinite(array).all():
                raise CodebookError(f"array '{name}' must hold finite floating-point values", self.path)
        self.kind = kind
        self.mean = _frozen(mean.astype(np.float32))
        self.projection = _frozen(projection.astype(np.float32))
        self.centroids = _frozen(np.ascontiguousarray(centroids, dtype=np.float32))
        self.provenance = {str(k): str(v) for k, v in (provenance or {}).items()}

    # -- properties --------------------------------------------------------------------------------

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def out_dim(self) -> int:
        return int(self.projection.shape[1])

    @property
    def size(self) -> int:
        return int(self.centroids.shape[0])

    def __repr__(self) -> str:
        where = f", path={str(self.path)!r}" if self.path is not None else ""
        return f"Codebook(kind={self.kind!r}, dim={self.dim}, out_dim={self.out_dim}, size={self.size}{where})"

    # -- use ---------------------------------------------------------------------------------------

    def whiten(self, x: np.ndarray) -> np.ndarray:
        """(N, D) descriptors → (N, d) float32 whitened and L2-normalised ((x − mean)·projection)."""
        return l2_normalise(self.project(x))

    def project(self, x: np.ndarray) -> np.ndarray:
        """(N, D) → (N, d) float32 ``(x − mean)·projection``, before normalisation (its norm is the attention)."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"descriptors of shape {x.shape} do not fit a codebook of dim {self.dim}")
        return (x - self.mean) @ self.projection

    def check_compatible(self, kind: str, dim: int) -> None:
        """Raise `CodebookError` unless this codebook indexes features of ``kind`` with ``dim`` dimensions."""
        if kind != self.kind or int(dim) != self.dim:
            raise CodebookError(
                f"codebook of kind '{self.kind}' (dim {self.dim}) cannot index the running features, kind '{kind}' "
                f"(dim {dim}); the codebook's kind and dim must match retrieval.features - fit one with "
                f"`pow3rmap fit-codebook --features {'tokens' if kind == 'pow3r-tokens' else kind}`",
                self.path,
            )

    # -- files -------------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the codebook to ``path`` atomically (a reader sees the old file or the whole new one)."""
        path = Path(path)
        arrays = {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "kind": np.array(self.kind),
            "dim": np.array(self.dim, dtype=np.int64),
            "mean": self.mean,
            "projection": self.projection,
            "centroids": self.centroids,
        }
        for key, value in self.provenance.items():
            arrays[_PROVENANCE_PREFIX + key] = np.array(value)
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as handle:
                np.savez(handle, **arrays)
        self.path = path

    @classmethod
    def load(cls, path: str | Path) -> "Codebook":
        """Read a codebook file; every problem is a one-line `CodebookError` naming the file."""
        path = Path(path)
        if not path.exists():
            raise CodebookError(f"codebook file does not exist ({_FIT_HINT}, or set retrieval.codebook)", path)
        if not path.is_file():
            raise CodebookError("codebook path must be a file", path)
        try:
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, Mapping):  # a .npy file holds a single array
                raise CodebookError("not a codebook: a .npz archive is expected, got a single .npy array", path)
            with data:
                arrays = {name: data[name] for name in data.files}
        except CodebookError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise CodebookError(f"cannot read codebook (a .npz archive is expected: {exc})".replace("\n", " "),
                                path) from None
        missing = [name for name in _REQUIRED if name not in arrays]
        if "format_version" in missing:
            raise CodebookError(f"no 'format_version': not a pow3rmap codebook ({_FIT_HINT})", path)
        version = _scalar_int(arrays["format_version"], "format_version", path)
        if version != FORMAT_VERSION:
            raise CodebookError(f"format_version {version} is not supported (this pow3rmap reads version "
                                f"{FORMAT_VERSION}); {_FIT_HINT}", path)
        if missing:
            raise CodebookError(f"missing array(s) {', '.join(map(repr, missing))} (a codebook holds "
                                f"{', '.join(_REQUIRED)})", path)
        kind = arrays["kind"]
        if kind.ndim != 0 or kind.dtype.kind != "U":
            raise CodebookError("'kind' must be a string", path)
        dim = _scalar_int(arrays["dim"], "dim", path)
        if arrays["mean"].shape != (dim,):
            raise CodebookError(f"'mean' has shape {arrays['mean'].shape}, expected ({dim},) from 'dim'", path)
        provenance = {name[len(_PROVENANCE_PREFIX):]: str(value) for name, value in arrays.items()
                      if name.startswith(_PROVENANCE_PREFIX)}
        return cls(str(kind), arrays["mean"], arrays["projection"], arrays["centroids"], provenance, path)

    @classmethod
    def default_sift(cls) -> "Codebook":
        """The SIFT codebook shipped with pow3rmap."""
        return cls.load(default_sift_path())


def l2_normalise(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Rows of ``x`` scaled to unit L2 norm (zero rows stay zero), float32."""
    x = np.asarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(norm, eps)


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, copy=True)
    array.flags.writeable = False
    return array


def _scalar_int(array: np.ndarray, name: str, path: Path) -> int:
    if array.ndim != 0 or array.dtype.kind not in "iu":
        raise CodebookError(f"'{name}' must be an integer scalar, got {array.dtype} of shape {array.shape}", path)
    return int(array)
