"""Codebook files: round trip, every malformed-file rule, compatibility checks, start-up errors."""

from types import SimpleNamespace

import numpy as np
import pytest

from pow3rmap.config import RetrievalConfig
from pow3rmap.errors import Pow3rmapError
from pow3rmap.retrieval import Codebook, CodebookError, Retrieval, make_retrieval
from pow3rmap.retrieval.codebook import FORMAT_VERSION, default_sift_path


def _codebook(kind="sift", dim=128, out_dim=64, size=16, seed=0):
    rng = np.random.default_rng(seed)
    return Codebook(kind, rng.normal(size=dim).astype(np.float32), rng.normal(size=(dim, out_dim)).astype(np.float32),
                    rng.normal(size=(size, out_dim)).astype(np.float32), {"sequences": "a, b", "created": "today"})


def _arrays(codebook):
    return {"format_version": np.array(FORMAT_VERSION), "kind": np.array(codebook.kind), "dim": np.array(codebook.dim),
            "mean": codebook.mean, "projection": codebook.projection, "centroids": codebook.centroids}


def test_round_trip_keeps_arrays_provenance_and_whitening(tmp_path):
    cb = _codebook()
    path = tmp_path / "cb.npz"
    cb.save(path)
    assert not [p for p in tmp_path.iterdir() if p.name != "cb.npz"]  # atomic: no temporary left behind
    back = Codebook.load(path)
    assert (back.kind, back.dim, back.out_dim, back.size) == ("sift", 128, 64, 16)
    for name in ("mean", "projection", "centroids"):
        assert np.array_equal(getattr(back, name), getattr(cb, name)) and getattr(back, name).dtype == np.float32
    assert back.provenance == {"sequences": "a, b", "created": "today"}
    assert back.path == path
    x = np.random.default_rng(1).normal(size=(5, 128)).astype(np.float32)
    w = back.whiten(x)
    assert w.shape == (5, 64) and w.dtype == np.float32
    assert np.allclose(w, (x - cb.mean) @ cb.projection / np.linalg.norm((x - cb.mean) @ cb.projection, axis=1)[:, None],
                       atol=1e-6)
    assert np.allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-6)


def test_float16_centroids_load_as_float32(tmp_path):
    arrays = _arrays(_codebook())
    arrays["centroids"] = arrays["centroids"].astype(np.float16)
    np.savez(tmp_path / "half.npz", **arrays)
    cb = Codebook.load(tmp_path / "half.npz")
    assert cb.centroids.dtype == np.float32
    assert np.allclose(cb.centroids, arrays["centroids"].astype(np.float32))


def test_shipped_sift_codebook_loads():
    cb = Codebook.default_sift()
    assert (cb.kind, cb.dim, cb.size) == ("sift", 128, 1024)
    assert cb.out_dim % 32 == 0 and cb.centroids.dtype == np.float32
    assert "tum_fr1_rpy_first30" in cb.provenance["sequences"]
    assert default_sift_path().stat().st_size < 1_000_000
    cb.check_compatible("sift", 128)


def _bad(tmp_path, name, **changes):
    arrays = _arrays(_codebook())
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"format_version": np.array(2)}, "format_version 2 is not supported"),
        ({"format_version": None}, "no 'format_version'"),
        ({"centroids": None}, "missing array(s) 'centroids'"),
        ({"mean": None, "projection": None}, "missing array(s) 'mean', 'projection'"),
        ({"kind": np.array("orb")}, "kind 'orb' is unknown"),
        ({"dim": np.array(64)}, "'mean' has shape (128,), expected (64,)"),
        ({"projection": np.zeros((128, 32), np.float32)}, "centroids (16, 64) must have shape"),
        ({"projection": np.zeros((100, 64), np.float32)}, "must have shapes (D,) and (D, d)"),
        ({"projection": np.zeros((128, 48), np.float32), "centroids": np.zeros((4, 48), np.float32)}, "multiple of 32"),
        ({"centroids": np.full((16, 64), np.nan, np.float32)}, "finite"),
    ],
)
def test_malformed_files_are_one_line_codebook_errors_naming_the_file(tmp_path, changes, words):
    path = _bad(tmp_path, "bad.npz", **changes)
    with pytest.raises(CodebookError) as info:
        Codebook.load(path)
    message = str(info.value)
    assert words in message and str(path) in message and "\n" not in message
    assert isinstance(info.value, Pow3rmapError)


