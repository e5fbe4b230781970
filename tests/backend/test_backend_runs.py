"""The backend in use: anchoring, loop closure on real frames, relocalisation, modes, bad input.

Real data from ../shared (skipped with a reason when absent): ICL-NUIM kt0 (five synthetic frames ~300
frames apart, exact depth) with the oracle predictor, whose pointmaps are exact, and TUM fr1/rpy (30
frames of fast hand-held rotation) with the sensor front end.
"""

import dataclasses
import json

import numpy as np
import pytest
import torch

from pow3rmap.backend.graph import LOOP
from pow3rmap.backend.solver import solve_graph
from pow3rmap.backend.synthetic import make_graph, perturb
from pow3rmap.cli import main
from pow3rmap.config import BackendConfig, load_config
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.eval.trajectory import ape
from pow3rmap.frames import Frame
from pow3rmap.geometry.lie import Sim3
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import read_tum
from pow3rmap.mapping.keyframes import Keyframe
from pow3rmap.models import make_predictor
from pow3rmap.tracking.frontends import make_frontend
from pow3rmap.types import Pointmap
from pow3rmap.pipeline import LOST, RELOCALISED, Pipeline
from pow3rmap.testing import SHARED_DATA, keyframe_data

KT0 = SHARED_DATA / "icl_nuim_lr_kt0_5frames"
TUM = SHARED_DATA / "tum_fr1_rpy_first30"
needs_kt0 = pytest.mark.skipif(not KT0.is_dir(), reason="../shared/data/icl_nuim_lr_kt0_5frames is not present")
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
CPU = torch.device("cpu")


# -- anchoring ---------------------------------------------------------------------------------------


def _synthetic_keyframes(G, wrong_scale: dict[int, float]) -> list[Keyframe]:
    """Keyframes whose predicted depth is the true depth times ``wrong_scale[k]``; the sensor is exact."""
    H, W = G.data.H, G.data.W
    K = G.data.K.double().numpy()
    out = []
    for k in range(G.poses.shape[0]):
        z = G.data.depth[k].reshape(H, W)
        X = (G.data.rays.reshape(H, W, 3) * z[..., None]) * wrong_scale.get(k, 1.0)
        frame = Frame(k, float(k), np.zeros((H, W, 3), np.uint8), z.numpy().astype(np.float32), K)
        pm = Pointmap(X=X, C=torch.ones(H, W), rgb=torch.zeros(H, W, 3, dtype=torch.uint8))
        out.append(Keyframe(k, float(k), Sim3(G.poses[k]).matrix().numpy(), K, pm, frame))
    return out


def test_anchoring_pulls_a_wrongly_scaled_keyframe_back_to_metric():
    # Keyframe 3's prediction is 30 % too large (a bad pass the scale site missed). Without the anchor
    # the Sim(3) solve explains it by scaling that keyframe (s ≈ 1.3: the map is consistent but not
    # metric there); with it the depths along its rays are the sensor's and the keyframe stays metric.
    G = make_graph(8, H=48, W=64, loops=2, seed=0)
    keyframes = _synthetic_keyframes(G, {3: 1.3})
    P = perturb(G.poses, 0.005, 0.01, 0.0, seed=1)
    cfg = BackendConfig(max_iter=20)
    anchored = solve_graph(P, keyframe_data(keyframes, anchor=True, device=CPU), G.edges, [0], cfg)
    free = solve_graph(P, keyframe_data(keyframes, anchor=False, device=CPU), G.edges, [0], cfg)
    s_anchored = float(Sim3(anchored.poses[3]).scale)
    s_free = float(Sim3(free.poses[3]).scale)
    # Measured: 1.000 and 0.770.
    assert abs(np.log(s_anchored)) < 0.01
    assert abs(np.log(s_free) + np.log(1.3)) < 0.05  # world points = s·R·X + t: s ≈ 1/1.3 undoes it


def test_the_anchored_copy_never_leaves_the_backend():
    G = make_graph(3, H=24, W=32, loop_pairs=[], seed=0)
    keyframes = _synthetic_keyframes(G, {1: 1.3})
    before = keyframes[1].pointmap.X.clone()
    keyframe_data(keyframes, anchor=True, device=CPU)
    assert torch.equal(keyframes[1].pointmap.X, before)


# -- loop closure on real frames ------------------------------------------------------------------------


