"""The confidence-calibration map φ (paper Eq. 7): evaluation, quantile fitting, the file format, the
shipped default and ``pow3rmap/tools/fit_confidence_map.py``."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats

from pow3rmap.backend.confidence_map import ConfidenceMap, ConfidenceMapError, _pad_knots

REPO = Path(__file__).resolve().parents[2]
N = 200_000
PROBS = np.array([0.05, 0.25, 0.50, 0.75, 0.95])
GAMMA_K = 2.0  # target: Gamma(2, 1), P(Q > 1.5) = 2.5 e^-1.5 = 0.558, so the gate splits it near the middle


def _source(rng, n=N):
    """Pow3R-like confidences: ≥ 1 (1 + exp(x)) with a long tail."""
    return 1.0 + rng.lognormal(0.5, 0.8, n)


def _target(rng, n=N):
    return rng.gamma(GAMMA_K, 1.0, n)


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(0)
    src, tgt = _source(rng), _target(rng)
    return ConfidenceMap.fit(src, tgt), src, tgt


def _tool_main():
    from pow3rmap.tools.fit_confidence_map import main

    return main


# -- evaluation -------------------------------------------------------------------------------------


def test_identity_returns_its_input_and_clamps_outside():
    phi = ConfidenceMap.identity()
    assert phi.num_knots == 1024 and phi.knots_in[0] == 0.0 and phi.knots_in[-1] == 1e4
    rng = np.random.default_rng(1)
    # Dense near 1..10 where Pow3R confidences live, plus the whole range and the knots themselves.
    c = np.concatenate([rng.uniform(0, 1e4, 50_000), 1 + rng.lognormal(0, 1, 50_000), phi.knots_in])
    c = c[c <= 1e4]
    out = phi(torch.from_numpy(c)).numpy()
    # Piecewise-linear identity is exact up to float64 rounding of the lerp (it is bit-exact here,
    # since the slopes are exactly 1 and c - x0 is exact; 1e-12 relative leaves room for other lerps).
    np.testing.assert_allclose(out, c, rtol=1e-12, atol=0)
    outside = phi(torch.tensor([-5.0, -1e-9, 1e4 + 1e-6, 2e4, float("inf")], dtype=torch.float64))
    assert outside.tolist() == [0.0, 0.0, 1e4, 1e4, 1e4]


def test_identity_on_other_ranges():
    for lo, hi, k in [(1.0, 100.0, 16), (-3.0, 0.5, 8), (0.0, 50.0, 2)]:
        phi = ConfidenceMap.identity(lo, hi, k)
        assert phi.num_knots == k and phi.knots_in[0] == lo and phi.knots_in[-1] == hi
        c = torch.linspace(lo, hi, 1001, dtype=torch.float64)
        torch.testing.assert_close(phi(c), c, rtol=1e-12, atol=1e-12)
    with pytest.raises(ConfidenceMapError, match="lo < hi"):
        ConfidenceMap.identity(5.0, 5.0)


def test_dtype_shape_and_nan_are_kept(fitted):
    phi = fitted[0]
    c32 = (1 + torch.rand(2, 3, 4) * 20).float()
    out32 = phi(c32)
    assert out32.dtype == torch.float32 and out32.shape == (2, 3, 4)
    # float32 evaluation against float64: knots rounded to float32, so agreement to ~1e-6 relative.
    torch.testing.assert_close(out32.double(), phi(c32.double()), rtol=1e-5, atol=1e-6)
    assert phi(torch.tensor(2.0, dtype=torch.float64)).shape == ()
    half = phi(torch.tensor([1.0, 3.0], dtype=torch.bfloat16))
    assert half.dtype == torch.bfloat16
    nan = phi(torch.tensor([float("nan"), 2.0], dtype=torch.float64))
    assert torch.isnan(nan[0]) and torch.isfinite(nan[1])
    # Non-contiguous input (a transposed view) gives the same values as its contiguous copy.
    t = (1 + torch.rand(5, 7, dtype=torch.float64) * 10).T
    assert torch.equal(phi(t), phi(t.contiguous()))
    with pytest.raises(TypeError):
        phi(torch.tensor([1, 2]))


def test_knot_tensors_are_uploaded_once_per_device_and_dtype(fitted):
    phi = ConfidenceMap.fit(fitted[1][:1000], fitted[2][:1000])
    c = torch.rand(10, dtype=torch.float64) + 1
    phi(c)
    first = phi._tensors[(torch.device("cpu"), torch.float64)]
    phi(c)
    assert phi._tensors[(torch.device("cpu"), torch.float64)] is first and len(phi._tensors) == 1
    phi(c.float())
    assert len(phi._tensors) == 2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA to check for host-device syncs")
def test_cuda_evaluation_does_not_synchronise(fitted):
    phi = fitted[0]
    c = (1 + torch.rand(1000, device="cuda") * 20)
    phi(c)  # first call uploads the knots (a host-to-device copy, allowed)
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = phi(c)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    torch.testing.assert_close(out.cpu(), phi(c.cpu()), rtol=1e-5, atol=1e-6)


# -- fitting ----------------------------------------------------------------------------------------


def test_fit_maps_the_source_distribution_onto_the_target(fitted):
    phi, src, tgt = fitted
    assert phi.num_knots == 1024
    assert np.all(np.diff(phi.knots_in) > 0) and np.all(np.diff(phi.knots_out) >= 0)
    mapped = phi(torch.from_numpy(src)).numpy()
    got, want = np.quantile(mapped, PROBS), np.quantile(tgt, PROBS)
    # In-sample, the only error is the knot discretisation: a quantile of the mapped source and the
    # same quantile of the target both lie between the two knot outputs around it, so they differ by
    # at most the target's quantile step over one knot interval (Δp = 1/1023), 1/(1023 f(q)) for
    # density f; relative to q that is 1.1 % at the 5 % quantile of Gamma(2, 1), 0.2-0.5 % at the
    # others. Measured: ≤ 0.014 %; a flat 1 % is checked as well.
    q = stats.gamma.ppf(PROBS, GAMMA_K)
    tol = 1.0 / (1023 * stats.gamma.pdf(q, GAMMA_K) * q)
    assert np.all(np.abs(got / want - 1) <= tol), (got, want, tol)
    assert np.all(np.abs(got / want - 1) <= 0.01)
    # The gate keeps its meaning: the fraction above 1.5 agrees to 0.5 % (measured 0.0015 %; the
    # discretisation moves it by at most one knot interval's probability, 0.1 %).
    assert abs(np.mean(mapped > 1.5) - np.mean(tgt > 1.5)) < 0.005


def test_fit_generalises_to_fresh_samples(fitted):
    phi = fitted[0]
    rng = np.random.default_rng(7)
    mapped = phi(torch.from_numpy(_source(rng))).numpy()
    q = stats.gamma.ppf(PROBS, GAMMA_K)
    # Out of sample, against the exact Gamma(2, 1) quantiles: three independent samples of 200k (the
    # fitting source and target, the fresh source) each move a quantile by √(p(1-p)/n)/f(q), so the
    # relative error has σ = √3 · √(p(1-p)/n) / (f(q) q): 0.95 % at the 5 % quantile, 0.4 % at the
    # median. 4 σ leaves this fixed seed's error (measured ≤ 0.55 %, at the 5 % quantile) well inside.
    sigma = np.sqrt(3 * PROBS * (1 - PROBS) / N) / (stats.gamma.pdf(q, GAMMA_K) * q)
    assert np.all(np.abs(np.quantile(mapped, PROBS) / q - 1) <= 4 * sigma)
    s = stats.gamma.sf(1.5, GAMMA_K)
    assert abs(np.mean(mapped > 1.5) - s) <= 4 * np.sqrt(3 * s * (1 - s) / N)  # 4 σ = 0.77 %


def test_fitted_map_is_monotone_everywhere(fitted):
    phi = fitted[0]
    c = torch.linspace(0.0, 200.0, 100_001, dtype=torch.float64)  # beyond both ends of the knots
    out = phi(c)
    assert torch.all(out[1:] >= out[:-1])
    assert out[0] == phi.knots_out[0] and out[-1] == phi.knots_out[-1]  # clamped outside


def test_fit_with_ties_merges_them_and_keeps_1024_knots():
    rng = np.random.default_rng(3)
    # Half the source sits at exactly 1.0 (a point mass, like saturated-low confidences) and
    # everything is rounded to 0.01: many equal input quantiles.
    src = np.round(np.concatenate([np.ones(N // 2), 1 + rng.lognormal(0, 1, N // 2)]), 2)
    tgt = _target(rng)
    phi = ConfidenceMap.fit(src, tgt)
    assert phi.num_knots == 1024 and np.all(np.diff(phi.knots_in) > 0)
    assert phi.knots_in[0] == 1.0 and phi.knots_in[-1] == src.max()
    # The point mass's knot gets the mean of the target quantiles over its half of the probabilities;
    # the upper half of the mapped source still follows the target (same discretisation argument as
    # above: ≤ 0.5 % at these quantiles): 75 / 95 % quantiles within 1 % (measured ≤ 0.07 %).
    mapped = phi(torch.from_numpy(src)).numpy()
    upper = np.array([0.75, 0.95])
    np.testing.assert_allclose(np.quantile(mapped, upper), np.quantile(tgt, upper), rtol=0.01)


def test_padding_leaves_the_function_unchanged():
    xs = np.array([0.0, 1.0, 1.5, 10.0])
    ys = np.array([0.0, 2.0, 2.0, 3.0])
    px, py = _pad_knots(xs, ys, 1024)
    assert px.size == 1024 and np.all(np.diff(px) > 0) and set(xs) <= set(px)
    c = np.random.default_rng(4).uniform(-1, 11, 10_000)
    np.testing.assert_allclose(np.interp(c, px, py), np.interp(c, xs, ys), rtol=0, atol=1e-12)


@pytest.mark.parametrize("which, sample, rule", [
    ("source", np.array([1.0, np.nan, 2.0, np.inf]), "source sample has 2 non-finite"),
    ("target", np.array([1.0, 2.0, -np.inf]), "target sample has 1 non-finite"),
    ("source", np.full(100, 3.0), "source sample needs at least 2 distinct finite values, has 1"),
    ("target", np.array([1.0]), "target sample needs at least 2 distinct"),
    ("target", np.array([]), "target sample needs at least 2 distinct"),
])
def test_fit_refuses_bad_samples(which, sample, rule):
    good = np.linspace(1, 5, 100)
    args = (sample, good) if which == "source" else (good, sample)
    with pytest.raises(ConfidenceMapError, match=rule):
        ConfidenceMap.fit(*args)


def test_constructor_checks_the_knots():
    with pytest.raises(ConfidenceMapError, match="strictly increasing"):
        ConfidenceMap(np.array([0.0, 1.0, 1.0]), np.array([0.0, 1.0, 2.0]))
    with pytest.raises(ConfidenceMapError, match="non-decreasing"):
        ConfidenceMap(np.array([0.0, 1.0]), np.array([1.0, 0.0]))
    phi = ConfidenceMap(np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    with pytest.raises(ValueError):
        phi.knots_in[0] = 5.0  # read-only: the map is a value


# -- files ------------------------------------------------------------------------------------------


def test_save_load_round_trip_is_exact(fitted, tmp_path):
    phi = fitted[0]
    path = tmp_path / "phi.txt"
    phi.save(path, comment="test map\nsecond line")
    text = path.read_text().splitlines()
    assert text[0] == "# pow3rmap confidence map v1" and "# test map" in text and "# second line" in text
    back = ConfidenceMap.load(path)
    assert np.array_equal(back.knots_in, phi.knots_in) and np.array_equal(back.knots_out, phi.knots_out)
    assert [p.name for p in tmp_path.iterdir()] == ["phi.txt"]  # atomic write left no temporary behind


HEADER = "# pow3rmap confidence map v1\n"


@pytest.mark.parametrize("name, content, rule", [
    ("missing.txt", None, "not found"),
    ("empty.txt", "", "first line must be"),
    ("noheader.txt", "0 0\n1 1\n", "first line must be"),
    ("v2.txt", "# pow3rmap confidence map v2\n0 0\n1 1\n", "unsupported confidence map version v2"),
    ("word.txt", HEADER + "0 0\n1 one\n", "line 3: not a number"),
    ("cols.txt", HEADER + "0 0\n1 1 1\n", "line 3: expected 2 columns"),
    ("onecol.txt", HEADER + "0\n1\n", "line 2: expected 2 columns"),
    ("oneknot.txt", HEADER + "# c\n0 0\n", "at least 2 knot lines, found 1"),
    ("noknots.txt", HEADER, "at least 2 knot lines, found 0"),
    ("dec_in.txt", HEADER + "0 0\n2 1\n1 2\n", "line 4: knot_in must be strictly increasing"),
    ("tie_in.txt", HEADER + "0 0\n1 1\n1 2\n", "line 4: knot_in must be strictly increasing"),
    ("dec_out.txt", HEADER + "0 0\n1 2\n2 1\n", "line 4: knot_out must be non-decreasing"),
    ("nan.txt", HEADER + "0 0\n1 nan\n", "line 3: knot_out is not finite"),
    ("inf.txt", HEADER + "-inf 0\n1 1\n", "line 2: knot_in is not finite"),
    ("binary.txt", b"\xff\xfe\x00\x01", "not a text file"),
])
def test_load_errors_name_the_file_and_the_rule(tmp_path, name, content, rule):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(ConfidenceMapError, match=rule) as info:
        ConfidenceMap.load(path)
    msg = str(info.value)
    assert name in msg and "\n" not in msg and info.value.exit_code == 2


def test_shipped_default_is_the_1024_knot_identity():
    phi = ConfidenceMap.default()
    assert phi.num_knots == 1024
    # Knots are computed in float64 by linspace-like arithmetic whose last bit differs between CPUs (46 of 1024
    # knots by 1 ulp on AMD EPYC): 1e-12 relative is a few ulp, far below any confidence that matters.
    np.testing.assert_allclose(phi.knots_in, phi.knots_out, rtol=1e-12, atol=0)
    assert phi.knots_in[0] == pytest.approx(0.0, abs=1e-12) and phi.knots_in[-1] == pytest.approx(1e4, rel=1e-12)
    c = torch.cat([torch.linspace(0, 20, 20_001, dtype=torch.float64),
                   torch.logspace(0, 4, 5001, dtype=torch.float64)])
    np.testing.assert_allclose(phi(c).numpy(), c.numpy(), rtol=1e-12, atol=0)
    # The gate Q > 1.5 is then the gate √(C_ii·C_ji) > 1.5, in float32 as well.
    assert phi(torch.tensor([1.5], dtype=torch.float32)).item() == pytest.approx(1.5, rel=1e-6)  # float32 ulp
    np.testing.assert_allclose(ConfidenceMap.identity().knots_in, phi.knots_in, rtol=1e-12, atol=0)  # what identity() writes


# -- the fitting tool -------------------------------------------------------------------------------


def test_tool_fits_and_writes_a_loadable_map(tmp_path, capsys):
    rng = np.random.default_rng(5)
    np.save(tmp_path / "src.npy", _source(rng, 20_000).reshape(100, 200))  # any shape is flattened
    tgt = _target(rng, 5_000)
    (tmp_path / "tgt.csv").write_text("# MASt3R Q\n" + "\n".join(
        ", ".join(repr(float(v)) for v in row) for row in tgt.reshape(-1, 5)) + "\n")
    out = tmp_path / "phi.txt"
    main = _tool_main()
    assert main([str(tmp_path / "src.npy"), str(tmp_path / "tgt.csv"), "--out", str(out)]) == 0
    report = capsys.readouterr().out
    assert "n=20000" in report and "n=5000" in report and "target above" in report
    phi = ConfidenceMap.load(out)
    assert phi.num_knots == 1024
    assert "src.npy" in out.read_text() and "sha256=" in out.read_text()
    # 5k target values: the gate fraction is reproduced to its sampling error (σ ≈ 0.8 %, 4 σ ≈ 3 %).
    mapped = phi(torch.from_numpy(np.load(tmp_path / "src.npy").ravel())).numpy()
    assert abs(np.mean(mapped > 1.5) - np.mean(tgt > 1.5)) < 0.03


@pytest.mark.parametrize("name, content, rule", [
    ("bad.txt", "1.0\n2.0\nabc\n", "line 3: not a number"),
    ("nan.npy", np.array([1.0, np.nan, 3.0]), "1 non-finite"),
    ("const.csv", "2,2,2\n2\n", "at least 2 distinct"),
    ("strings.npy", np.array(["a", "b"]), "real numbers"),
    ("sample.json", "[1, 2]", "unknown source sample format"),
    ("absent.npy", None, "not found"),
])
def test_tool_bad_sample_is_one_line_and_writes_nothing(tmp_path, capsys, name, content, rule):
    bad = tmp_path / name
    if isinstance(content, np.ndarray):
        np.save(bad, content)
    elif content is not None:
        bad.write_text(content)
    good = tmp_path / "good.txt"
    good.write_text("1 2 3 4 5\n")
    out = tmp_path / "phi.txt"
    assert _tool_main()([str(bad), str(good), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fit_confidence_map: error: ") and name in err and rule in err and "\n" not in err
    assert not out.exists() and not any(p.name.startswith(".phi.txt") for p in tmp_path.iterdir())


def test_tool_as_a_process_exits_2_without_traceback(tmp_path):
    (tmp_path / "src.txt").write_text("1\n2\n3\n")
    (tmp_path / "tgt.txt").write_text("# header\n1.0 x\n")
    out = tmp_path / "phi.txt"
    proc = subprocess.run([sys.executable, "-m", "pow3rmap.tools.fit_confidence_map", str(tmp_path / "src.txt"),
                           str(tmp_path / "tgt.txt"), "--out", str(out)], capture_output=True, text=True, timeout=300,
                          cwd=REPO)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"fit_confidence_map: error: {tmp_path / 'tgt.txt'}: target sample line 2: not a number: 'x'"]
    assert not out.exists()
