"""``pow3rmap eval panel``: runs, tables, reuse, a failing sequence, and bad panel files."""

import json
import math
import os
import signal
import subprocess
import sys

import pytest

from pow3rmap.cli import main
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.eval.panel import PanelError, auc, load_panel, run_panel
from pow3rmap.testing import BUNDLED_SAMPLE, REPO, SHARED_DATA, held_run_env, wait_for_file

BUNDLED_PANEL = PRESET_DIR / "panels" / "bundled.yaml"
TUM_RPY = SHARED_DATA / "tum_fr1_rpy_first30"


def test_the_bundled_panel_runs_and_tabulates(tmp_path, monkeypatch):
    out = tmp_path / "panel"
    monkeypatch.chdir(tmp_path)  # named as a shipped panel, from a folder with no checkout in it
    assert main(["-q", "eval", "panel", "panels/bundled", "--out", str(out)]) == 0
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
                     f"  - {{name: b, path: {tmp_path / 'missing'}}}\n"
                     f"  - {{name: c, path: {BUNDLED_SAMPLE}, model: sensr}}\n"
                     f"  - {{name: d, path: {BUNDLED_SAMPLE}, set: [tracking.iters=3]}}\n")
    with pytest.raises(PanelError) as info:
        load_panel(panel)
    msg = str(info.value)
    for problem in ("unknown key 'colour'", "unknown key 'strid'", "duplicate name 'a'", "missing", "c: ", "sensr",
                    "d: ", "iters"):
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


@pytest.mark.parametrize("name", ["tum_fr1", "7scenes", "replica", "eth3d_slam_training"])
def test_the_paper_panels_are_well_formed(name):
    # The datasets are not here: the only problems a panel may report are its missing sequence folders.
    path = PRESET_DIR / "panels" / f"{name}.yaml"
    try:
        load_panel(path)
    except PanelError as exc:
        problems = str(exc).split(": ", 1)[1].split("; ")
        assert problems and all("does not exist" in p for p in problems), problems
    counts = {"tum_fr1": 9, "7scenes": 7, "replica": 8, "eth3d_slam_training": 61}
    import yaml

    assert len(yaml.safe_load(path.read_text())["sequences"]) == counts[name]