def _kt0_frames():
    seq = open_sequence(KT0, calib=str(PRESET_DIR / "calib" / "icl_nuim.yaml"))
    poses = [list(map(float, line.split())) for line in (KT0 / "pose.txt").read_text().splitlines() if line.strip()]
    out = []
    for k, p in enumerate(poses):
        T = Sim3(torch.tensor(p[:3] + p[3:] + [1.0], dtype=torch.float64)).matrix().numpy()  # [t, q_xyzw]
        out.append(dataclasses.replace(seq[k], pose_gt=T))
    return out


@needs_kt0
def test_oracle_finds_the_loop_on_wide_baseline_icl_frames():
    # Keyframes from frames 2, 0, 1, 3 (each pair ~300 source frames apart): frame 3 revisits frame 0's
    # view (score 0.012 over the SIFT codebook, match fraction 0.29 >= 0.25), so the keyframe of frame 3
    # gets a loop edge to the keyframe of frame 0 besides its consecutive edge.
    frames = _kt0_frames()
    order = [2, 0, 1, 3]
    pipeline = Pipeline(load_config(None, ["model.name=oracle"]), CPU)
    for k in order:
        pipeline.step(frames[k])
    pipeline.finish()
    loops = [(e.i, e.j) for e in pipeline.backend.graph.edges if e.kind == LOOP]
    assert (1, 3) in loops
    summary = pipeline.backend.summary()
    assert summary["loop_edges"] >= 1 and summary["singular_solves"] == 0
    # Exact pointmaps: every keyframe within 1 mm of ground truth relative to the first (measured 0.2 mm).
    G0 = frames[order[0]].pose_gt
    for P, k in zip(pipeline.poses(), order):
        truth = np.linalg.inv(G0) @ frames[k].pose_gt
        assert np.linalg.norm(truth[:3, 3] - P[:3, 3]) < 1e-3


# -- relocalisation --------------------------------------------------------------------------------------


class _FailingTracks:
    """Wraps a front end so that tracking reports lost at the given steps (0-based count of predict
    calls): a deliberate, certain tracker failure (ICP may "track" across a jump with a wrong pose)."""

    def __init__(self, frontend, lost_steps: set[int]):
        self._frontend = frontend
        self._lost = lost_steps
        self.step = -1

    def __getattr__(self, name):
        return getattr(self._frontend, name)

    def predict(self, frame, keyframe):
        self.step += 1
        return self._frontend.predict(frame, keyframe)

    def track(self, prediction, keyframe, T_init, T_prev):
        track = self._frontend.track(prediction, keyframe, T_init, T_prev)
        if self.step in self._lost:
            return dataclasses.replace(track, ok=False, reason="forced by the test")
        return track


def _failing_pipeline(cfg, lost_steps: set[int]) -> Pipeline:
    """A pipeline (and its backend) driving the configured front end wrapped in `_FailingTracks`."""
    predictor = make_predictor(cfg, CPU)
    return Pipeline(cfg, CPU, predictor, frontend=_FailingTracks(make_frontend(cfg, CPU, predictor), lost_steps))


ICL = SHARED_DATA / "icl_nuim_livingroom1_clean_first100"
needs_icl = pytest.mark.skipif(not ICL.is_dir(), reason="../shared/data/icl_nuim_livingroom1_clean_first100 is not present")


def _run_kidnapped(sets=()):
    """Frames 0-39, then the camera is back at frame 3 (frames 40-99 and 0-2 dropped) and goes on to 14;
    tracking is forced lost at the jump and the two frames after it."""
    seq = open_sequence(ICL, calib=str(PRESET_DIR / "calib" / "augmented_icl_nuim.yaml"))
    keep = list(range(0, 40)) + list(range(3, 15))
    pipeline = _failing_pipeline(load_config(None, ["model.name=sensor", *sets]), {39, 40, 41})  # step 39 = frame 3 again
    results = [pipeline.step(seq[i]) for i in keep]
    pipeline.finish()
    poses = pipeline.poses()
    # The revisited frames' poses against their own first-pass poses (same images: same place).
    revisit = [float(np.linalg.norm((np.linalg.inv(poses[i]) @ poses[40 + k])[:3, 3])) for k, i in enumerate(keep[40:])]
    return pipeline, results[40:], revisit


