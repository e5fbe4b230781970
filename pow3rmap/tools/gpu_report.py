#!/usr/bin/env python3
"""The summary table of `tools/gpu_check.sh`: one row per measured quantity, with its goal (issue 19's).

    python -m pow3rmap.tools.gpu_report RESULTS_DIR

Reads what the check's steps left in RESULTS_DIR (``*.status.json``, ``tests.xml``, ``network.json``,
``pipeline.json``, ``syncs.log``, ``backend.log``, ``environment.txt``); a step that failed or is missing shows
as such, never as a number.
"""

from __future__ import annotations

import json
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _status(results: Path, step: str) -> str:
    status = _json(results / f"{step}.status.json")
    if status is None:
        return "not run"
    rc = status["rc"]
    what = "ok" if rc == 0 else ("timed out" if rc == 124 else f"exit {rc}")
    return f"{what}, {status['seconds']} s"


def rows(results: Path) -> list[tuple[str, str, str]]:
    """(quantity, measured, goal) rows."""
    out: list[tuple[str, str, str]] = []
    env = (results / "environment.txt").read_text().splitlines() if (results / "environment.txt").is_file() else []
    out.append(("GPU", env[0] if env else "?", ""))
    out.append(("torch", env[1] if len(env) > 1 else "?", ""))
    lacking = [line.split()[1] for line in env if line.startswith("lack ")]
    if lacking:
        out.append(("packages missing there", ", ".join(lacking), ""))

    out.append(("step tests", _status(results, "tests"), ""))
    try:
        suite = ET.parse(results / "tests.xml").getroot()
        suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
        counts = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
        passed = counts["tests"] - counts["failures"] - counts["errors"] - counts["skipped"]
        out.append(("CUDA test parametrisations", f"{passed} passed, {counts['failures']} failed, "
                    f"{counts['errors']} errors, {counts['skipped']} skipped", "all pass"))
    except (OSError, ET.ParseError, AttributeError):
        pass

    out.append(("step syncs", _status(results, "syncs"), ""))
    log = (results / "syncs.log").read_text() if (results / "syncs.log").is_file() else ""
    found = re.search(r"CUDA synchronisations per tracked frame: (\[[^\]]*\])", log)
    if found:
        counts = json.loads(found.group(1))
        out.append(("syncs per tracked frame (torch's count)", f"max {max(counts)}, {counts}", "<= 2"))

    out.append(("step network", _status(results, "network"), ""))
    network = _json(results / "network.json") or {}
    for name, passes in network.get("variants", {}).items():
        track = passes.get("track")
        if track:
            out.append((f"network pass, {name} (track)", f"{track['median_ms']:.2f} ms median "
                        f"({track['ratio_vs_fp32']:.2f}x fp32)", "<= 8 ms bf16 on an H100" if name == "bf16" else ""))

    out.append(("step backend", _status(results, "backend"), ""))
    backend = (results / "backend.log").read_text().splitlines() if (results / "backend.log").is_file() else []
    keyframes = None  # bench_backend prints "N keyframes (…):" and then one line per solve path
    for line in backend:
        header = re.match(r"\s*(\d+) keyframes", line)
        if header:
            keyframes = header.group(1)
            continue
        fields = line.split()
        if keyframes and len(fields) > 3 and fields[0] != "path" and re.match(r"[\d.]+$", fields[2] if len(fields) > 2 else ""):
            out.append((f"backend solve, {keyframes} keyframes, {fields[0]}", " ".join(fields[1:]),
                        "<= 100 ms at 500" if keyframes == "500" else ""))

    out.append(("step pipeline", _status(results, "pipeline"), ""))
    pipeline = _json(results / "pipeline.json") or {}
    for name, mode in pipeline.get("modes", {}).items():
        stages = ", ".join(f"{k} {v:.1f}" for k, v in sorted(mode.get("stage_ms", {}).items()))
        out.append((f"{name}, stride {pipeline.get('stride')}", f"{mode['fps']:.1f} FPS, {mode['median_ms']:.1f} ms "
                    f"median, {mode.get('keyframes')} KF; stages ms: {stages}", ">= 30 FPS" if "hybrid" in name else ""))
    return out


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or not Path(args[0]).is_dir():
        print("usage: python -m pow3rmap.tools.gpu_report RESULTS_DIR", file=sys.stderr)
        return 2
    table = rows(Path(args[0]))
    width = max(len(q) for q, _, _ in table)
    print(f"{'quantity':{width}s} | measured | goal")
    for quantity, measured, goal in table:
        print(f"{quantity:{width}s} | {measured} | {goal}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
