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
    # Random weights give meaningless pointmaps whose TSDF can hold no surface (an exit-2 error): no mesh here.
    args = ["-q", "run", str(BUNDLED_SAMPLE), "--model", "pow3r", "--out", str(out), "--max-frames", "3", "--no-mesh"]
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


@pytest.mark.skipif(not TINY.is_file(), reason="../shared/fixtures/pow3r_reference is not present")
def test_each_frame_is_encoded_once():
    # The encoder is two thirds of a pass: the keyframe's tokens must be reused, a single-view pass
    # must encode its frame once, and a tracked frame that becomes a keyframe must not be re-encoded.
    import torch

    from pow3rmap.config import ModelConfig
    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.models.pow3r_predictor import Pow3rPredictor

    predictor = Pow3rPredictor.from_config(ModelConfig(name="pow3r", checkpoint=str(TINY)), torch.device("cpu"))
    calls = []
    encode = predictor.model.encode
    predictor.model.encode = lambda *a, **k: calls.append(1) or encode(*a, **k)
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=3)
    f0, f1, f2 = seq[0], seq[1], seq[2]
    predictor.keyframe_pointmap(f0)
    assert len(calls) == 1
    predictor.predict_pair(f1, f0)
    predictor.predict_pair(f2, f0)
    assert len(calls) == 3
    predictor.predict_pair(f2, f1)  # f1 became the keyframe: its tokens are still there
    assert len(calls) == 3
