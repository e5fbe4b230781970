"""The ``pow3rmap`` command line: a thin shell over the library.

Only this module configures logging handlers, prints, and turns errors into exit codes:
``Pow3rmapError`` → one line ``pow3rmap: error: …`` on stderr and exit 2; Ctrl-C → exit 130.
Heavy imports (torch, open3d, cv2) happen inside the sub-commands so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
from pathlib import Path
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from .version import __version__
from .device import DEVICE_NAMES
from .errors import Pow3rmapError, Terminated

log = logging.getLogger("pow3rmap")

MODELS = ("pow3r", "sensor", "oracle")
# Folder formats (`pow3rmap.io.datasets.FORMATS`), then sources (`registered_sources`): recordings and cameras.
FORMATS = ("tum", "7scenes", "3dmatch", "replica", "eth3d", "icl", "folder", "realsense", "rosbag")


# ------------------------------------------------------------------------------------------------
# Flags that set configuration keys


@dataclass(frozen=True)
class ConfigFlag:
    """A dedicated flag that sets one configuration key: ``dest`` is its argparse destination; ``value`` turns
    the parsed arguments into the key's value (None: the flag was not given, the key keeps its value)."""

    dest: str
    key: str
    value: Callable[[argparse.Namespace], Any] | None = None

    def of(self, args: argparse.Namespace) -> Any:
        return self.value(args) if self.value is not None else getattr(args, self.dest, None)


def _true_or_none(dest: str) -> Callable[[argparse.Namespace], Any]:
    return lambda args: True if getattr(args, dest, False) else None


def _resume_map(args: argparse.Namespace) -> str | None:
    if getattr(args, "map", None):
        return args.map
    return str(Path(args.resume) / "map.npz") if getattr(args, "resume", None) else None


# The flags applied over --config and --set (load_config's ``flags``), in that order; their help names the keys.
CONFIG_FLAGS = (
    ConfigFlag("stride", "data.stride"),
    ConfigFlag("max_frames", "data.max_frames"),
    ConfigFlag("format", "data.format"),
    ConfigFlag("calib", "data.calib"),
    ConfigFlag("colour_calib", "data.colour_calib"),
    ConfigFlag("model", "model.name"),
    ConfigFlag("checkpoint", "model.checkpoint",
               lambda args: getattr(args, "checkpoint", None) or os.environ.get("POW3RMAP_CHECKPOINT")),
    ConfigFlag("device", "runtime.device"),
    ConfigFlag("profile", "runtime.profile", _true_or_none("profile")),
    ConfigFlag("mode", "hybrid.enabled", lambda args: None if getattr(args, "mode", None) is None
               else args.mode == "hybrid"),
    ConfigFlag("no_mesh", "tsdf.mesh_at_end", lambda args: False if getattr(args, "no_mesh", False) else None),
    ConfigFlag("realtime", "source.realtime", _true_or_none("realtime")),
    ConfigFlag("resume", "resume.map", _resume_map),
    ConfigFlag("resume_window", "resume.window"),
)
KEY_OF = {f.dest: f.key for f in CONFIG_FLAGS}


def config_flags(args: argparse.Namespace) -> dict[str, Any]:
    """``{"section.key": value}`` of the dedicated flags (None where not given), for `load_config`."""
    return {f.key: f.of(args) for f in CONFIG_FLAGS}


