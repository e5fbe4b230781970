"""The confidence-calibration map φ of the paper's Eq. 7 (Sec. III-E, "Backend").

The backend weights a correspondence (m, n) between keyframes i and j by

    w_mn = Q_mn · C̃_i,m · C̃_j,n,    Q_mn = φ(√(C_ii,m · C_ji,n)),

and discards it unless Q_mn > 1.5, MASt3R-SLAM's matching-confidence gate. Pow3R has no matching head,
so φ turns Pow3R's confidences (≥ 1, from 1 + exp(x)) into numbers distributed like MASt3R-SLAM's
matching confidence; the gate then keeps its meaning without re-tuning. φ is a monotone
piecewise-linear map with 1024 knots, fitted once by quantile matching (`ConfidenceMap.fit`,
``pow3rmap/tools/fit_confidence_map.py``) and shipped as a text file (`ConfidenceMap.default`).

File format (``# pow3rmap confidence map v1``): the header line, further ``#`` comment lines, then one
line ``knot_in knot_out`` per knot, floats written with ``repr`` so that a save/load round trip is
exact.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from pow3rmap.errors import Pow3rmapError
from pow3rmap.io.atomic import atomic_path

HEADER = "# pow3rmap confidence map v1"
_HEADER_PREFIX = "# pow3rmap confidence map v"
VERSION = 1
DEFAULT_KNOTS = 1024
DEFAULT_RESOURCE = "data/confidence_map/default.txt"


class ConfidenceMapError(Pow3rmapError):
    """A confidence-map file or a fitting sample that breaks a rule (format, monotonicity, finiteness)."""


@dataclass(frozen=True, eq=False)
class ConfidenceMap:
    """φ: a monotone piecewise-linear map given by its knots, constant outside the knot range.

    knots_in:  (K,) float64, strictly increasing, K ≥ 2 (1024 for the maps pow3rmap writes).
    knots_out: (K,) float64, non-decreasing (φ is monotone, so the gate Q > 1.5 is a threshold on the
               Pow3R confidence too).

    The arrays are stored as read-only float64 copies. Calling the map evaluates it on a torch tensor;
    the knot tensors are uploaded once per (device, dtype) and cached on the instance.
    """

    knots_in: np.ndarray
    knots_out: np.ndarray
    # (device, dtype) -> (knots_in, knots_out, slopes) tensors; a cache, not part of the value.
    _tensors: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        xs = np.array(self.knots_in, dtype=np.float64)  # copies: callers' arrays stay theirs
        ys = np.array(self.knots_out, dtype=np.float64)
        bad = _first_violation(xs, ys)
        if bad is not None:
            raise ConfidenceMapError(f"invalid confidence map: {bad[1]}")
        xs.flags.writeable = False
        ys.flags.writeable = False
        object.__setattr__(self, "knots_in", xs)
        object.__setattr__(self, "knots_out", ys)

    @property
    def num_knots(self) -> int:
        """K, the number of knots."""
        return int(self.knots_in.shape[0])

    def __call__(self, c: torch.Tensor) -> torch.Tensor:
        """φ(c) for a floating-point tensor of any shape; same shape, dtype and device as ``c``.

        Linear between knots, clamped to knots_out[0] / knots_out[-1] outside [knots_in[0],
        knots_in[-1]]. NaN maps to NaN (it survives the clamp and the lerp). No host-device
        synchronisation: searchsorted, gathers and element-wise arithmetic only. Half-precision input is
        evaluated in float32 (searchsorted and the knot resolution need it) and cast back.
        """
        if not torch.is_floating_point(c):
            raise TypeError(f"ConfidenceMap expects a floating-point tensor, got {c.dtype}")
        work = c if c.dtype in (torch.float32, torch.float64) else c.float()
        xs, ys, slopes = self._knot_tensors(work.device, work.dtype)
        flat = work.reshape(-1).clamp(xs[0], xs[-1])
        # Segment index s with xs[s] <= c < xs[s+1]; the last segment also takes c == xs[-1].
        seg = (torch.searchsorted(xs, flat, right=True) - 1).clamp_(0, xs.shape[0] - 2)
        x0 = xs[seg]
        # y0 + (c - x0) * slope, with the slope precomputed in float64: for the identity the slope is
        # exactly 1 and c - x0 is exact (Sterbenz), so φ(c) == c to the last bit.
        out = ys[seg] + (flat - x0) * slopes[seg]
        return out.reshape(c.shape).to(c.dtype)

    def _knot_tensors(self, device: torch.device, dtype: torch.dtype):
        """(knots_in, knots_out, slopes) as tensors on ``device`` in ``dtype``: (K,), (K,), (K-1,)."""
        key = (torch.device(device), dtype)
        cached = self._tensors.get(key)
        if cached is None:
            slopes = np.diff(self.knots_out) / np.diff(self.knots_in)  # knots_in strictly increasing: no 0/0
            # np.array: a writable copy (torch warns on the read-only knot arrays); cast after upload.
            cached = tuple(torch.from_numpy(np.array(a)).to(device=device, dtype=dtype)
                           for a in (self.knots_in, self.knots_out, slopes))
            self._tensors[key] = cached
        return cached

    # -- construction --------------------------------------------------------------------------------

    @classmethod
    def identity(cls, lo: float = 0.0, hi: float = 1e4, knots: int = DEFAULT_KNOTS) -> ConfidenceMap:
        """φ(c) = c on [lo, hi] (clamped outside), with ``knots`` knots.

        A piecewise-linear identity is exact for any knot placement; the spacing only matters for files
        that are later edited or refitted, so it is geometric above 1 (fine where Pow3R confidences
        live, 1..10) with one knot at ``lo`` when lo ≤ 0, geometric over [lo, hi] when lo > 0.
        """
        lo, hi, knots = float(lo), float(hi), int(knots)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ConfidenceMapError(f"identity map needs finite lo < hi, got lo={lo!r}, hi={hi!r}")
        if knots < 2:
            raise ConfidenceMapError(f"identity map needs at least 2 knots, got {knots}")
        if lo > 0:
            xs = np.geomspace(lo, hi, knots)
        elif hi > 1 and knots >= 3:
            xs = np.concatenate([[lo], np.geomspace(1.0, hi, knots - 1)])
        else:
            xs = np.linspace(lo, hi, knots)
        xs[0], xs[-1] = lo, hi  # geomspace's end points can be off by an ulp
        return cls(xs, xs.copy())

    @classmethod
    def fit(cls, source: np.ndarray, target: np.ndarray, knots: int = DEFAULT_KNOTS) -> ConfidenceMap:
        """Quantile matching: φ maps the source sample's distribution onto the target sample's.

        source: any shape, flattened: the inputs φ will see (Pow3R's √(C_ii·C_ji) at correspondences).
        target: any shape, flattened: the values whose distribution φ(source) should reproduce
                (MASt3R-SLAM's matching confidence Q).

        knots_in / knots_out are the two samples' quantiles (linear interpolation, NumPy's default) at
        ``knots`` evenly spaced probabilities 0..1. Ties rule: where the source has a point mass, several
        input quantiles coincide; each run of equal knots_in becomes one knot whose knots_out is the
        mean of the run's target quantiles (deterministic, and monotone since the runs are ordered).
        The map is then padded back to ``knots`` knots by inserting points *on* its own segments
        (spread over the segments in proportion to their input width), so the function is unchanged
        and every fitted file has the same number of knots.
        """
        knots = int(knots)
        if knots < 2:
            raise ConfidenceMapError(f"a fitted map needs at least 2 knots, got {knots}")
        src = check_sample(source, "source sample")
        tgt = check_sample(target, "target sample")
        probs = np.linspace(0.0, 1.0, knots)
        # Quantile interpolation can be non-monotone by an ulp; a running max makes the ties exact.
        xs = np.maximum.accumulate(np.quantile(src, probs))
        ys = np.maximum.accumulate(np.quantile(tgt, probs))
        xs, ys = _merge_ties(xs, ys)
        xs, ys = _pad_knots(xs, ys, knots)
        return cls(xs, ys)

    # -- files ---------------------------------------------------------------------------------------

    def save(self, path: str | Path, comment: str = "") -> None:
        """Write the map to ``path`` atomically (text, format v1); ``comment`` adds ``#`` lines."""
        path = Path(path)
        lines = [HEADER,
                 "# phi: Pow3R confidence sqrt(C_ii * C_ji) -> calibrated matching confidence Q (Eq. 7);",
                 "# piecewise linear between knots, constant outside; columns: knot_in knot_out",
                 f"# knots: {self.num_knots}"]
        lines += [f"# {line}".rstrip() for line in comment.splitlines()]
        lines += [f"{float(x)!r} {float(y)!r}" for x, y in zip(self.knots_in, self.knots_out)]
        with atomic_path(path) as tmp:
            Path(tmp).write_text("\n".join(lines) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> ConfidenceMap:
        """Read a map written by `save`; any rule broken raises ConfidenceMapError naming the file."""
        path = Path(path)
        lines = _read_lines(path)
        _check_header(lines, path)
        xs, ys, line_nos = _parse_knots(lines, path)
        if len(xs) < 2:
            raise ConfidenceMapError(f"needs at least 2 knot lines, found {len(xs)}", path)
        x, y = np.array(xs), np.array(ys)
        bad = _first_violation(x, y)
        if bad is not None:
            index, rule = bad
            where = f"line {line_nos[index]}: " if index is not None else ""
            raise ConfidenceMapError(f"{where}{rule}", path)
        return cls(x, y)

    @classmethod
    def default(cls) -> ConfidenceMap:
        """The shipped φ, ``pow3rmap/data/confidence_map/default.txt`` (see its README)."""
        with resources.as_file(resources.files("pow3rmap") / DEFAULT_RESOURCE) as path:
            return cls.load(path)


def check_sample(values, what: str, path: str | Path | None = None) -> np.ndarray:
    """A fitting sample as a flat (N,) float64 array; ConfidenceMapError unless finite with ≥ 2 values.

    ``what`` names the sample in messages ("source sample"); ``path``, when given, is named too.
    """
    try:
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ConfidenceMapError(f"{what} is not numeric ({exc})", path) from None
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise ConfidenceMapError(f"{what} has {bad} non-finite value(s) of {arr.size} (NaN/inf not allowed)",
                                 path)
    if arr.size < 2 or arr.min() == arr.max():
        n_distinct = int(np.unique(arr).size)
        raise ConfidenceMapError(f"{what} needs at least 2 distinct finite values, has {n_distinct} "
                                 f"({arr.size} value(s))", path)
    return arr


# -- helpers -----------------------------------------------------------------------------------------


def _first_violation(xs: np.ndarray, ys: np.ndarray) -> tuple[int | None, str] | None:
    """The first broken knot rule as (knot index or None, rule), or None when the knots are valid."""
    if xs.ndim != 1 or ys.ndim != 1 or xs.shape != ys.shape:
        return None, f"knots_in and knots_out must be 1-D of one length, got {xs.shape} and {ys.shape}"
    if xs.shape[0] < 2:
        return None, f"needs at least 2 knots, got {xs.shape[0]}"
    for name, arr in (("knot_in", xs), ("knot_out", ys)):
        nonfinite = np.flatnonzero(~np.isfinite(arr))
        if nonfinite.size:
            return int(nonfinite[0]), f"{name} is not finite ({arr[nonfinite[0]]!r})"
    dec = np.flatnonzero(np.diff(xs) <= 0)
    if dec.size:
        i = int(dec[0]) + 1
        return i, f"knot_in must be strictly increasing ({xs[i]!r} after {xs[i - 1]!r})"
    dec = np.flatnonzero(np.diff(ys) < 0)
    if dec.size:
        i = int(dec[0]) + 1
        return i, f"knot_out must be non-decreasing ({ys[i]!r} after {ys[i - 1]!r})"
    return None


def _merge_ties(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Collapse runs of equal knots_in (M,) into one knot each, knots_out = the run's mean."""
    starts = np.flatnonzero(np.concatenate([[True], np.diff(xs) > 0]))
    counts = np.diff(np.append(starts, xs.size))
    means = np.add.reduceat(ys, starts) / counts
    # A mean of a non-decreasing run lies inside it, but rounding could still dip by an ulp.
    return xs[starts], np.maximum.accumulate(means)


def _pad_knots(xs: np.ndarray, ys: np.ndarray, knots: int) -> tuple[np.ndarray, np.ndarray]:
    """Insert knots on the segments of (xs, ys) (M,) until there are ``knots``; the function is unchanged.

    The extra knots go to the segments in proportion to their input width (largest remainder, ties to
    the lower segment, so the result is deterministic) and are evenly spaced inside each.
    """
    extra = knots - xs.size
    if extra <= 0:
        return xs, ys
    widths = np.diff(xs)
    share = widths / widths.sum() * extra
    per_seg = np.floor(share).astype(np.int64)
    left = extra - int(per_seg.sum())
    order = np.argsort(-(share - per_seg), kind="stable")
    per_seg[order[:left]] += 1
    new_x, new_y = [xs[:1]], [ys[:1]]
    for s, n in enumerate(per_seg):  # once per fit, M ≤ 1024 segments: a plain loop is clearest
        t = np.arange(1, n + 1) / (n + 1)
        new_x += [xs[s] + t * widths[s], xs[s + 1:s + 2]]
        new_y += [ys[s] + t * (ys[s + 1] - ys[s]), ys[s + 1:s + 2]]
    out_x, out_y = np.concatenate(new_x), np.maximum.accumulate(np.concatenate(new_y))
    if np.any(np.diff(out_x) <= 0):
        raise ConfidenceMapError(f"source sample's distinct values are too close together to place {knots} "
                                 "strictly increasing knots (fit with fewer --knots)")
    return out_x, out_y


def _read_lines(path: Path) -> list[str]:
    """The file's lines; ConfidenceMapError when missing, unreadable or not UTF-8 text."""
    if not path.exists():
        raise ConfidenceMapError("confidence map file not found", path)
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise ConfidenceMapError("not a text file (UTF-8 expected)", path) from None
    except OSError as exc:
        raise ConfidenceMapError(f"cannot read ({exc.strerror or exc})", path) from None


def _check_header(lines: list[str], path: Path) -> None:
    """The first line must be exactly the v1 header; a known prefix with another version is named."""
    first = lines[0].strip() if lines else ""
    if first == HEADER:
        return
    if first.startswith(_HEADER_PREFIX):
        version = first[len(_HEADER_PREFIX):]
        raise ConfidenceMapError(f"unsupported confidence map version v{version} (this reader knows v{VERSION})",
                                 path)
    raise ConfidenceMapError(f"first line must be '{HEADER}', got {first[:60]!r}", path)


def _parse_knots(lines: list[str], path: Path) -> tuple[list[float], list[float], list[int]]:
    """knot_in, knot_out columns and their 1-based line numbers; blank and '#' lines are skipped."""
    xs, ys, line_nos = [], [], []
    for no, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split()
        if len(cols) != 2:
            raise ConfidenceMapError(f"line {no}: expected 2 columns 'knot_in knot_out', got {len(cols)}", path)
        try:
            x, y = float(cols[0]), float(cols[1])
        except ValueError:
            raise ConfidenceMapError(f"line {no}: not a number: {line[:60]!r}", path) from None
        xs.append(x)
        ys.append(y)
        line_nos.append(no)
    return xs, ys, line_nos