def test_chamfer_against_the_gt_depth_reference_matches_eval_geometry(tmp_path, capsys):
    panel = tmp_path / "p.yaml"
    panel.write_text(f"root: {BUNDLED_SAMPLE.parent}\nsequences:\n"
                     f"  - {{name: s, path: {BUNDLED_SAMPLE.name}, gt: trajectory.log, model: sensor, "
                     f"reference: gt-depth, reference_every: 1, "
                     # every pixel and iteration: the 5-pose alignment amplifies tracking noise (test_geometry_cli);
                     # the sample's synthetic depth has no sensor noise, so every reading counts alike (Kinect v1
                     # weights move its 5 poses by 0.8 mm instead of 0.2, which the alignment tilts into 3 cm)
                     f"set: [data.max_frames=5, icp.source_stride=1, icp.converged=0, depth_noise.model=uniform]}}\n")
    (r,) = run_panel(panel, tmp_path / "out")
    reference = tmp_path / "out" / "references" / "s_every1.ply"
    assert r.status == "ok" and reference.is_file()
    # Floor: the 1 cm voxel map against the raw depth at the exact pose is 0.35 cm; the Sim(3) from five
    # nearly collinear poses tilts it to 1.06 cm (measured). Bound 2 cm: a wrong frame is metres off.
    assert 0.002 < r.chamfer < 0.02
    assert r.extra["accuracy"] < 0.02 and r.extra["completion"] < 0.02
    # The same numbers as the geometry tool with the same alignment (one protocol, two entry points).
    run = tmp_path / "out" / "runs" / "s"
    assert main(["-q", "eval", "geometry", "--est", str(run / "pointcloud.ply"), "--ref", str(reference),
                 "--est-traj", str(run / "trajectory.txt"), "--gt-traj", str(BUNDLED_SAMPLE / "trajectory.log"),
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["chamfer"] == pytest.approx(r.chamfer, abs=1e-9)
    assert r.chamfer_align == "sim3"
    # --align se3 (the finished run is reused): recorded with the row, and again the geometry tool's number.
    (r_se3,) = run_panel(panel, tmp_path / "out", align="se3")
    assert r_se3.chamfer_align == "se3" and 0.002 < r_se3.chamfer < 0.02
    assert main(["-q", "eval", "geometry", "--est", str(run / "pointcloud.ply"), "--ref", str(reference),
                 "--est-traj", str(run / "trajectory.txt"), "--gt-traj", str(BUNDLED_SAMPLE / "trajectory.log"),
                 "--align", "se3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["chamfer"] == pytest.approx(r_se3.chamfer, abs=1e-9)
    assert "chamfer_align" in (tmp_path / "out" / "results.csv").read_text().splitlines()[0]
    panel.write_text(panel.read_text().replace("reference_every: 1,", "reference_every: 1, align: affine,"))
    with pytest.raises(PanelError, match="'align' must be one of sim3, se3, none"):
        run_panel(panel, tmp_path / "out2")


@pytest.mark.skipif(not TUM_RPY.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
def test_a_rotation_only_run_gets_no_chamfer_rather_than_a_tilted_one(tmp_path):
    # fr1/rpy's first second: positions spread 4.5 mm across their line, ATE 6.4 mm. The position-only
    # Sim(3) then tilts the map (27 cm "Chamfer" for a map 1.3 cm off at the GT pose), so none is given.
    panel = tmp_path / "p.yaml"
    panel.write_text(f"sequences:\n  - {{name: rpy, path: {TUM_RPY}, model: sensor, reference: gt-depth, "
                     f"reference_every: 5}}\n")
    (r,) = run_panel(panel, tmp_path / "out")
    assert r.status == "ok" and r.ate_all_sim3 < 0.02
    assert math.isnan(r.chamfer) and "cannot align the map" in r.extra["chamfer_error"]
    assert "| X |" in (tmp_path / "out" / "results.md").read_text()


def test_root_and_only_select_sequences(tmp_path, capsys):
    panel = tmp_path / "panels" / "p.yaml"
    panel.parent.mkdir()
    panel.write_text("root: data\nsequences:\n"
                     "  - {name: here, path: sample, gt: trajectory.log, model: sensor, set: [data.max_frames=3]}\n"
                     "  - {name: elsewhere, path: not_downloaded}\n")
    with pytest.raises(PanelError, match="panels/data/sample does not exist"):
        load_panel(panel)
    # --root replaces the file's root; the unselected sequence's missing folder is no problem.
    mine = tmp_path / "my_datasets"
    mine.mkdir()
    (mine / "sample").symlink_to(BUNDLED_SAMPLE)
    _, (seq,) = load_panel(panel, root=mine, only=["here"])
    assert seq.path == BUNDLED_SAMPLE.resolve() and seq.gt == BUNDLED_SAMPLE.resolve() / "trajectory.log"
    out = tmp_path / "out"
    assert main(["-q", "eval", "panel", str(panel), "--out", str(out), "--root", str(mine), "--only", "here"]) == 0
    assert [r["name"] for r in json.loads((out / "results.json").read_text())["sequences"]] == ["here"]
    capsys.readouterr()
    assert main(["-q", "eval", "panel", str(panel), "--out", str(out), "--root", str(mine), "--only", "here,nope"]) == 2
    assert "no sequence named 'nope'" in capsys.readouterr().err


def test_an_interrupted_run_is_run_again(tmp_path):
    panel = tmp_path / "p.yaml"
    panel.write_text(f"sequences:\n  - {{name: s, path: {BUNDLED_SAMPLE}, gt: trajectory.log, model: sensor, "
                     f"set: [data.max_frames=4]}}\n")
    out = tmp_path / "out"
    run_panel(panel, out)
    summary = out / "runs" / "s" / "summary.json"
    data = json.loads(summary.read_text())
    summary.write_text(json.dumps({**data, "interrupted": True, "frames": 2}))
    (r,) = run_panel(panel, out)
    assert r.frames == 4 and not json.loads(summary.read_text())["interrupted"]


def test_the_paper_named_eth3d_sequences_can_be_selected():
    # The paper's 16-sequence subset is not published; it names these three. --only selects from the 61.
    with pytest.raises(PanelError) as info:
        load_panel(PRESET_DIR / "panels" / "eth3d_slam_training.yaml", only=["planar_3", "sofa_2", "repetitive"])
    problems = str(info.value).split(": ", 1)[1].split("; ")
    assert len(problems) == 3 and all("does not exist" in p for p in problems)  # only the 3 selected are checked


def test_ray_options_are_checked(tmp_path, capsys, monkeypatch):
    assert main(["-q", "eval", "panel", str(BUNDLED_PANEL), "--out", str(tmp_path / "o"), "--ray", "auto",
                 "--jobs", "2"]) == 2
    assert "--jobs and --gpus are for the local pool" in capsys.readouterr().err
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # as if the extra were not installed
    assert main(["-q", "eval", "panel", str(BUNDLED_PANEL), "--out", str(tmp_path / "o"), "--ray", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pow3rmap[ray]" in err[0]
    assert not (tmp_path / "o").exists()


def test_dataset_summaries_are_over_completed_sequences():
    from pow3rmap.eval.panel import SequenceResult, dataset_summaries, markdown

    rows = [SequenceResult("a", "D", "ok", ate_kf_sim3=0.01, chamfer=0.02, fps=10.0),
            SequenceResult("b", "D", "ok", ate_kf_sim3=0.03, chamfer=0.04, fps=20.0),
            SequenceResult("c", "D", "incomplete", ate_kf_sim3=0.9, fps=30.0),  # spans 5x the GT: not in the means
            SequenceResult("d", "D", "failed", error="boom"),
            SequenceResult("e", "E", "ok", ate_kf_sim3=0.2)]
    d = dataset_summaries(rows)
    assert d["D"]["sequences"] == 4 and d["D"]["completed"] == 2
    assert d["D"]["mean_ate_kf_sim3"] == pytest.approx(0.02) and d["D"]["median_chamfer"] == pytest.approx(0.03)
    assert d["D"]["mean_fps"] == pytest.approx(15.0)
    assert d["D"]["auc"] == pytest.approx(0.49 + 0.47) and d["D"]["auc_max"] == 2.0  # c and d never succeed
    assert d["E"]["completed"] == 1 and math.isnan(d["E"]["mean_chamfer"])
    md = markdown("p", rows)
    assert "| **mean (2/4 completed)** | 0.0200 |" in md and "3.00 |" in md  # Chamfer mean in cm


def test_the_local_pool_shares_out_gpus_one_per_running_sequence(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["-q", "eval", "panel", str(BUNDLED_PANEL), "--out", str(out), "--gpus", "0,1"]) == 0
    rows = json.loads((out / "results.json").read_text())["sequences"]
    # Two ids, two slots (jobs defaults to one per id): each run's process saw exactly one of them.
    assert sorted(r["extra"]["cuda_visible_devices"] for r in rows) == ["0", "1"]
    assert all(r["status"] == "ok" for r in rows)
    capsys.readouterr()
    assert main(["-q", "eval", "panel", str(BUNDLED_PANEL), "--out", str(out), "--gpus", "cuda:0"]) == 2
    assert "--gpus takes CUDA device ids" in capsys.readouterr().err


@pytest.mark.skipif(not TUM_RPY.is_dir(), reason="needs ../shared/data/tum_fr1_rpy_first30")
def test_ctrl_c_keeps_the_finished_rows_and_the_interrupted_run_reruns(tmp_path):
    panel = tmp_path / "p.yaml"
    panel.write_text(f"sequences:\n"
                     f"  - {{name: quick, path: {BUNDLED_SAMPLE}, gt: trajectory.log, model: sensor, set: [data.max_frames=3]}}\n"
                     f"  - {{name: slow, path: {TUM_RPY}, model: oracle}}\n")
    out, event = tmp_path / "out", tmp_path / "held"
    # Both runs see the hook, but 'quick' has only 3 frames: it is held too, so hold after 4 (only 'slow' gets there).
    proc = subprocess.Popen([sys.executable, "-m", "pow3rmap", "-q", "eval", "panel", str(panel), "--out", str(out)],
                            start_new_session=True, stderr=subprocess.PIPE, text=True,
                            env=held_run_env(event, after=4))
    try:
        wait_for_file(event, proc)  # 'slow' has processed 4 of its 30 frames and waits
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group, as in a terminal
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "pow3rmap: interrupted"
    rows = {r["name"]: r for r in json.loads((out / "results.json").read_text())["sequences"]}
    assert rows["quick"]["status"] == "ok"
    assert rows["slow"]["status"] == "failed" and rows["slow"]["error"] == "interrupted"
    summary = json.loads((out / "runs" / "slow" / "summary.json").read_text())
    assert summary["interrupted"] and summary["frames"] == 4  # the run kept what it had processed
    slow = next(r for r in run_panel(panel, out) if r.name == "slow")  # and runs again next time (no hook here)
    assert slow.status == "ok" and slow.frames == 30


@pytest.mark.skipif(not TUM_RPY.is_dir(), reason="needs ../shared/data/tum_fr1_rpy_first30")
def test_sigterm_of_the_panel_alone_reaches_its_run_which_keeps_its_frames(tmp_path):
    # A scheduler (SLURM, docker stop, Ray) signals the panel's process only, not its group: the panel passes
    # SIGTERM on, so the running run writes what it processed instead of being killed.
    panel = tmp_path / "p.yaml"
    panel.write_text(f"sequences:\n  - {{name: slow, path: {TUM_RPY}, model: oracle, set: [tsdf.mesh_at_end=false]}}\n")
    out, event = tmp_path / "out", tmp_path / "held"
    proc = subprocess.Popen([sys.executable, "-m", "pow3rmap", "-q", "eval", "panel", str(panel), "--out", str(out)],
                            cwd=REPO, start_new_session=True, stderr=subprocess.PIPE, text=True,
                            env=held_run_env(event, after=2))
    try:
        wait_for_file(event, proc)
        proc.send_signal(signal.SIGTERM)  # the panel's process alone
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == "pow3rmap: terminated"
    summary = json.loads((out / "runs" / "slow" / "summary.json").read_text())
    assert summary["interrupted"] and summary["frames"] == 2
    rows = {r["name"]: r for r in json.loads((out / "results.json").read_text())["sequences"]}
    assert rows["slow"]["status"] == "failed" and rows["slow"]["error"] == "interrupted"


def test_an_output_path_that_is_a_file_is_one_line(tmp_path, capsys):
    out = tmp_path / "results"
    out.write_text("not a folder")
    assert main(["-q", "eval", "panel", str(BUNDLED_PANEL), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "not a folder" in err[0]
    assert out.read_text() == "not a folder"