def test_missing_and_unreadable_files(tmp_path):
    for path, words in ((tmp_path / "none.npz", "does not exist"), (tmp_path, "must be a file")):
        with pytest.raises(CodebookError, match=words) as info:
            Codebook.load(path)
        assert str(path) in str(info.value)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip archive")
    with pytest.raises(CodebookError, match="cannot read codebook") as info:
        Codebook.load(garbage)
    assert str(garbage) in str(info.value) and "\n" not in str(info.value)
    single = tmp_path / "single.npy"
    np.save(single, np.zeros(3))
    with pytest.raises(CodebookError, match="single .npy array"):
        Codebook.load(single)


def test_kind_and_dim_mismatch_name_the_file(tmp_path):
    path = tmp_path / "tokens.npz"
    _codebook("pow3r-tokens", dim=1024, out_dim=128).save(path)
    cb = Codebook.load(path)
    cb.check_compatible("pow3r-tokens", 1024)
    for kind, dim in (("sift", 128), ("pow3r-tokens", 768)):
        with pytest.raises(CodebookError) as info:
            cb.check_compatible(kind, dim)
        assert str(path) in str(info.value) and "fit-codebook" in str(info.value)


# -- start-up checks in make_retrieval ----------------------------------------------------------------------


class _FakePow3r:
    """What make_retrieval needs of a Pow3rPredictor: its name, encoder width and patch size, tokens."""

    name = "pow3r"

    def __init__(self, width=1024):
        self.model = SimpleNamespace(config=SimpleNamespace(enc_embed_dim=width, patch_size=16))

    def retrieval_tokens(self, frame):  # pragma: no cover - not called at start-up
        raise AssertionError


def test_disabled_retrieval_is_none():
    assert make_retrieval(RetrievalConfig(enabled=False), predictor=None, device="cpu") is None


def test_sift_without_codebook_uses_the_shipped_one():
    retrieval = make_retrieval(RetrievalConfig(), predictor=SimpleNamespace(name="sensor"), device="cpu")
    assert isinstance(retrieval, Retrieval) and retrieval.kind == "sift" and len(retrieval) == 0
    assert retrieval.codebook.path == default_sift_path()


def test_tokens_without_codebook_fail_at_start_up():
    with pytest.raises(CodebookError, match="pow3rmap fit-codebook"):
        make_retrieval(RetrievalConfig(features="tokens"), predictor=_FakePow3r(), device="cpu")


def test_auto_without_a_token_codebook_falls_back_to_sift_with_a_warning(caplog):
    # A user with a fresh checkpoint and no codebook still gets loop closure (SIFT), and is told how to
    # get the paper's token retrieval.
    with caplog.at_level("WARNING", logger="pow3rmap"):
        retrieval = make_retrieval(RetrievalConfig(features="auto"), predictor=_FakePow3r(), device="cpu")
    assert retrieval.kind == "sift"
    assert "fit-codebook" in caplog.text


def test_tokens_with_a_mismatched_codebook_fail_at_start_up(tmp_path):
    sift = tmp_path / "sift.npz"
    _codebook().save(sift)
    with pytest.raises(CodebookError, match="kind 'sift'") as info:
        make_retrieval(RetrievalConfig(features="tokens", codebook=str(sift)), predictor=_FakePow3r(), device="cpu")
    assert str(sift) in str(info.value)
    narrow = tmp_path / "tokens768.npz"
    _codebook("pow3r-tokens", dim=768, out_dim=128).save(narrow)
    with pytest.raises(CodebookError, match="dim 768"):
        make_retrieval(RetrievalConfig(features="tokens", codebook=str(narrow)), predictor=_FakePow3r(), device="cpu")
    with pytest.raises(CodebookError, match="does not exist"):
        make_retrieval(RetrievalConfig(features="sift", codebook=str(tmp_path / "none.npz")), predictor=None, device="cpu")
    tokens = tmp_path / "tokens.npz"
    _codebook("pow3r-tokens", dim=1024, out_dim=128).save(tokens)
    with pytest.raises(CodebookError, match="kind 'pow3r-tokens'"):  # a tokens codebook for sift features
        make_retrieval(RetrievalConfig(features="sift", codebook=str(tokens)), predictor=None, device="cpu")
    retrieval = make_retrieval(RetrievalConfig(features="auto", codebook=str(tokens)), predictor=_FakePow3r(), device="cpu")
    assert retrieval.kind == "pow3r-tokens"
