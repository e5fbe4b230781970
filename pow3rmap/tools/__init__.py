"""Benchmarks and fitting tools, run as ``python -m pow3rmap.tools.NAME`` (each module's docstring says what it
measures and how). They print their tables; the library under them does not print."""
