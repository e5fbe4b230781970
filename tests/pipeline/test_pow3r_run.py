"""`pow3rmap run --model pow3r` reaches the network predictor (wiring, with a tiny fixture checkpoint).

The tiny checkpoint has random weights, so its pointmaps are meaningless and tracking is expected to
be lost: the test proves that a real checkpoint file travels from the CLI through the predictor, the
scale site, matching and the solver to the outputs without an error.
"""

import json

import pytest

from pow3rmap.cli import main
from pow3rmap.testing import BUNDLED_SAMPLE, SHARED_FIXTURES

TINY = SHARED_FIXTURES / "pow3r_reference" / "tiny_inject0_cls.pth"


@pytest.mark.skipif(not TINY.is_file(), reason="../shared/fixtures/pow3r_reference is not present")
@pytest.mark.parametrize("via_env", [False, True])
def test_tiny_checkpoint_runs_end_to_end(tmp_path, monkeypatch, via_env):
    out = tmp_path / "out"
    args = ["-q", "run", str(BUNDLED_SAMPLE), "--model", "pow3r", "--out", str(out), "--max-frames", "3"]
    if via_env:
        monkeypatch.setenv("POW3RMAP_CHECKPOINT", str(TINY))
    else:
        args += ["--checkpoint", str(TINY)]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"] == "pow3r" and summary["frames"] == 3
    assert {"predict", "scale", "track"} <= set(summary["stage_ms"])
    assert (out / "map.npz").is_file() and (out / "trajectory.txt").is_file()


def test_missing_checkpoint_says_where_to_get_it(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("POW3RMAP_CHECKPOINT", raising=False)
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--model", "pow3r", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "Pow3R_ViTLarge_BaseDecoder_512_linear.pth" in err and "licence" in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_a_file_that_is_not_a_checkpoint_is_one_line(tmp_path, capsys):
    bad = tmp_path / "weights.pth"
    bad.write_bytes(b"definitely not a torch file")
    code = main(["-q", "run", str(BUNDLED_SAMPLE), "--model", "pow3r", "--checkpoint", str(bad),
                 "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "weights.pth" in err and "\n" not in err
