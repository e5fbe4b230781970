"""One place for each number (issue 37): the library's comments and docstrings give the reason for a choice, not the
benchmark figure behind it; the figure lives in docs/performance.md with its machine, date and command (§Figures behind
the code). Read from the source with `tokenize` and `ast`, so nothing is imported.

The patterns look for what a benchmark figure reads like: a number of FPS, a speed-up ("2x slower"), a time or size
something took or costs ("took 16.7 ms"), two timings compared ("1.9 s instead of 3.4 s", "163 → 100 ns"), and a time,
size or distance close after "measured". Constants, thresholds and spec values ("σ = 1.5 mm", "15° per edge", "more
than 5 cm off", "30 fps") match none of them. It is a guard against the common forms, not a proof of absence."""

from __future__ import annotations

import ast
import io
import re
import tokenize

from pow3rmap.testing import REPO

PACKAGE = REPO / "pow3rmap"

# Comments of packages another change is rewriting right now, allowed until it lands: (path, the figure).
PENDING: set[tuple[str, str]] = set()

_NUMBER = r"~?\d+(?:[.,]\d+)?"
_UNIT = r"(?:ms|µs|ns|s|FPS|cm|mm|MB|GB|MiB|GiB|KiB)"
_END = r"(?![\w/²³])"
_FIGURES = [
    re.compile(_NUMBER + r"\s?FPS\b"),
    re.compile(_NUMBER + r"\s?[x×]\s+(?:faster|slower|cheaper)\b"),
    re.compile(r"\b(?:faster|slower|cheaper)\b[^.;]{0,12}\(" + _NUMBER),
    re.compile(r"\b(?:took|takes|cost|costs|ran at|runs at)\s+" + _NUMBER + r"\s?" + _UNIT + _END),
    re.compile(_NUMBER + r"\s?" + _UNIT + r"\s+(?:against|instead of|→|->|vs\.?)\s+" + _NUMBER + r"\b"),
    re.compile(_NUMBER + r"\s+(?:→|->|to)\s+" + _NUMBER + r"\s?" + _UNIT + _END),
]
_MEASURED = re.compile(r"\bmeasured\b", re.I)
_MEASURED_FIGURE = re.compile(_NUMBER + r"\s?(?:(?:→|->|to|against|instead of)\s?" + _NUMBER + r"\s?)?" + _UNIT + _END)


def _texts(source: str) -> list[tuple[int, str]]:
    """(first line, text) of every block of consecutive comment lines and every docstring."""
    out: list[tuple[int, str]] = []
    block: list[str] = []
    start = last = -2
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            if tok.start[0] != last + 1:
                if block:
                    out.append((start, " ".join(block)))
                block, start = [], tok.start[0]
            block.append(tok.string.lstrip("#").strip())
            last = tok.start[0]
    if block:
        out.append((start, " ".join(block)))
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                out.append((getattr(node, "lineno", 1), " ".join(doc.split())))
    return out


def figures(source: str) -> list[tuple[int, str]]:
    """(line, the matched text) for each benchmark figure in the comments and docstrings of ``source``."""
    hits = []
    for line, text in _texts(source):
        hits += [(line, m.group(0)) for p in _FIGURES for m in p.finditer(text)]
        for word in _MEASURED.finditer(text):
            m = _MEASURED_FIGURE.search(text[max(0, word.start() - 40):word.end() + 80])
            if m:
                hits.append((line, m.group(0)))
    return hits


def test_library_comments_quote_no_benchmark_figure():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for line, hit in figures(path.read_text(encoding="utf-8")):
            if (rel, hit) not in PENDING:
                found.append(f"pow3rmap/{rel}:{line}: {hit!r}")
    assert not found, ("benchmark figures in comments: say the reason, and put the number in docs/performance.md "
                       "§Figures behind the code with its machine, date and command:\n" + "\n".join(found))


def test_the_check_catches_figures_and_leaves_constants():
    caught = [
        "# measured on 2 cores, the pipeline ran at 0.1 FPS instead of 1.3",
        "# a (n, 6)-strided layout measured 2x slower to fill",
        "# some 40× faster there than the same filter as torch ops",
        "# slower (0.8 ms against 30-54 ms per frame)",
        '"""Building the whole pyramid took 16.7 ms per frame."""',
        "# on the kitchen map 1.9 s instead of 3.4 s at the default level",
        "# short edges (163 → 100 ns per correspondence)",
        "# measured on TUM fr1/rpy: 26 cm ATE raw",
        "# FPFH alone costs ~40 ms on one core",
    ]
    for source in caught:
        assert figures(source), source
    left = [
        "# σ = 1.5 mm at 1 m, 15° per edge, frames more than 5 cm off",
        "# colour and depth at 640x480, 30 fps",
        '"""The goal: <= 8 ms in bf16 on an H100; a 7×7 block; 4×4 poses."""',
        "# the measured relative pose agrees within 3 px",
        "# faster when the chunk fits the cache (docs/performance.md)",
        "x = 5  # seconds, 0.02 s apart at most",
    ]
    for source in left:
        assert not figures(source), (source, figures(source))
