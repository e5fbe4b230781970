"""``pow3rmap fit-codebook``: a loadable codebook from the bundled sample; bad input = one line, exit 2, no file."""

import subprocess
import sys

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.config import ModelConfig, RetrievalConfig
from pow3rmap.io.datasets import open_sequence
from pow3rmap.retrieval import Codebook, RetrievalDatabase, extract_sift, make_retrieval
from pow3rmap.retrieval.fit import fit_whitening
from pow3rmap.testing import BUNDLED_SAMPLE, REPO, SHARED_FIXTURES

TINY = SHARED_FIXTURES / "pow3r_reference" / "tiny_inject0_cls.pth"  # random weights, encoder width 64

FAST = ["--stride", "8", "--max-frames", "5"]  # frames 0, 8, 16, 24, 32: ~1500 descriptors


def test_help(capsys):
    with pytest.raises(SystemExit) as info:
        main(["fit-codebook", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--out", "--features", "--size", "--stride", "--max-frames", "--calib", "--format",
                   "--checkpoint", "--seed"):
        assert option in text


def test_fit_writes_a_loadable_codebook(tmp_path, capsys):
    out = tmp_path / "cb.npz"
    assert main(["fit-codebook", str(BUNDLED_SAMPLE), "--out", str(out), "--size", "16", *FAST]) == 0
    assert "16 words" in capsys.readouterr().out
    cb = Codebook.load(out)
    assert (cb.kind, cb.dim, cb.out_dim, cb.size) == ("sift", 128, 128, 16)
    assert cb.provenance["frames"] == "5" and "sample_icl_livingroom1" in cb.provenance["sequences"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cb.npz"]
    # usable at once: a frame retrieves itself first among the fitted frames
    frames = list(open_sequence(BUNDLED_SAMPLE, stride=8, max_frames=3))
    db = RetrievalDatabase(cb)
    feats = [extract_sift(f, 300) for f in frames[:3]]
    for i, f in enumerate(feats):
        db.add(i, f)
    assert [db.query(f, k=1, min_score=0.0)[0][0] for f in feats] == [0, 1, 2]
    # seeded: the same command gives the same codebook
    again = tmp_path / "again.npz"
    assert main(["fit-codebook", str(BUNDLED_SAMPLE), "--out", str(again), "--size", "16", *FAST, "-q"]) == 0
    assert np.array_equal(Codebook.load(again).centroids, cb.centroids)


@pytest.mark.skipif(not TINY.is_file(), reason=f"{TINY} is not present")
def test_token_codebook_end_to_end_with_the_tiny_checkpoint(tmp_path, capsys):
    """fit-codebook --features tokens through the real predictor, then make_retrieval uses it (auto = tokens)."""
    import torch

    from pow3rmap.models.pow3r_predictor import Pow3rPredictor

    out = tmp_path / "tokens.npz"
    assert main(["fit-codebook", str(BUNDLED_SAMPLE), "--features", "tokens", "--checkpoint", str(TINY),
                 "--size", "8", "--device", "cpu", "-q", "--out", str(out), *FAST]) == 0
    cb = Codebook.load(out)
    assert (cb.kind, cb.dim, cb.size) == ("pow3r-tokens", 64, 8)
    assert cb.provenance["encoder_dim"] == "64" and cb.provenance["checkpoint"] == TINY.name
    predictor = Pow3rPredictor.from_config(ModelConfig(name="pow3r", checkpoint=str(TINY)), torch.device("cpu"))
    retrieval = make_retrieval(RetrievalConfig(codebook=str(out), max_features=50), predictor, torch.device("cpu"))
    assert retrieval.kind == "pow3r-tokens"
    frames = list(open_sequence(BUNDLED_SAMPLE, stride=8, max_frames=3))
    feats = [retrieval.describe(f) for f in frames]
    assert all(len(f) == 50 and f.whitened and f.keypoints.shape == (50, 2) for f in feats)
    for i, f in enumerate(feats):
        retrieval.add(10 * i, f)
    assert [retrieval.query(f, k=1, min_score=0.0)[0][0] for f in feats] == [0, 10, 20]


@pytest.mark.parametrize(
    "args, words",
    [
        (["--size", "100000"], "fewer than --size 100000 centroids"),
        (["--pca-dim", "100"], "multiple of 32"),
        (["--size", "0"], "must be >= 1"),
        (["--features", "tokens"], "needs the checkpoint"),
    ],
)
def test_bad_arguments_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, monkeypatch, args, words):
    monkeypatch.delenv("POW3RMAP_CHECKPOINT", raising=False)
    out = tmp_path / "cb.npz"
    assert main(["fit-codebook", str(BUNDLED_SAMPLE), "--out", str(out), *FAST, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pow3rmap: error:") and words in err[0], err
    assert not list(tmp_path.iterdir())


def test_missing_sequence_in_a_subprocess(tmp_path):
    out = tmp_path / "cb.npz"
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "fit-codebook", str(BUNDLED_SAMPLE),
                           str(tmp_path / "missing"), "--out", str(out)], capture_output=True, text=True, cwd=REPO,
                          timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "missing" in lines[0] and "does not exist" in lines[0], proc.stderr
    assert not out.exists() and not list(tmp_path.iterdir())


def test_out_in_a_missing_folder(tmp_path, capsys):
    assert main(["fit-codebook", str(BUNDLED_SAMPLE), "--out", str(tmp_path / "no" / "cb.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_whitening_decorrelates_to_unit_variance():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5000, 64)) @ rng.normal(size=(64, 64)) + 3.0
    mean, projection = fit_whitening(x, 32, seed=0)
    y = (x - mean) @ projection
    assert np.allclose(np.cov(y.T), np.eye(32), atol=1e-3)