@needs_icl
def test_relocalisation_recovers_after_dropped_frames():
    # The lost frames query the keyframe database (SIFT), get a relative pose from feature RANSAC + ICP
    # against the retrieved keyframe, pass the strict 0.3 match fraction, and become keyframes at the
    # relocalised pose; tracking continues from there, not from the stale pre-loss pose.
    pipeline, results, revisit = _run_kidnapped()
    assert [r.status for r in results[:3]] == [RELOCALISED] * 3
    assert pipeline.stats.relocalisations == 3
    summary = pipeline.backend.summary()
    assert summary["reloc_successes"] == 3 and summary["reloc_edges"] >= 3
    # Measured 0.2 mm: the same images relocalise onto the same place (ICP on exact synthetic depth).
    assert max(revisit) < 0.01
    # Without relocalisation the lost frames stay at the pre-loss pose, 53 cm away (measured).
    pipeline_off, results_off, revisit_off = _run_kidnapped(("reloc.enabled=false",))
    assert [r.status for r in results_off[:3]] == [LOST] * 3
    assert max(revisit_off[:3]) > 0.2
    # ... until the keyframe re-initialised there at the stale pose finds keyframe 0 again by SIFT
    # retrieval: the loop edge (sensor loop closure, CPU only) pulls the frames after it back
    # (measured median 0.27 cm).
    assert pipeline_off.backend.summary()["loop_edges"] >= 1
    assert np.median(revisit_off[3:]) < 0.01


@needs_tum
def test_relocalisation_of_the_two_view_front_end():
    # The oracle (exact two-view passes) on fr1/rpy: frames 0-29, then back at frame 2 with tracking
    # forced lost for three frames. Relocalisation takes its initial pose from one pass against the
    # retrieved keyframe (rigid alignment of that keyframe's points seen from both cameras).
    seq = open_sequence(TUM)
    keep = list(range(0, 30)) + list(range(2, 10))
    pipeline = _failing_pipeline(load_config(None, ["model.name=oracle"]), {29, 30, 31})
    results = [pipeline.step(seq[i]) for i in keep]
    pipeline.finish()
    assert [r.status for r in results[30:33]] == [RELOCALISED] * 3
    poses = pipeline.poses()
    revisit = [float(np.linalg.norm((np.linalg.inv(poses[i]) @ poses[30 + k])[:3, 3])) for k, i in enumerate(keep[30:])]
    assert max(revisit) < 0.002  # measured 0.25 mm


# -- modes ---------------------------------------------------------------------------------------------------


@needs_tum
def test_single_thread_mode_is_deterministic_and_thread_mode_agrees(tmp_path):
    def run(name, *sets):
        out = tmp_path / name
        args = ["-q", "run", str(TUM), "--model", "oracle", "--out", str(out)]
        for s in sets:
            args += ["--set", s]
        assert main(args) == 0
        return out

    a, b = run("a"), run("b")
    assert (a / "trajectory.txt").read_bytes() == (b / "trajectory.txt").read_bytes()
    assert (a / "keyframes.txt").read_bytes() == (b / "keyframes.txt").read_bytes()
    t = run("thread", "backend.mode=thread")
    summary = json.loads((t / "summary.json").read_text())
    assert summary["backend"]["mode"] == "thread" and summary["backend"]["solves"] >= 1
    gt = read_tum(TUM / "groundtruth.txt")
    # The oracle is exact: both modes stay at the sub-millimetre level of the front end (3 mm bound).
    for out in (a, t):
        assert ape(gt, read_tum(out / "keyframes.txt"), align="sim3", max_diff=0.02).rmse < 0.003


# -- bad input ----------------------------------------------------------------------------------------------


def test_a_bad_codebook_or_confidence_map_stops_the_run_before_any_frame(tmp_path, capsys):
    bad = tmp_path / "codebook.npz"
    bad.write_bytes(b"not a codebook")
    out = tmp_path / "out"
    assert main(["-q", "run", "--out", str(out), "--set", f"retrieval.codebook={bad}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0]
    assert not out.exists()
    phi = tmp_path / "phi.txt"
    phi.write_text("# not a map\n1 2\n")
    assert main(["-q", "run", "--model", "oracle", "--out", str(out), "--set", "data.max_frames=5",  # GT: 0-4
                 "--set", f"backend.confidence_map={phi}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(phi) in err[0]
    assert not out.exists()
