"""The CLI shell: help everywhere, one-line errors with exit 2, no traceback, nothing written."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pow3rmap.cli import main
from pow3rmap.testing import held_run_env

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "pow3rmap" / "data" / "sample_icl_livingroom1"


def _cli(*args, cwd=None, env=None):
    """Run the real console entry in a subprocess (exit codes and stderr as a user sees them)."""
    return subprocess.run([sys.executable, "-m", "pow3rmap", *args], capture_output=True, text=True,
                          cwd=cwd or REPO, timeout=300, env=env)


@pytest.mark.parametrize("argv", [[], ["run"], ["eval"], ["eval", "traj"], ["eval", "geometry"], ["eval", "reference"], ["export"], ["config"]])
def test_help_everywhere(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    assert "usage: pow3rmap" in capsys.readouterr().out


def test_run_has_its_final_options(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    for option in ("--out", "--model", "--config", "--set", "--stride", "--max-frames", "--device", "--format",
                   "--calib", "--overwrite", "--profile"):
        assert option in text


def test_bad_input_is_one_line_exit_2_without_traceback(tmp_path):
    out = tmp_path / "out"
    proc = _cli("run", str(tmp_path / "missing"), "--out", str(out))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pow3rmap: error:"), proc.stderr
    assert "missing" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not out.exists()  # nothing written on a bad input


@pytest.mark.parametrize(
    "args, words",
    [
        (["--stride", "0"], "data.stride must be >= 1"),
        (["--max-frames", "0"], "data.max_frames must be >= 1"),
        (["--set", "icp.hubr=0.1"], "unknown key 'icp.hubr'"),
        (["--format", "tum"], "rgb.txt"),  # the sample is an ICL layout: the TUM markers are missing
        (["--model", "pow3r"], "needs the checkpoint"),
        (["--device", "cuda"], "CUDA"),
    ],
)
def test_bad_run_options(tmp_path, capsys, monkeypatch, args, words):
    monkeypatch.delenv("POW3RMAP_CHECKPOINT", raising=False)
    if "cuda" in args:
        import torch

        if torch.cuda.is_available():
            pytest.skip("CUDA is available here, so --device cuda is valid")
    out = tmp_path / "out"
    code = main(["-q", "run", str(SAMPLE), "--out", str(out), *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("pow3rmap: error:") and words in err and "\n" not in err
    assert not out.exists()


@pytest.mark.parametrize("setting", ["tsdf.voxel_size=0", "tracking.sigma_log_depth=0", "keyframes.min_overlap=1.5",
                                     "icp.iterations=[10,0,4]", "backend.huber=0"])
def test_a_setting_out_of_range_stops_the_run_before_its_first_frame(tmp_path, setting):
    # tsdf.voxel_size=0 used to map the whole sequence, then end in a traceback with no output: the run was lost.
    # The test hook marks the first processed frame (released at once, so a regression cannot hang the test).
    out, frame_event, release = tmp_path / "out", tmp_path / "first_frame", tmp_path / "release"
    release.touch()
    proc = _cli("run", str(SAMPLE), "--out", str(out), "--set", setting,
                env=held_run_env(frame_event, after=1, release=release))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("pow3rmap: error: --set: " + setting.split("=")[0].split("[")[0]), lines[0]
    assert "Traceback" not in proc.stderr
    assert not frame_event.exists() and not out.exists()


def test_previous_run_is_refused_without_overwrite(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    code = main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "3"])
    assert code == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == "{}"  # untouched


def test_output_path_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    assert main(["-q", "run", str(SAMPLE), "--out", str(out)]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_config_command_prints_resolved_yaml(capsys):
    assert main(["config", "--set", "data.stride=2"]) == 0
    assert "stride: 2" in capsys.readouterr().out


def test_eval_traj_json_on_identical_files(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    gt.write_text("".join(f"{t:.2f} {t} {t * t} 0 0 0 0 1\n" for t in range(10)))
    assert main(["eval", "traj", "--gt", str(gt), "--est", str(gt), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["rmse"] < 1e-12 and d["matched"] == 10 and abs(d["scale"] - 1) < 1e-12


def test_eval_traj_bad_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 2 3\n")
    assert main(["eval", "traj", "--gt", str(bad), "--est", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.txt" in err and "line 1" in err and "\n" not in err


def test_cli_choices_match_the_library():
    # The CLI repeats these names so that --help never imports cv2/torch; they must not drift apart.
    import typing

    from pow3rmap import cli
    from pow3rmap.config import ModelConfig
    from pow3rmap.io.datasets import FORMATS, registered_sources

    # --format names a folder format or a source (a recording: rosbag).
    assert set(cli.FORMATS) == set(FORMATS) | {s.name for s in registered_sources()}
    assert set(cli.MODELS) == set(typing.get_args(typing.get_type_hints(ModelConfig)["name"]))


def test_profile_flag_is_recorded_and_changes_no_cpu_output(tmp_path, capsys):
    """--profile sets runtime.profile, which config.yaml and summary.json record; on the CPU the stage-boundary
    sync has nothing to wait for, so the trajectory is byte-identical to a run without it."""
    import yaml

    base = ["-q", "run", str(SAMPLE), "--max-frames", "3", "--no-mesh"]
    assert main([*base, "--out", str(tmp_path / "plain")]) == 0
    assert main([*base, "--out", str(tmp_path / "prof"), "--profile"]) == 0
    for name, expected in (("plain", False), ("prof", True)):
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["profile"] is expected and summary["frames"] == 3
        assert yaml.safe_load((tmp_path / name / "config.yaml").read_text())["runtime"]["profile"] is expected
    plain, prof = ((tmp_path / n / "trajectory.txt").read_bytes() for n in ("plain", "prof"))
    assert plain == prof and len(plain.splitlines()) == 1 + 3  # a header line, then one line per frame
    assert main(["config", "--set", "runtime.profile=true"]) == 0
    assert "profile: true" in capsys.readouterr().out
