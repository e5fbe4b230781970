"""`pow3rmap export --colmap / --nerfstudio` (pow3rmap/mapping/splat.py, splat_sources.py), read back by readers we
did not write: pycolmap for the COLMAP model, Pillow for the images and depth PNGs, plyfile for the cloud. nerfstudio
itself does not install here without replacing torch and opencv (it pins opencv-python-headless 4.10, viser 0.2.7 and
gsplat), so transforms.json is checked against nerfstudio's camera convention by hand: a frame whose pose is worked
out on paper, and nerfstudio's own ray formula (cameras.py: ``(x + 0.5 - cx) / fx``, ``-(y + 0.5 - cy) / fy``,
``-1``, rotated by the transform's columns) landing on the points pow3rmap back-projects."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.testing import BUNDLED_SAMPLE, REPO, SHARED_DATA

pycolmap = pytest.importorskip("pycolmap")
from PIL import Image  # noqa: E402  (Pillow comes with matplotlib)

TUM = SHARED_DATA / "tum_fr1_rpy_first30"
SEQUENCES = [pytest.param((BUNDLED_SAMPLE, 40), id="bundled"), pytest.param(
    (TUM, 30), id="tum", marks=pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present"))]


@pytest.fixture(scope="module", params=SEQUENCES)
def run(request, tmp_path_factory):
    seq, frames = request.param
    out = tmp_path_factory.mktemp("splat") / "run"
    assert main(["-q", "run", str(seq), "--out", str(out), "--max-frames", str(frames), "--no-mesh"]) == 0
    return out


def _rows(path):
    """{timestamp: (mark, position)} of a TUM file pow3rmap wrote, its '# <mark>' rows included."""
    rows = {}
    for line in path.read_text().splitlines():
        t = line.split()
        if t[:2] == ["#", "timestamp"]:
            continue
        mark, t = (t[1], t[2:]) if t[0] == "#" else ("", t)
        rows[float(t[0])] = (mark, np.array([float(x) for x in t[1:4]]))
    return rows


def _cam_from_world(image):
    return image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world  # pycolmap 4 / 3


def _check_model(folder, run, expected_stamps):
    """pycolmap reads the model; camera centres are the trajectory's; map points project inside the images that
    list them, in front, at the depth of the exported depth PNG (median within 2 cm)."""
    rec = pycolmap.Reconstruction(str(folder / "sparse" / "0"))
    summary = json.loads((run / "summary.json").read_text())
    H, W = summary["image_size"]
    assert len(rec.cameras) == 1
    camera = rec.cameras[1]
    assert camera.model_name == "PINHOLE" and (camera.width, camera.height) == (W, H)
    transforms = json.loads((folder / "transforms.json").read_text())
    stamp_of = {f["file_path"].split("/")[-1]: f["timestamp"] for f in transforms["frames"]}
    trajectory, keyframes = _rows(run / "trajectory.txt"), _rows(run / "keyframes.txt")
    assert sorted(stamp_of[im.name] for im in rec.images.values()) == sorted(expected_stamps)
    for image in rec.images.values():
        mark, position = trajectory[stamp_of[image.name]]
        assert mark == "" and np.abs(image.projection_center() - position).max() < 1e-6
        if stamp_of[image.name] in keyframes:
            assert np.abs(image.projection_center() - keyframes[stamp_of[image.name]][1]).max() < 1e-6
    ids = np.array(sorted(rec.points3D))
    xyz = np.array([rec.points3D[i].xyz for i in ids])
    row = {int(i): k for k, i in enumerate(ids)}
    for pid in ids[:: max(1, len(ids) // 300)].tolist():  # tracks and POINTS2D lines agree (a sample of points)
        track = rec.points3D[pid].track.elements
        assert len(track) >= 1
        assert all(rec.images[e.image_id].points2D[e.point2D_idx].point3D_id == pid for e in track)
    errors, listed = [], 0
    for image in rec.images.values():
        observed = image.get_observation_points2D()  # the 2D points of images.txt that name a map point
        X = xyz[[row[o.point3D_id] for o in observed]]
        pose = _cam_from_world(image)
        X = X @ pose.rotation.matrix().T + pose.translation
        xy = camera.img_from_cam(X)
        assert (X[:, 2] > 0).all() and (xy >= 0).all() and (xy[:, 0] < W).all() and (xy[:, 1] < H).all()
        assert np.abs(np.array([o.xy for o in observed]) - xy).max() < 1e-6
        depth = np.asarray(Image.open(folder / "depths" / image.name))
        assert depth.dtype == np.uint16 and depth.shape == (H, W)
        d = depth[xy[:, 1].astype(int), xy[:, 0].astype(int)] / 1000.0
        assert (d > 0).all()
        errors.append(np.abs(X[:, 2] - d))
        listed += len(observed)
    errors = np.concatenate(errors)
    assert listed == sum(len(p.track.elements) for p in rec.points3D.values()) > 1000
    assert np.median(errors) < 0.02
    return rec, transforms, np.median(errors)


def _export(run, *args) -> int:
    return main(["-q", "export", str(run), *args])


def test_keyframes_and_every_frame_read_back_by_pycolmap(run, tmp_path):
    out = tmp_path / "kf"
    assert _export(run, "--colmap", str(out), "--nerfstudio", str(out), "--points", "20000") == 0
    keyframes = [t for t, (mark, _) in _rows(run / "keyframes.txt").items() if not mark]
    rec, transforms, median = _check_model(out, run, keyframes)
    assert len(rec.points3D) <= 20000
    every = tmp_path / "all"
    assert _export(run, "--colmap", str(every), "--nerfstudio", str(every), "--all-frames", "--points", "20000") == 0
    posed = [t for t, (mark, _) in _rows(run / "trajectory.txt").items() if not mark]
    rec_all, _, _ = _check_model(every, run, posed)
    assert len(rec_all.images) == len(posed) > len(rec.images)
    # A keyframe's image re-read from the sequence is the one map.npz holds: the run's own preprocessing.
    for image in rec.images.values():
        a, b = Image.open(out / "images" / image.name), Image.open(every / "images" / image.name)
        assert a.size == (transforms["w"], transforms["h"]) and np.array_equal(np.asarray(a), np.asarray(b))
        assert np.array_equal(np.asarray(Image.open(out / "depths" / image.name)),
                              np.asarray(Image.open(every / "depths" / image.name)))


def test_transforms_json_follows_nerfstudio_s_convention(run, tmp_path):
    from plyfile import PlyData

    from pow3rmap.mapping.store import MapSnapshot

    out = tmp_path / "ns"
    assert _export(run, "--nerfstudio", str(out), "--points", "5000") == 0
    assert not (out / "sparse").exists()
    t = json.loads((out / "transforms.json").read_text())
    assert t["camera_model"] == "PINHOLE" and t["depth_unit_scale_factor"] == 0.001
    assert t["ply_file_path"] == "sparse_pc.ply" and len(PlyData.read(str(out / "sparse_pc.ply"))["vertex"]) <= 5000
    snap = MapSnapshot.load(run / "map.npz")
    K = snap.K[0]
    assert (t["fl_x"], t["fl_y"], t["cx"], t["cy"]) == (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
    for frame in t["frames"]:
        i = int(np.flatnonzero(snap.timestamp == frame["timestamp"])[0])
        c2w = np.array(frame["transform_matrix"])
        depth = np.asarray(Image.open(out / frame["depth_file_path"])).astype(np.float64) * t["depth_unit_scale_factor"]
        v, u = np.nonzero(depth)
        v, u, d = v[::997], u[::997], depth[v[::997], u[::997]]
        # nerfstudio's ray through pixel (u, v), and the point at depth d along the camera's viewing axis (-z).
        direction = np.stack([(u + 0.5 - t["cx"]) / t["fl_x"], -(v + 0.5 - t["cy"]) / t["fl_y"], -np.ones_like(d)], 1)
        ns_points = (direction * d[:, None]) @ c2w[:3, :3].T + c2w[:3, 3]
        # pow3rmap's back-projection of the same pixels (integer pixel centres) at its own pose.
        X = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], 1)
        ours = X @ snap.T_WC[i][:3, :3].T + snap.T_WC[i][:3, 3]
        assert np.abs(ns_points - ours).max() < 1e-9


def test_a_frame_worked_out_by_hand():
    from pow3rmap.mapping.splat import View, opengl_camera_to_world, write_splat

    # A camera at (1, 2, 3) looking along world +x with world +z up: OpenCV axes x = -y_w, y = -z_w, z = +x_w.
    T = np.array([[0.0, 0.0, 1.0, 1.0], [-1.0, 0.0, 0.0, 2.0], [0.0, -1.0, 0.0, 3.0], [0.0, 0.0, 0.0, 1.0]])
    # OpenGL: x right (-y_w), y up (+z_w), z back (-x_w).
    assert np.array_equal(opengl_camera_to_world(T), [[0, 0, -1, 1], [-1, 0, 0, 2], [0, 1, 0, 3], [0, 0, 0, 1]])
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    view = View(7, 0.25, T, K, np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 2.0, np.float32))
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "hand"
        # The point 2 m ahead of the camera, 0.1 m to its right (world -y): pixel centre x = 31.5 + 5 (+0.5).
        write_splat({folder: ("colmap", "nerfstudio")}, [view], np.array([[3.0, 1.9, 3.0]]), np.array([[9, 8, 7]], np.uint8))
        rec = pycolmap.Reconstruction(str(folder / "sparse" / "0"))
        image = rec.images[1]
        assert np.allclose(image.projection_center(), [1, 2, 3], atol=1e-12)
        assert np.allclose(image.points2D[0].xy, [37.0, 24.0]) and rec.points3D[1].color.tolist() == [9, 8, 7]
        t = json.loads((folder / "transforms.json").read_text())
        assert (t["cx"], t["cy"], t["w"], t["h"]) == (32.0, 24.0, 64, 48)
        assert t["frames"][0]["transform_matrix"] == [[0, 0, -1, 1], [-1, 0, 0, 2], [0, 1, 0, 3], [0, 0, 0, 1]]
        assert np.asarray(Image.open(folder / "depths" / "frame_000007.png")).max() == 2000


def test_marked_frames_are_never_exported(tmp_path):
    run = tmp_path / "run"
    assert main(["-q", "run", "--out", str(run), "--max-frames", "40", "--no-mesh"]) == 0
    lines = (run / "trajectory.txt").read_text().splitlines()
    lines[6] = "# lost " + lines[6]  # frame 5
    (run / "trajectory.txt").write_text("\n".join(lines) + "\n")
    kf = (run / "keyframes.txt").read_text().splitlines()
    assert len(kf) == 3
    kf[2] = "# disconnected " + kf[2]
    (run / "keyframes.txt").write_text("\n".join(kf) + "\n")
    assert _export(run, "--colmap", str(tmp_path / "kf")) == 0
    assert sorted(p.name for p in (tmp_path / "kf" / "images").iterdir()) == ["frame_000000.png"]
    assert _export(run, "--colmap", str(tmp_path / "all"), "--all-frames") == 0
    names = sorted(p.name for p in (tmp_path / "all" / "images").iterdir())
    assert len(names) == 39 and "frame_000005.png" not in names


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "pow3rmap.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, timeout=600)


def test_a_gone_sequence_or_a_full_folder_is_one_line_and_exit_2(tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(BUNDLED_SAMPLE, seq)
    run = tmp_path / "run"
    assert main(["-q", "run", str(seq), "--out", str(run), "--max-frames", "6", "--no-mesh"]) == 0
    shutil.rmtree(seq)
    r = _cli("export", str(run), "--colmap", str(tmp_path / "out"), "--all-frames", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "summary.json" in r.stderr and "is gone" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing half-written, no staging left
    assert _export(run, "--colmap", str(tmp_path / "out")) == 0  # the keyframes need no sequence
    r = _cli("export", str(run), "--nerfstudio", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 2 and "new or empty folder" in r.stderr and "Traceback" not in r.stderr
    r = _cli("export", str(run), "--all-frames", cwd=tmp_path)
    assert r.returncode == 2 and "--colmap or --nerfstudio" in r.stderr


def test_the_mapper_exports_its_keyframes(tmp_path):
    import pow3rmap
    from pow3rmap.io.datasets import open_sequence

    seq = open_sequence(BUNDLED_SAMPLE, max_frames=40)
    cal = seq.calibration
    with pow3rmap.Mapper(depth_noise__model=cal.depth_noise or "auto") as m:
        for i in range(len(seq)):
            rgb, depth = seq.raw_images(i)
            m.track(rgb, depth, cal.K(), timestamp=float(seq.stamps[i]))
        m.save(tmp_path / "run")
        assert m.export_colmap(tmp_path / "colmap") == tmp_path / "colmap"
        m.export_nerfstudio(tmp_path / "ns")
        keyframes = [p.timestamp for p in m.poses() if p.index in (0, 32)]
    # The mapper's run folder holds the same map: its CLI export is the same model.
    assert _export(tmp_path / "run", "--colmap", str(tmp_path / "cli")) == 0
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        assert (tmp_path / "colmap/sparse/0" / name).read_bytes() == (tmp_path / "cli/sparse/0" / name).read_bytes()
    assert (tmp_path / "ns" / "transforms.json").is_file()
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0"))
    assert len(rec.images) == len(keyframes) == 2
    r = _cli("export", str(tmp_path / "run"), "--colmap", str(tmp_path / "x"), "--all-frames", cwd=tmp_path)
    assert r.returncode == 2 and "pow3rmap.Mapper" in r.stderr
