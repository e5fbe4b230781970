"""``eval panel --ray``: a real Ray cluster on this machine (two logical GPUs) gives the local pool's rows."""

import json
import math
import os
import secrets
import shutil
import socket
import subprocess
import sys
import time

import pytest

from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.eval.panel import run_panel
from pow3rmap.testing import BUNDLED_SAMPLE

ray = pytest.importorskip("ray", reason="Ray is the optional extra 'ray' (pip install 'pow3rmap[ray]')")

BUNDLED_PANEL = PRESET_DIR / "panels" / "bundled.yaml"
# Everything but timing and where it ran must agree between the two executors.
TIMING = {"wall_s", "fps"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A Ray head on this machine with 2 logical GPUs and token authentication (Ray's default)."""
    if shutil.which("ray") is None:
        pytest.skip("the 'ray' command is not on PATH")
    home = tmp_path_factory.mktemp("ray")
    token = home / "auth_token"
    token.write_text(secrets.token_hex(32))
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token)}
    port = _free_port()
    # --block: the head lives as this one process tree, so stopping it stops only our cluster (`ray stop`
    # would stop every Ray process on the machine, a developer's own cluster included).
    log = open(home / "head.log", "w")
    head = subprocess.Popen(["ray", "start", "--head", "--block", f"--port={port}", "--num-cpus=2", "--num-gpus=2",
                             "--disable-usage-stats", "--include-dashboard=false"],
                            env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 180
        while "Ray runtime started" not in (home / "head.log").read_text():
            assert head.poll() is None and time.monotonic() < deadline, (home / "head.log").read_text()[-2000:]
            time.sleep(0.5)
        yield f"127.0.0.1:{port}", env
    finally:
        head.terminate()
        try:
            head.wait(timeout=120)
        except subprocess.TimeoutExpired:
            head.kill()
        log.close()


def test_the_bundled_panel_on_ray_gives_the_local_rows(cluster, tmp_path):
    address, env = cluster
    local = run_panel(BUNDLED_PANEL, tmp_path / "local")
    out = tmp_path / "ray"
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "-q", "eval", "panel", str(BUNDLED_PANEL), "--out",
                           str(out), "--ray", address], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads((out / "results.json").read_text())["sequences"]
    assert [r["name"] for r in rows] == [r.name for r in local]
    for row, ref in zip(rows, local):
        assert row["status"] == "ok"
        for key, value in vars(ref).items():
            if key in TIMING or key == "extra":
                continue
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(row[key]), key
            else:
                # Runs with Open3D's threads differ by ~1e-7 m (its ICP sums in another order); 1 µm allows for that.
                assert row[key] == pytest.approx(value, abs=1e-6), key
        # Each run held exactly one of the cluster's GPUs (Ray's CUDA_VISIBLE_DEVICES for the task).
        assert row["extra"]["cuda_visible_devices"] in {"0", "1"}
    assert (out / "runs" / "icl_sample" / "summary.json").is_file()


def test_the_checkpoint_variable_reaches_the_tasks(cluster, tmp_path):
    # The workers were started without it; a pow3r run must still be told where the checkpoint is.
    address, env = cluster
    panel = tmp_path / "p.yaml"
    panel.write_text(f"sequences:\n  - {{name: s, path: {BUNDLED_SAMPLE}, model: pow3r}}\n")
    missing = tmp_path / "not_downloaded.pth"
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "-q", "eval", "panel", str(panel), "--out",
                           str(tmp_path / "out"), "--ray", address], env={**env, "POW3RMAP_CHECKPOINT": str(missing)},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (row,) = json.loads((tmp_path / "out" / "results.json").read_text())["sequences"]
    assert row["status"] == "failed" and str(missing) in row["error"]


def test_a_cluster_without_gpus_is_refused_before_anything_runs(tmp_path):
    from pow3rmap.errors import Pow3rmapError

    ray.init(address="local", num_cpus=1, num_gpus=0, include_dashboard=False, log_to_driver=False)
    try:
        with pytest.raises(Pow3rmapError, match="has no GPU"):
            run_panel(BUNDLED_PANEL, tmp_path / "out", ray_address="local")
    finally:
        ray.shutdown()
    assert not (tmp_path / "out").exists()
