"""Line-oriented text files: the one line parser behind every text format that io/ reads.

Trajectories (TUM, Open3D ``.log``, NICE-SLAM ``traj.txt``, 7-Scenes ``frame-XXXXXX.pose.txt``: see
`pow3rmap.io.trajectory`) and the dataset lists and calibration files (TUM ``rgb.txt``/``depth.txt``,
ETH3D ``calibration.txt``, 3DMatch ``camera-intrinsics.txt``: see `pow3rmap.io.datasets`) are all split
into ``(line number, tokens)`` here, so that encoding, blank lines, comments and separators are handled
one way. The caller picks the error class, so that a bad ``rgb.txt`` is a `TimestampError` and a bad
pose file a `TrajectoryError`, each naming the file and the line.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

from pow3rmap.errors import Pow3rmapError, TrajectoryError

#: ``#`` starts a comment anywhere on a line (files of numbers).
COMMENTS_TRAILING = "trailing"
#: Only a line whose first non-blank character is ``#`` is a comment: files that list file names, which
#: may themselves contain ``#``.
COMMENTS_WHOLE_LINE = "whole-line"


def read_text(path: str | Path, error: type[Pow3rmapError] = TrajectoryError, noun: str = "trajectory file") -> str:
    """A whole text file (UTF-8, optional BOM); OS and decoding errors become ``error`` naming the file.

    ``noun`` is what the file is called in the messages ("trajectory file does not exist").
    """
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise error(f"{noun} does not exist", path) from None
    except IsADirectoryError:
        raise error(f"is a directory, expected a {noun}", path) from None
    except UnicodeDecodeError as exc:
        raise error(f"not a UTF-8 text file (byte {exc.start})", path) from None
    except OSError as exc:
        raise error(f"cannot read {noun}: {exc.strerror or exc}", path) from exc


def split_token_lines(
    text: str, separators: str | None = None, comments: str | None = COMMENTS_TRAILING
) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, tokens) for each line of ``text`` that holds any token.

    Tokens are separated by runs of whitespace and of the characters in ``separators``. ``comments``:
    `COMMENTS_TRAILING`, `COMMENTS_WHOLE_LINE` or None (``#`` is an ordinary character).
    """
    if comments not in (COMMENTS_TRAILING, COMMENTS_WHOLE_LINE, None):
        raise ValueError(f"comments must be {COMMENTS_TRAILING!r}, {COMMENTS_WHOLE_LINE!r} or None, got {comments!r}")
    table = str.maketrans({c: " " for c in separators}) if separators else None
    for number, line in enumerate(text.splitlines(), 1):
        if comments == COMMENTS_TRAILING:
            line = line.split("#", 1)[0]
        elif comments == COMMENTS_WHOLE_LINE and line.lstrip().startswith("#"):
            continue
        if table is not None:
            line = line.translate(table)
        tokens = line.split()
        if tokens:
            yield number, tokens


def token_lines(
    path: str | Path,
    *,
    error: type[Pow3rmapError] = TrajectoryError,
    noun: str = "trajectory file",
    separators: str | None = None,
    comments: str | None = COMMENTS_TRAILING,
) -> Iterator[tuple[int, list[str]]]:
    """`split_token_lines` of the file at ``path``, read (eagerly) by `read_text`."""
    return split_token_lines(read_text(path, error, noun), separators, comments)


def parse_number(token: str, path: str | Path, line_number: int, what: str, error: type[Pow3rmapError]) -> float:
    """One finite float for a field named ``what`` ("timestamp", "intrinsic"), else ``error`` naming the line."""
    try:
        value = float(token)
    except ValueError:
        raise error(f"line {line_number}: cannot parse {what} {token!r} as a number", path=path) from None
    if not math.isfinite(value):
        raise error(f"line {line_number}: {what} must be finite, got {token!r}", path=path)
    return value