# ------------------------------------------------------------------------------------------------
# Parsers


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pow3rmap",
        description="Real-time RGB-D SLAM and dense mapping with the Pow3R two-view network.",
        parents=[_verbosity_parser(defaults=True)],
    )
    # -v/-q are accepted before and after the sub-command; sub-parsers must not reset them.
    common = _verbosity_parser(defaults=False)
    parser.add_argument("--version", action="version", version=f"pow3rmap {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    _add_run(sub, common)
    ev = sub.add_parser("eval", parents=[common], help="evaluate trajectories", description="Evaluation tools.")
    ev_sub = ev.add_subparsers(dest="eval_command", metavar="WHAT")
    ev_sub.required = True
    _add_eval_traj(ev_sub, common)
    _add_export(sub, common)
    _add_view(sub, common)
    _add_eval_panel(ev_sub, common)
    _add_eval_geometry(ev_sub, common)
    _add_eval_reference(ev_sub, common)
    _add_fit_codebook(sub, common)
    _add_config(sub, common)
    return parser


def _add_run(sub, common: argparse.ArgumentParser) -> None:
    run = sub.add_parser(
        "run",
        parents=[common],
        help="run SLAM on an RGB-D sequence",
        description="Run SLAM on an RGB-D sequence and write the trajectory, map and summary to --out. "
        "Without SEQ, runs on the small sample sequence bundled with pow3rmap.",
    )
    run.add_argument("seq", nargs="?", metavar="SEQ",
                     help="sequence folder, RealSense recording (.db3, .bag) or camera (realsense://[SERIAL]) "
                     "(default: the bundled sample)")
    run.add_argument("--out", metavar="DIR", help="output folder (default: runs/<sequence name>)")
    run.add_argument("--overwrite", action="store_true", help="replace a previous run in --out")
    run.add_argument("--model", choices=MODELS, help="predictor, and with it the front end (default from config: sensor)")
    run.add_argument("--checkpoint", metavar="PTH", help="Pow3R checkpoint for --model pow3r")
    run.add_argument("--mode", choices=("default", "hybrid"),
                     help="hybrid = alternate frames tracked by ICP instead of a network pass (paper Sec. III-G)")
    _add_config_args(run)
    _add_sampling_args(run, max_frames_help="stop after N processed frames")
    _add_device_arg(run, "compute device (default auto)")
    run.add_argument("--profile", action="store_true",
                     help="wait for the device at every stage boundary, so that summary.json's stage_ms times each "
                     f"stage's own GPU work ({KEY_OF['profile']}; costs the host/device overlap; CPU times are exact "
                     "anyway)")
    _add_layout_args(run, calib_help="calibration file: fx fy cx cy depth_scale [distortion]; or a preset, calib/NAME")
    run.add_argument("--no-mesh", action="store_true",
                     help=f"skip mesh.ply and surface.ply (the TSDF fusion of the map; {KEY_OF['no_mesh']})")
    _add_resume_args(run)
    run.add_argument("--realtime", action="store_true",
                     help="keep up with the source's frame rate: drop read-ahead frames when tracking falls behind "
                     "(counted as dropped_frames); recordings play at their time stamps' pace "
                     f"({KEY_OF['realtime']})")
    _add_viewer_args(run)
    run.add_argument("--colour-calib", metavar="YAML",
                     help="colour camera calibration for unregistered colour (7-Scenes): resampled into the depth camera")
    run.set_defaults(handler=_cmd_run)


def _add_resume_args(run: argparse.ArgumentParser) -> None:
    resume = run.add_mutually_exclusive_group()
    resume.add_argument("--resume", metavar="RUN_DIR",
                        help="continue the map of a finished run: the first frames relocalise against it and the "
                        f"outputs hold both sessions, in its world frame ({KEY_OF['resume']})")
    resume.add_argument("--map", metavar="MAP.npz", help="as --resume, naming the map file")
    run.add_argument("--resume-window", type=int, metavar="N",
                     help="frames that may try to relocalise against the resumed map "
                     f"({KEY_OF['resume_window']}, default 30)")


def _add_viewer_args(run: argparse.ArgumentParser) -> None:
    run.add_argument("--record", metavar="FILE.rrd",
                     help="write a rerun recording of the run (open with `rerun FILE.rrd`; extra: viewer)")
    run.add_argument("--viewer", nargs="?", const=8080, type=_port, metavar="PORT",
                     help="serve a live 3D view of the run at http://127.0.0.1:PORT (default 8080; 0 = a free port); "
                     "it closes when the run ends (extra: viewer-web)")
    run.add_argument("--viewer-host", metavar="HOST",
                     help="address the live viewer binds to (default 127.0.0.1, this machine only; 0.0.0.0 = every "
                     "interface: anyone who reaches this machine sees the map)")


def _add_eval_traj(ev_sub, common: argparse.ArgumentParser) -> None:
    traj = ev_sub.add_parser(
        "traj",
        parents=[common],
        help="absolute trajectory error, as evo_ape computes it",
        description="Absolute trajectory error (translation part) after timestamp association and "
        "Umeyama alignment; the RMSE equals `evo_ape tum GT EST -as` (sim3) / `-a` (se3).",
    )
    traj.add_argument("--gt", required=True, metavar="FILE", help="reference trajectory (TUM format or Open3D .log)")
    traj.add_argument("--est", required=True, metavar="FILE", help="estimated trajectory (TUM format or Open3D .log)")
    traj.add_argument("--align", choices=("sim3", "se3", "none"), default="sim3", help="alignment (default sim3)")
    traj.add_argument("--max-diff", type=float, default=0.01, metavar="S", help="association tolerance in s (0.01)")
    traj.add_argument("--offset", type=float, default=0.0, metavar="S", help="time offset added to EST stamps (0)")
    traj.add_argument("--json", action="store_true", help="print one JSON object")
    traj.set_defaults(handler=_cmd_eval_traj)


def _add_export(sub, common: argparse.ArgumentParser) -> None:
    exp = sub.add_parser(
        "export",
        parents=[common],
        help="rebuild maps from a finished run, or export it for COLMAP / nerfstudio",
        description="Rebuild the fused point cloud (and with --mesh a TSDF mesh) of a finished run from its "
        "map.npz, without re-running SLAM, or export its images, poses and map points for Gaussian-splatting and "
        "NeRF trainers (--colmap, --nerfstudio). Defaults come from the run's own config.yaml.",
    )
    exp.add_argument("run_dir", metavar="RUN_DIR", help="output folder of `pow3rmap run`")
    exp.add_argument("--pcd", metavar="PATH", help="point cloud to write, .ply or .pcd (default: "
                     "RUN_DIR/pointcloud.ply)")
    exp.add_argument("--conf-threshold", type=float, metavar="C", help="keep points with confidence above C")
    exp.add_argument("--voxel", type=float, metavar="M", help="voxel down-sampling in metres (0 = none)")
    exp.add_argument("--mesh", metavar="PATH", help="also (or only, without --pcd) write a TSDF mesh "
                     "(.ply/.obj/.glb/.gltf); settings in the tsdf config section")
    exp.add_argument("--colmap", metavar="DIR", help="write a COLMAP text model (DIR/sparse/0), the images the run "
                     "used (DIR/images) and their depth (DIR/depths) into DIR, a new or empty folder")
    exp.add_argument("--nerfstudio", metavar="DIR", help="write nerfstudio's transforms.json with the images, depth "
                     "PNGs and the map points (sparse_pc.ply) into DIR (may be --colmap's DIR)")
    exp.add_argument("--all-frames", action="store_true", help="--colmap/--nerfstudio: every posed frame instead "
                     "of the keyframes (reads the run's sequence again); marked frames never")
    exp.add_argument("--points", type=int, metavar="N", help="--colmap/--nerfstudio: at most N map points "
                     "(default 100000)")
    exp.set_defaults(handler=_cmd_export)


def _add_view(sub, common: argparse.ArgumentParser) -> None:
    view = sub.add_parser(
        "view",
        parents=[common],
        help="a rerun recording of a finished run",
        description="Write a rerun recording (.rrd) of a finished run's map and trajectory, to inspect it "
        "without a display server on this machine (`rerun FILE.rrd` anywhere; optional extra: viewer).",
    )
    view.add_argument("run_dir", metavar="RUN_DIR", help="output folder of `pow3rmap run`")
    view.add_argument("--out", required=True, metavar="FILE.rrd", help="recording to write")
    view.add_argument("--conf-threshold", type=float, metavar="C", help="keep points with confidence above C (0.5)")
    view.set_defaults(handler=_cmd_view)


def _add_eval_panel(ev_sub, common: argparse.ArgumentParser) -> None:
    panel = ev_sub.add_parser(
        "panel",
        parents=[common],
        help="run a panel of sequences and write the paper's tables",
        description="Run every sequence of PANEL.yaml (skipping finished ones unless --force), evaluate "
        "keyframe and all-frame ATE, completion, Chamfer, FPS, and write results.csv, results.json and results.md.",
    )
    panel.add_argument("panel", metavar="PANEL.yaml",
                       help="panel file (format in pow3rmap/eval/panel/spec.py), or a shipped panel: panels/NAME")
    panel.add_argument("--out", required=True, metavar="DIR", help="results and runs go here")
    panel.add_argument("--jobs", type=int, metavar="N",
                       help="sequences run at once (local pool; default 1, or one per --gpus id)")
    panel.add_argument("--gpus", metavar="ID[,ID]",
                       help="local pool: CUDA devices to share out, one per running sequence (e.g. 0,1,2,3)")
    panel.add_argument("--force", action="store_true", help="re-run sequences that already have results")
    panel.add_argument("--root", metavar="DIR", help="folder the sequence paths are relative to (overrides the panel's root)")
    panel.add_argument("--only", metavar="NAME[,NAME]", help="run only these sequences of the panel")
    panel.add_argument("--align", choices=("sim3", "se3", "none"),
                       help="how the trajectory aligns each map for Chamfer (default: the panel's align keys, else sim3)")
    panel.add_argument("--ray", metavar="ADDRESS",
                       help="run on this Ray cluster, one GPU per sequence (host:port, auto; optional extra: ray)")
    panel.set_defaults(handler=_cmd_eval_panel)


def _add_eval_geometry(ev_sub, common: argparse.ArgumentParser) -> None:
    geo = ev_sub.add_parser(
        "geometry",
        parents=[common],
        help="accuracy, completion, Chamfer and F-score of a map against a reference cloud",
        description="Compare an estimated cloud with a reference: both are subsampled with a fixed seed, "
        "nearest neighbours come from Open3D. With --est-traj and --gt-traj the estimate is first moved "
        "by the Sim(3) that aligns its (keyframe) trajectory to the ground truth, as the paper does.",
    )
    geo.add_argument("--est", required=True, metavar="PLY", help="estimated cloud (e.g. a run's pointcloud.ply)")
    geo.add_argument("--ref", required=True, metavar="PLY", help="reference cloud (e.g. from `eval reference`)")
    geo.add_argument("--est-traj", metavar="FILE", help="estimated trajectory (keyframes.txt) for alignment")
    geo.add_argument("--gt-traj", metavar="FILE", help="ground-truth trajectory for alignment")
    geo.add_argument("--align", choices=("sim3", "se3", "none"), default="sim3",
                     help="how the trajectories align the map: sim3 (the paper: rotation, translation, scale), "
                          "se3 (rigid: a metric map stays metric) or none (default sim3)")
    geo.add_argument("--refine", action="store_true",
                     help="after the trajectory alignment, refine it by rigid ICP of the map onto the reference "
                          "(Tanks and Temples' protocol): scores the map apart from its trajectory's alignment error")
    geo.add_argument("--samples", type=int, default=200_000, metavar="N", help="points per cloud (200000)")
    geo.add_argument("--threshold", type=float, default=0.05, metavar="M", help="F-score threshold in m (0.05)")
    geo.add_argument("--seed", type=int, default=0, help="subsampling seed (0)")
    geo.add_argument("--error-cloud", metavar="PLY", help="also write the estimate coloured by its error (cap 10 cm)")
    geo.add_argument("--topview", metavar="PNG", help="also plot the aligned trajectory over the GT, seen from above")
    geo.add_argument("--json", action="store_true", help="print one JSON object")
    geo.set_defaults(handler=_cmd_eval_geometry)


def _add_eval_reference(ev_sub, common: argparse.ArgumentParser) -> None:
    ref = ev_sub.add_parser(
        "reference",
        parents=[common],
        help="build a reference cloud from GT depth and GT poses",
        description="The paper's reference cloud: the sensor depth of every N-th frame at its ground-truth "
        "pose, culled at a maximum depth (4 m; use 8 for Replica).",
    )
    ref.add_argument("seq", metavar="SEQ", help="sequence folder with GT poses")
    ref.add_argument("--out", required=True, metavar="PLY", help="reference cloud to write")
    ref.add_argument("--every", type=int, default=20, metavar="N", help="use every N-th frame (20)")
    ref.add_argument("--depth-max", type=float, metavar="M",
                     help="cull beyond this depth (default 4 m, 8 m for Replica as in the paper)")
    _add_layout_args(ref, calib_help="calibration file")
    ref.set_defaults(handler=_cmd_eval_reference)


def _add_fit_codebook(sub, common: argparse.ArgumentParser) -> None:
    fit = sub.add_parser(
        "fit-codebook",
        parents=[common],
        help="fit the ASMK codebook that loop-closure retrieval needs",
        description="Fit an ASMK codebook (PCA whitening + k-means visual words) on the local features of the "
        "frames of one or more sequences: RootSIFT, or the Pow3R encoder tokens of an unconditioned pass "
        "(--features tokens, needs --checkpoint). Set retrieval.codebook to the file to use it.",
    )
    fit.add_argument("seq", nargs="+", metavar="SEQ", help="sequence folder(s)")
    fit.add_argument("--out", required=True, metavar="FILE", help="codebook file to write (.npz)")
    fit.add_argument("--features", choices=("sift", "tokens"), default="sift", help="local features (default sift)")
    fit.add_argument("--size", type=int, metavar="N", help="visual words (default 1024 for sift, 16384 for tokens)")
    fit.add_argument("--max-features", type=int, metavar="N",
                     help="features per frame (default retrieval.max_features)")
    fit.add_argument("--pca-dim", type=int, metavar="D", help="whitened dimension, a multiple of 32 (default 128)")
    _add_sampling_args(fit, max_frames_help="at most N frames per sequence")
    _add_layout_args(fit, calib_help="calibration file (for every SEQ)")
    fit.add_argument("--checkpoint", metavar="PTH", help="Pow3R checkpoint for --features tokens")
    _add_device_arg(fit, "compute device for tokens (default auto)")
    fit.add_argument("--seed", type=int, default=0, help="seed of the PCA subsample and k-means (0)")
    _add_config_args(fit)
    fit.set_defaults(handler=_cmd_fit_codebook)


def _add_config(sub, common: argparse.ArgumentParser) -> None:
    cfg = sub.add_parser(
        "config", parents=[common], help="print the resolved configuration", description="Print the resolved "
        "configuration (defaults < --config < --set) as YAML, every key with its meaning (--list), or the shipped "
        "presets (--presets)."
    )
    _add_config_args(cfg)
    shown = cfg.add_mutually_exclusive_group()
    shown.add_argument("--list", action="store_true", help="list every key with its default and meaning")
    shown.add_argument("--presets", action="store_true", help="list the shipped presets' names (for --config, "
                       "--calib and eval panel)")
    cfg.set_defaults(handler=_cmd_config)


def _verbosity_parser(defaults: bool) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "-v", "--verbose", action="count", default=0 if defaults else argparse.SUPPRESS,
        help="more log output (-vv: debug)",
    )
    group.add_argument(
        "-q", "--quiet", action="store_true", default=False if defaults else argparse.SUPPRESS,
        help="only errors; no progress bar",
    )
    return p


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="YAML", help="configuration file (may chain `base:` files), or a "
                   "shipped preset's name such as ablation/L4 (`pow3rmap config --presets`)")
    p.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override one key (repeatable)"
    )


