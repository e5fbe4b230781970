"""``pow3rmap eval panel``: runs, tables, reuse, a failing sequence, and bad panel files."""

import json
import math

import pytest

from pow3rmap.cli import main
from pow3rmap.eval.panel import PanelError, auc, load_panel, run_panel
from pow3rmap.testing import BUNDLED_SAMPLE, REPO

BUNDLED_PANEL = REPO / "configs" / "panels" / "bundled.yaml"


def test_the_bundled_panel_runs_and_tabulates(tmp_path):
    out = tmp_path / "panel"
    assert main(["-q", "eval", "panel", str(BUNDLED_PANEL), "--out", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())["sequences"]
    assert [r["name"] for r in rows] == ["icl_sample", "icl_sample_stride2"]
    assert all(r["status"] == "ok" for r in rows)
    # The sample's GT covers frames 0-4; the sensor front end tracks them to 0.1 mm (bound 1 mm).
    assert all(r["ate_all_se3"] < 1e-3 for r in rows)
    assert rows[0]["frames"] == 10 and rows[1]["frames"] == 5
    md = (out / "results.md").read_text()
    assert "## ICL-NUIM sample" in md and "icl_sample_stride2" in md and "AUC" in md
    assert (out / "results.csv").read_text().splitlines()[0].startswith("name,dataset,status")
    # A second call reuses the finished runs (no re-run) unless --force.
    stamp = (out / "runs" / "icl_sample" / "summary.json").stat().st_mtime_ns
    run_panel(BUNDLED_PANEL, out)
    assert (out / "runs" / "icl_sample" / "summary.json").stat().st_mtime_ns == stamp
    run_panel(BUNDLED_PANEL, out, force=True)
    assert (out / "runs" / "icl_sample" / "summary.json").stat().st_mtime_ns != stamp


def test_a_failing_sequence_is_recorded_and_the_panel_goes_on(tmp_path):
    empty = tmp_path / "empty_seq"
    empty.mkdir()
    panel = tmp_path / "p.yaml"
    panel.write_text(f"sequences:\n  - {{name: broken, path: {empty}}}\n"
                     f"  - {{name: good, path: {BUNDLED_SAMPLE}, gt: trajectory.log, set: [data.max_frames=5]}}\n")
    results = run_panel(panel, tmp_path / "out", jobs=2)
    broken, good = results
    assert broken.status == "failed" and "empty_seq" in broken.error
    assert good.status == "ok" and good.frames == 5


def test_a_bad_panel_lists_every_problem_before_anything_runs(tmp_path, capsys):
    panel = tmp_path / "bad.yaml"
    panel.write_text(f"name: x\ncolour: red\nsequences:\n"
                     f"  - {{name: a, path: {BUNDLED_SAMPLE}, strid: 2}}\n"
                     f"  - {{name: a, path: {BUNDLED_SAMPLE}}}\n"
                     f"  - {{name: b, path: {tmp_path / 'missing'}}}\n")
    with pytest.raises(PanelError) as info:
        load_panel(panel)
    msg = str(info.value)
    for problem in ("unknown key 'colour'", "unknown key 'strid'", "duplicate name 'a'", "missing"):
        assert problem in msg, problem
    out = tmp_path / "out"
    assert main(["-q", "eval", "panel", str(panel), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.yaml" in err[0]
    assert not out.exists()


def test_auc_is_the_area_under_success_vs_threshold():
    # ATEs 0.1 and 0.3 m succeed from those thresholds on: (0.5 - 0.1) + (0.5 - 0.3) = 0.6; failures add 0.
    assert auc([0.1, 0.3, math.nan]) == pytest.approx(0.6)
    assert auc([0.0] * 4) == pytest.approx(2.0)  # the maximum: N/2
    assert auc([0.7]) == 0.0


@pytest.mark.parametrize("name", ["tum_fr1", "7scenes", "replica"])
def test_the_paper_panels_are_well_formed(name):
    # The datasets are not here: the only problems a panel may report are its missing sequence folders.
    path = REPO / "configs" / "panels" / f"{name}.yaml"
    try:
        load_panel(path)
    except PanelError as exc:
        problems = str(exc).split(": ", 1)[1].split("; ")
        assert problems and all("does not exist" in p for p in problems), problems
    counts = {"tum_fr1": 9, "7scenes": 7, "replica": 8}
    import yaml

    assert len(yaml.safe_load(path.read_text())["sequences"]) == counts[name]
