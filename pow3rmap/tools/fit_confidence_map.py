#!/usr/bin/env python3
"""Fit the backend's confidence-calibration map φ (paper Eq. 7) by quantile matching, and save it.

SOURCE holds Pow3R confidences √(C_ii·C_ji) at correspondences (what φ will be applied to); TARGET holds
the confidences whose distribution φ(SOURCE) should reproduce (MASt3R-SLAM's matching confidence Q on
comparable sequences). Sample files are ``.npy`` (any shape, flattened) or ``.txt`` / ``.csv`` (numbers
separated by whitespace or commas, any number per line; lines starting with ``#`` are ignored).
Prints the sample sizes and how the gate Q > 1.5 splits the mapped source against the target.

    python -m pow3rmap.tools.fit_confidence_map pow3r_conf.npy mast3r_q.npy --out phi.txt [--knots 1024]
    python -m pow3rmap.tools.fit_confidence_map SOURCE TARGET --out pow3rmap/data/confidence_map/default.txt

Bad input: one line ``fit_confidence_map: error: <file>: <rule>`` on stderr, exit code 2, and no output
file is written.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
from pathlib import Path

import numpy as np


from pow3rmap.backend.confidence_map import (
    DEFAULT_KNOTS, ConfidenceMap, ConfidenceMapError, check_sample)

PROG = "fit_confidence_map"
_SEPARATORS = re.compile(r"[,\s]+")


def read_sample(path: str | Path, what: str) -> np.ndarray:
    """A sample file as a flat (N,) float64 array, checked by `check_sample`; ConfidenceMapError if bad."""
    path = Path(path)
    if not path.is_file():
        raise ConfidenceMapError(f"{what} file not found", path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        values = _read_npy(path, what)
    elif suffix in (".txt", ".csv"):
        values = _read_text(path, what)
    else:
        raise ConfidenceMapError(f"unknown {what} format {suffix or '(none)'!r} (expected .npy, .txt or .csv)",
                                 path)
    return check_sample(values, what, path)


def _read_npy(path: Path, what: str) -> np.ndarray:
    """A .npy array (no pickles: a sample is numbers); must have a real numeric dtype."""
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ConfidenceMapError(f"{what} is not a readable .npy array ({exc})", path) from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "biuf":
        kind = getattr(arr, "dtype", type(arr).__name__)
        raise ConfidenceMapError(f"{what} must hold real numbers, got dtype {kind}", path)
    return arr.astype(np.float64).reshape(-1)


def _read_text(path: Path, what: str) -> np.ndarray:
    """Numbers separated by whitespace or commas; '#' lines and blank lines are skipped."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (UnicodeDecodeError, OSError) as exc:
        raise ConfidenceMapError(f"{what} is not a readable text file ({exc})", path) from None
    values = []
    for no, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        for tok in _SEPARATORS.split(line):
            if not tok:
                continue  # a trailing comma
            try:
                values.append(float(tok))
            except ValueError:
                raise ConfidenceMapError(f"{what} line {no}: not a number: {tok[:40]!r}", path) from None
    return np.asarray(values, dtype=np.float64)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def provenance(source: Path, target: Path, n_src: int, n_tgt: int, knots: int) -> str:
    """The comment lines of a fitted file: what was fitted, from which files (name, size, hash)."""
    return "\n".join([
        f"fitted by tools/fit_confidence_map.py (quantile matching, {knots} knots)",
        f"source (Pow3R sqrt(C_ii*C_ji)): {source.name}, n={n_src}, sha256={_sha256(source)}",
        f"target (matching confidence Q): {target.name}, n={n_tgt}, sha256={_sha256(target)}",
    ])


def summary(phi: ConfidenceMap, src: np.ndarray, tgt: np.ndarray, gate: float) -> str:
    """How the gate splits the source before and after mapping, against the target."""
    import torch

    mapped = phi(torch.from_numpy(src)).numpy()
    above = float(np.mean(mapped > gate))
    return "\n".join([
        f"source: n={src.size}  range [{src.min():.6g}, {src.max():.6g}]  median {np.median(src):.6g}",
        f"target: n={tgt.size}  range [{tgt.min():.6g}, {tgt.max():.6g}]  median {np.median(tgt):.6g}",
        f"gate Q > {gate:g}: raw source above {np.mean(src > gate):.4f}; "
        f"mapped source above {above:.4f}, below-or-at {1 - above:.4f}; target above {np.mean(tgt > gate):.4f}",
    ])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("source", help="Pow3R confidences sqrt(C_ii*C_ji) at correspondences (.npy/.txt/.csv)")
    p.add_argument("target", help="confidences whose distribution phi should reproduce (.npy/.txt/.csv)")
    p.add_argument("--out", required=True, help="the map file to write (confidence map format v1)")
    p.add_argument("--knots", type=int, default=DEFAULT_KNOTS, help="number of knots (default %(default)s)")
    p.add_argument("--gate", type=float, default=1.5, help="the backend gate for the summary (default 1.5)")
    args = p.parse_args(argv)
    try:
        out = Path(args.out)
        if not out.parent.is_dir():
            raise ConfidenceMapError("output folder does not exist", out.parent)
        src = read_sample(args.source, "source sample")
        tgt = read_sample(args.target, "target sample")
        phi = ConfidenceMap.fit(src, tgt, knots=args.knots)
        phi.save(out, comment=provenance(Path(args.source), Path(args.target), src.size, tgt.size, args.knots))
    except ConfidenceMapError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # e.g. a read-only output folder
        print(f"{PROG}: error: {args.out}: cannot write ({exc.strerror or exc})", file=sys.stderr)
        return 2
    print(summary(phi, src, tgt, args.gate))
    print(f"wrote {out} ({phi.num_knots} knots)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