def _add_sampling_args(p: argparse.ArgumentParser, max_frames_help: str) -> None:
    """--stride and --max-frames (data.stride, data.max_frames)."""
    p.add_argument("--stride", type=int, metavar="N", help="use every N-th frame")
    p.add_argument("--max-frames", type=int, metavar="N", help=max_frames_help)


def _add_layout_args(p: argparse.ArgumentParser, calib_help: str) -> None:
    """--format and --calib (data.format, data.calib)."""
    p.add_argument("--format", choices=FORMATS, help="dataset layout (default: detect from marker files)")
    p.add_argument("--calib", metavar="YAML", help=calib_help)


def _add_device_arg(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--device", choices=DEVICE_NAMES, help=help)


# ------------------------------------------------------------------------------------------------
# Commands


def _resolve_config(args: argparse.Namespace):
    from .config import load_config

    return load_config(args.config, args.set, config_flags(args))


def _cmd_config(args: argparse.Namespace) -> int:
    from .config import describe
    from .config.presets import preset_names

    if args.presets:
        print("\n".join(preset_names()))
        return 0
    print(describe() if args.list else _resolve_config(args).to_yaml(), end="\n")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .runner import run_sequence

    cfg = _resolve_config(args)
    with _live_viewer(args, cfg) as viewer:
        report = run_sequence(cfg, seq=args.seq, out=args.out, show_progress=not args.quiet,
                              overwrite=args.overwrite, record=args.record, viewer=viewer)
    s = report.summary
    print(f"pow3rmap: {s['frames']} frames, {s['keyframes']} keyframes, {s['lost_frames']} lost, "
          f"{s['fps']:.1f} FPS; outputs in {report.out_dir}")
    if report.output_error is not None:
        raise report.output_error  # one line naming what is missing and why, exit 2; the rest is in place
    return report.exit_code


@contextlib.contextmanager
def _live_viewer(args: argparse.Namespace, cfg):
    """The `LiveViewer` of ``--viewer`` (None without it), started before the run so that its page can be
    opened while the model loads, and closed when the run ends, however it ends."""
    if args.viewer is None:
        if args.viewer_host is not None:
            raise Pow3rmapError("--viewer-host needs --viewer [PORT]")
        yield None
        return
    from .viewer.live import DEFAULT_HOST, LiveViewer

    settings = cfg.viewer
    viewer = LiveViewer(args.viewer_host or DEFAULT_HOST, args.viewer, cfg.map.conf_threshold,
                        points_per_keyframe=settings.points_per_keyframe, max_rate_hz=settings.max_rate_hz,
                        image_stride=settings.image_stride)
    try:
        if not logging.getLogger("pow3rmap").isEnabledFor(logging.INFO):  # else the viewer's own log line says it
            print(f"pow3rmap: live viewer at {viewer.url} (it closes when the run ends)", file=sys.stderr)
        yield viewer
    finally:
        viewer.close()


def _port(text: str) -> int:
    """argparse type of --viewer: a TCP port, 0 … 65535."""
    try:
        port = int(text)
    except ValueError:
        # nargs="?" takes the next word: `run --viewer SEQ` lands here.
        raise argparse.ArgumentTypeError(f"not a port number: {text!r} (put SEQ before --viewer)") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0 … 65535, got {port}")
    return port


def _cmd_fit_codebook(args: argparse.Namespace) -> int:
    from .retrieval.fit import fit_codebook_file

    codebook = fit_codebook_file(_resolve_config(args), args.seq, args.out, args.features, args.size,
                                 args.max_features, args.pca_dim, args.seed)
    p = codebook.provenance
    print(f"pow3rmap: {codebook.kind} codebook of {codebook.size} words ({codebook.dim} -> {codebook.out_dim} "
          f"dims) from {p['descriptors']} descriptors of {p['frames']} frames written to {args.out}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .mapping.export import export_run
    from .mapping.splat import SPLAT_POINTS
    from .mapping.splat_sources import export_splat_run

    splat = args.colmap is not None or args.nerfstudio is not None
    if not splat and (args.all_frames or args.points is not None):
        raise Pow3rmapError("--all-frames and --points go with --colmap or --nerfstudio")
    if splat:
        written = export_splat_run(args.run_dir, args.colmap, args.nerfstudio, args.all_frames,
                                   SPLAT_POINTS if args.points is None else args.points)
        for folder, n in written.items():
            print(f"pow3rmap: {n['images']} images, {n['points']} map points ({n['observations']} observations) "
                  f"written to {folder}")
        if args.pcd is None and args.mesh is None:
            return 0
    for e in export_run(args.run_dir, args.pcd, args.conf_threshold, args.voxel, args.mesh):
        what = f"mesh of {e.count} faces" if e.kind == "mesh" else f"{e.count} points"
        print(f"pow3rmap: {what} from {e.entries} map entries written to {e.path}")
    return 0


def _cmd_eval_panel(args: argparse.Namespace) -> int:
    from .eval.panel import run_panel

    if args.ray is not None and (args.jobs is not None or args.gpus is not None):
        raise Pow3rmapError("--jobs and --gpus are for the local pool; with --ray the cluster's GPUs set how many "
                            "run at once")
    gpus = [g.strip() for g in args.gpus.split(",") if g.strip()] if args.gpus is not None else None
    if gpus is not None and (not gpus or not all(g.isdigit() for g in gpus)):
        raise Pow3rmapError(f"--gpus takes CUDA device ids like 0,1,2 (got {args.gpus!r})")
    jobs = args.jobs if args.jobs is not None else (len(gpus) if gpus else 1)
    if jobs < 1:
        raise Pow3rmapError("--jobs must be >= 1")
    only = [n.strip() for n in args.only.split(",") if n.strip()] if args.only is not None else None
    results = run_panel(args.panel, args.out, jobs=jobs, force=args.force, ray_address=args.ray, gpus=gpus,
                        root=args.root, only=only, show_progress=not args.quiet, align=args.align)
    failed = sum(r.status == "failed" for r in results)
    print(f"pow3rmap: {len(results)} sequences, {failed} failed; tables in {Path(args.out) / 'results.md'}")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from .viewer.recording import record_finished_run

    n = record_finished_run(args.run_dir, args.out, args.conf_threshold)
    print(f"pow3rmap: {n} map points and the trajectory recorded to {args.out}")
    return 0


def _cmd_eval_traj(args: argparse.Namespace) -> int:
    from .eval.trajectory import ape
    from .io.trajectory import read_trajectory

    gt = read_trajectory(args.gt)
    est = read_trajectory(args.est)
    result = ape(gt, est, align=args.align, max_diff=args.max_diff, offset=args.offset)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        d = result.to_dict()
        print(f"APE w.r.t. translation part (m), alignment {args.align}, {d['matched']} matched poses")
        for key in ("rmse", "mean", "median", "std", "min", "max", "sse", "scale"):
            print(f"{key:>8s}  {d[key]:.6f}")
    return 0


def _cmd_eval_geometry(args: argparse.Namespace) -> int:
    from .eval.map_score import score_map

    if (args.est_traj is None) != (args.gt_traj is None):
        raise Pow3rmapError("--est-traj and --gt-traj go together (they give the alignment)")
    if args.topview and args.est_traj is None:
        raise Pow3rmapError("--topview needs --est-traj and --gt-traj")
    d = score_map(args.est, args.ref, args.est_traj, args.gt_traj, align=args.align, refine=args.refine,
                  samples=args.samples, threshold=args.threshold, seed=args.seed, error_cloud=args.error_cloud,
                  topview=args.topview)
    if args.json:
        print(json.dumps(d))
        return 0
    print(f"geometry of {args.est} against {args.ref} ({d['samples_est']} / {d['samples_ref']} points)")
    for key in ("accuracy", "completion", "chamfer", "chamfer_rmse"):
        print(f"{key:>13s}  {d[key] * 100:.3f} cm")
    for key in ("precision", "recall", "fscore"):
        print(f"{key:>13s}  {d[key]:.4f}  (threshold {args.threshold * 100:.1f} cm)")
    if "refine_rotation_deg" in d:
        print(f"ICP refinement moved the map by {d['refine_rotation_deg']:.2f} deg, "
              f"{d['refine_translation_m'] * 100:.2f} cm")
    return 0


def _cmd_eval_reference(args: argparse.Namespace) -> int:
    from .eval.geometry import build_reference, write_cloud
    from .io.datasets import open_sequence
    from .outputs import check_writable

    if args.every < 1 or (args.depth_max is not None and args.depth_max <= 0):
        raise Pow3rmapError("--every must be >= 1 and --depth-max > 0")
    check_writable(Path(args.out), parents=True)  # before the sequence is read: a folder that refuses files
    sequence = open_sequence(args.seq, format=args.format, calib=args.calib)
    points, colours = build_reference(sequence, every=args.every, depth_max=args.depth_max)
    write_cloud(args.out, points, colours)
    print(f"pow3rmap: reference cloud of {len(points)} points from every {args.every}-th frame written to {args.out}")
    return 0


# ------------------------------------------------------------------------------------------------
# Entry point


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.DEBUG if verbose >= 2 else logging.INFO if verbose else logging.WARNING)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("pow3rmap")
    root.handlers = [h for h in root.handlers if isinstance(h, logging.NullHandler)] + [handler]
    root.setLevel(level)


def _terminate_like_ctrl_c():
    """SIGTERM (schedulers, ``docker stop``, process pools) raises `Terminated` in the main thread, so a run
    writes what it processed, as on Ctrl-C, and exits 143. Returns the previous handler (None off the main
    thread, where signals cannot be handled)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise Terminated()

    return signal.signal(signal.SIGTERM, handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    previous = _terminate_like_ctrl_c()
    try:
        return args.handler(args)
    except Pow3rmapError as exc:
        print(f"pow3rmap: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (Terminated)
        terminated = isinstance(exc, Terminated)
        print(f"pow3rmap: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return Terminated.exit_code if terminated else 130
    finally:
        if previous is not None:  # main() called in-process (tests, notebooks): leave the caller's handler
            import signal

            signal.signal(signal.SIGTERM, previous)


def entry() -> None:
    """Console-script entry (``pow3rmap``)."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    entry()
