"""Typed, frozen configuration: defaults < YAML file (with a ``base:`` chain) < ``--set`` < CLI flags.

Every section is a frozen dataclass; each field carries its meaning and unit in
``metadata["doc"]``. Components receive the section they need (``Tracker(cfg.tracking, device)``);
nothing reads a global configuration.

YAML files hold one mapping per section (``data: {stride: 2}``). A file may name a parent with
``base: other.yaml`` (relative to the file); parents are loaded first and the child is deep-merged
on top. Unknown sections or keys are an error that lists the valid ones.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import yaml

from .errors import ConfigError
from .device import DeviceName


def _doc(text: str, **kwargs: Any) -> Any:
    """A dataclass field with a documented meaning (and unit)."""
    return field(metadata={"doc": text}, **kwargs)


@dataclass(frozen=True)
class DataConfig:
    """How a sequence is read and brought to network resolution."""

    format: str | None = _doc(
        "Dataset layout (tum, 7scenes, 3dmatch, replica, eth3d, icl, folder) or source (realsense: a RealSense "
        "recording or camera); null = detect from marker files (a source claims its recordings and URLs).",
        default=None,
    )
    calib: str | None = _doc(
        "Calibration YAML (fx fy cx cy depth_scale [distortion]); null = the sequence's own.", default=None
    )
    stride: int = _doc("Use every stride-th frame of the sequence (frames).", default=1)
    max_frames: int | None = _doc("Stop after this many processed frames; null = all.", default=None)
    long_side: int = _doc("Network input: the image's long side is resized to this (pixels).", default=512)
    multiple: int = _doc("Network input: both sides are centre-cropped to a multiple of this (pixels).", default=16)
    colour_calib: str | None = _doc(
        "Colour camera calibration YAML (fx fy cx cy [distortion] translation [rotation]) for datasets whose colour "
        "is not registered to depth (7-Scenes): colour is resampled into the depth camera through the depth image.",
        default=None,
    )

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"data.stride must be >= 1, got {self.stride}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"data.max_frames must be >= 1 or null, got {self.max_frames}")
        if self.multiple < 1 or self.long_side < self.multiple:
            raise ConfigError(f"data.long_side ({self.long_side}) must be >= data.multiple ({self.multiple}) >= 1")


@dataclass(frozen=True)
class ModelConfig:
    """Which predictor produces pointmaps."""

    name: Literal["pow3r", "sensor", "oracle"] = _doc(
        "Front end: pow3r (network, needs a checkpoint), sensor (depth back-projection, no network) "
        "or oracle (exact pointmaps from sensor depth and ground-truth poses).",
        default="sensor",
    )
    checkpoint: str | None = _doc(
        "Path to Pow3R_ViTLarge_BaseDecoder_512_linear.pth (the user's own download; the CLI also reads "
        "POW3RMAP_CHECKPOINT).",
        default=None,
    )
    priors: Literal["none", "intrinsics", "cond"] = _doc(
        "Priors given to Pow3R: cond = normalised sensor depth + mask and the ray image of K (the paper's "
        "setting), intrinsics = rays only, none = images only (ablation rows L1-L3).",
        default="cond",
    )
    precision: Literal["auto", "fp32", "bf16", "fp16"] = _doc(
        "Network precision: the dtype the encoder and decoders compute in, under autocast (heads always fp32); "
        "auto = bf16 on CUDA, on the CPU fp32 (or the weights' dtype when model.weights_dtype is reduced).",
        default="auto",
    )
    weights_dtype: Literal["auto", "float32", "bfloat16", "float16"] = _doc(
        "Dtype the network's weights are stored in, cast once at load; the heads (downstream_head1/2) keep float32 "
        "weights, as upstream runs them in fp32 with autocast off. auto = the compute dtype on CUDA (bfloat16 under "
        "the default precision: 1.04 GiB of weights instead of 2.07, and no fp32 -> bf16 cast of every weight on "
        "every pass, which autocast would otherwise redo each time), float32 on the CPU (the outputs stay those of "
        "the fp32 weights there; bf16 weights pay off only on CPUs with bf16 matrix units, so opt in after "
        "python -m pow3rmap.tools.bench_network). Reduced weights need a reduced precision of the same dtype.",
        default="auto",
    )
    compile: bool = _doc(
        "torch.compile the encoder and the decoders (inductor, static shapes): the first pass at each image size "
        "compiles (tens of seconds on a GPU, minutes on a CPU), later ones run fused kernels. Needs a C++ compiler "
        "on the CPU and Triton on CUDA.",
        default=False,
    )

    def __post_init__(self) -> None:
        reduced = {"bfloat16": "bf16", "float16": "fp16"}.get(self.weights_dtype)
        if reduced is None:
            return
        if self.precision == "fp32":
            raise ConfigError(f"model.weights_dtype {self.weights_dtype} cannot compute in model.precision fp32 "
                              f"(the weights have lost those bits): use precision {reduced} or auto, or "
                              "weights_dtype float32")
        if self.precision not in ("auto", reduced):
            raise ConfigError(f"model.weights_dtype {self.weights_dtype} with model.precision {self.precision} "
                              f"would round every weight twice: use precision {reduced} or auto")


@dataclass(frozen=True)
class IcpConfig:
    """Point-to-plane ICP on projective association (the sensor front end; ``hybrid.icp`` for hybrid frames)."""

    iterations: tuple[int, ...] = _doc(
        "Gauss-Newton iterations per pyramid level, coarse to fine; its length is the number of levels.",
        default=(10, 6, 4),
    )
    huber: float = _doc("Huber threshold on the point-to-plane distance (metres).", default=0.05)
    gate: float = _doc("Associations whose depth differs by more than this are rejected (metres).", default=0.07)
    depth_max: float = _doc("Sensor depth beyond this is ignored by ICP (metres).", default=6.0)
    normal_filter: int = _doc(
        "Bilateral kernel applied to the depth that normals are computed from (pixels); 0 = raw depth.", default=5
    )
    normal_sigma: float = _doc("Range sigma of that bilateral filter (metres).", default=0.05)
    max_cost_rise: float = _doc(
        "Lost when the finest-level RMSE rises by more than this fraction over its iterations.", default=0.05
    )
    cost_floor: float = _doc(
        "A cost rise counts only when the finest-level RMSE ends above this (metres): on clean synthetic depth the "
        "RMSE is float32 rounding (~1e-7 m) and its jitter is no sign of divergence.",
        default=1e-4,
    )
    min_inlier_fraction: float = _doc("Lost when fewer valid pixels than this fraction are inliers.", default=0.30)
    target: Literal["keyframe", "local_model"] = _doc(
        "Sensor front end: what a frame is aligned with. keyframe = the current keyframe's depth (the paper's "
        "frame-to-keyframe structure); local_model = the depth of the last model_keyframes keyframes rendered at "
        "the frame's predicted pose (frame-to-model, as KinectFusion).",
        default="keyframe",
    )
    model_keyframes: int = _doc("Keyframes rendered into the local model (icp.target local_model).", default=3)

    def __post_init__(self) -> None:
        if not self.iterations or min(self.iterations) < 1:
            raise ConfigError(f"icp.iterations must be a non-empty list of positive integers, got {self.iterations}")
        if self.model_keyframes < 1:
            raise ConfigError(f"icp.model_keyframes must be >= 1, got {self.model_keyframes}")
        if self.huber <= 0 or self.gate <= 0 or self.depth_max <= 0:
            raise ConfigError("icp.huber, icp.gate and icp.depth_max must be > 0 (metres)")
        if self.normal_filter < 0 or (self.normal_filter > 0 and self.normal_sigma <= 0):
            raise ConfigError(f"icp.normal_filter must be >= 0 (pixels) and icp.normal_sigma > 0 (metres) when it is "
                              f"on, got {self.normal_filter} and {self.normal_sigma}")


@dataclass(frozen=True)
class FeaturePoseConfig:
    """Sensor front end: a second, feature-based pose for a frame (SIFT matches to the keyframe, lifted by the
    frame's depth, PnP RANSAC), which checks ICP and restarts it when ICP converged to the wrong place."""

    when: Literal["suspect", "always", "lost", "never"] = _doc(
        "When the feature pose is computed: suspect = when ICP is lost or its overlap would make the frame a "
        "keyframe (the frames that moved furthest from the keyframe, where ICP's start is worst), always = every "
        "frame, lost = only when ICP is lost, never = ICP from the motion prior alone.",
        default="suspect",
    )
    agree_px: float = _doc(
        "ICP and feature poses agree when the frame's points moved by each land within this median distance in "
        "the keyframe image (pixels at network resolution); a frame whose ICP pose disagrees is re-tracked from "
        "the feature pose, and lost when that does not agree either.",
        default=20.0,
    )
    min_inliers: int = _doc("Fewest RANSAC inliers for a feature pose ('not enough support' below).", default=20)
    unverified_min_overlap: float = _doc(
        "A suspect frame whose feature pose has not enough support keeps its ICP pose only when ICP's inlier "
        "fraction is at least this (0..1); below it the frame is lost. ICP's false tracks measured on TUM fr1/rpy "
        "gaps had 0.34-0.44 overlap, but correct tracks that low occur too, so overlap alone cannot tell them "
        "apart: below 0.5 an unchecked track is not trusted (a lost frame costs a relocalisation, a wrong one "
        "the map).",
        default=0.5,
    )
    max_features: int = _doc(
        "SIFT features per image for the feature pose (strongest first); retrieval indexes the strongest "
        "retrieval.max_features of them. 1000 finds 82 inliers where 300 find 12 (kitchen, 30 cm apart).",
        default=1000,
    )

    def __post_init__(self) -> None:
        if self.agree_px <= 0 or self.min_inliers < 6 or self.max_features < 6:
            raise ConfigError("feature_pose.agree_px must be > 0, feature_pose.min_inliers and "
                              "feature_pose.max_features >= 6 (PnP needs 6)")


@dataclass(frozen=True)
class GeometryPoseConfig:
    """Sensor front end: a pose from the depth's geometry alone (FPFH features, RANSAC), used where the colour
    gives the feature pose too little support (feature check, loop verification, relocalisation), and the
    test of whether a frame's geometry constrains ICP at all (docs/sensor_tracking.md)."""

    enabled: bool = _doc("Use geometric registration where SIFT has too little support.", default=True)
    voxel: float = _doc("Voxel size the depth is down-sampled to before normals and FPFH (metres); FPFH's radius "
                        "is 5 voxels.", default=0.05)
    depth_max: float = _doc("Depth beyond this is left out of the geometric features (metres).", default=4.0)
    inlier_voxels: float = _doc("RANSAC inlier distance, in voxels.", default=1.5)
    min_inliers: int = _doc("Fewest RANSAC inliers (down-sampled points) for a geometric pose.", default=100)
    min_fitness: float = _doc("Smallest fraction of the frame's down-sampled points that the geometric pose "
                              "places within the inlier distance of the other frame's (0..1).", default=0.3)
    ransac_iterations: int = _doc("RANSAC iterations at most (it stops earlier at 0.999 confidence).",
                                  default=5000)
    weak_ratio: float = _doc(
        "A pose direction is unconstrained when its eigenvalue of the point-to-plane normal matrix (points "
        "centred, rotations scaled by their spread) is below this fraction of the largest. One plane leaves 3, "
        "two planes 1.", default=0.01)
    min_texture: int = _doc(
        "A keyframe with fewer SIFT features than this has too little texture for retrieval: its loop "
        "candidates, and a lost frame's relocalisation candidates, come from the poses (nearby keyframes whose "
        "view overlaps) and are verified geometrically.", default=100)
    nearby: int = _doc("Candidates taken from the poses for such a keyframe or lost frame.", default=3)
    nearby_min_overlap: float = _doc(
        "Fraction of a keyframe's points (at the current poses) that must fall inside a candidate's view.",
        default=0.3)

    def __post_init__(self) -> None:
        if self.voxel <= 0 or self.depth_max <= 0 or self.inlier_voxels <= 0 or self.min_inliers < 3:
            raise ConfigError("geometry_pose.voxel, depth_max and inlier_voxels must be > 0, min_inliers >= 3")
        if not 0 <= self.min_fitness <= 1 or not 0 < self.weak_ratio < 1 or not 0 <= self.nearby_min_overlap <= 1:
            raise ConfigError("geometry_pose.min_fitness and nearby_min_overlap must be in [0, 1], weak_ratio in (0, 1)")


@dataclass(frozen=True)
class HybridConfig:
    """The hybrid variant (paper Sec. III-G): every ``every``-th processed frame is tracked by point-to-plane
    ICP of its sensor depth against the current keyframe's canonical pointmap instead of a network pass.
    Defaults are the paper's ICP settings."""

    enabled: bool = _doc("Track alternate frames by ICP (two-view front ends only; CLI --mode hybrid).", default=False)
    every: int = _doc("Every every-th processed frame is an ICP frame (2 = alternate frames).", default=2)
    kernel: Literal["torch", "open3d"] = _doc(
        "torch = pow3rmap's point-to-plane ICP with the paper's rules (normals away from depth steps > 5 %, "
        "normal-angle gate); open3d = Open3D's odometry kernel (faster on a CPU, no normal-angle gate).",
        default="torch",
    )
    normal_angle_deg: float = _doc("Correspondences whose normals differ by more than this are rejected (degrees; "
                                   "torch kernel only).", default=30.0)
    icp: IcpConfig = _doc(
        "The ICP of ICP frames, as the sensor front end's icp section (target and model_keyframes do not apply); "
        "max_cost_rise and min_inlier_fraction decide when a frame falls back to a network pass. Defaults are the "
        "paper's ICP settings.",
        default_factory=lambda: HYBRID_ICP,
    )

    def __post_init__(self) -> None:
        if self.every < 2:
            raise ConfigError(f"hybrid.every must be >= 2 (every-th frame by ICP), got {self.every}")


# The paper's ICP settings for hybrid frames (Sec. III-G): fewer iterations and a tighter Huber threshold than
# the sensor front end's, whose frames have no network pass to fall back on.
HYBRID_ICP = IcpConfig(iterations=(6, 4, 3), huber=0.02, gate=0.10, depth_max=6.0, normal_filter=5, normal_sigma=0.05,
                       max_cost_rise=0.05, cost_floor=1e-4, min_inlier_fraction=0.30)


@dataclass(frozen=True)
class SitesConfig:
    """Where sensor depth enters the estimator (paper Sec. III-B); each site is an ablation switch."""

    scale: bool = _doc("Scale site: rescale every pass to the sensor depth (paper Eq. 1).", default=True)
    scale_min_pixels: int = _doc("Passes with fewer valid depth pixels than this stay unscaled.", default=50)
    anchor: bool = _doc(
        "Anchor site: before each backend solve, keyframe depths are replaced along their rays by the sensor "
        "depth where it has data (paper Sec. III-E); needs the scale site.",
        default=True,
    )

    def __post_init__(self) -> None:
        if self.anchor and not self.scale:
            raise ConfigError("sites.anchor needs sites.scale (the paper disables anchoring when scale is disabled); "
                              "set sites.anchor=false as well")


@dataclass(frozen=True)
class MatchingConfig:
    """Projective matching of pointmaps in ray space (paper Sec. III-C; docs/tracking.md §Projective matching)."""

    max_iter: int = _doc("Levenberg-Marquardt iterations per pixel.", default=10)
    lambda_init: float = _doc("Initial LM damping (dimensionless).", default=1e-8)
    converged: float = _doc("A match is accepted when its squared ray error is below this (unit rays).", default=1e-6)
    max_distance: float = _doc("Matches whose 3D points are farther apart than this are rejected (metres).",
                               default=0.10)


@dataclass(frozen=True)
class TrackingConfig:
    """Frame-to-keyframe tracking: the starting pose, and the Sim(3) solve from matched pointmaps
    (paper Sec. III-D, Eq. 3-4)."""

    init: Literal["previous", "constant_velocity"] = _doc(
        "Starting pose of each frame (both front ends): the previous frame's pose relative to the keyframe, "
        "or that pose moved on by the last inter-frame motion.",
        default="constant_velocity",
    )
    sigma_pixel: float = _doc("Standard deviation of the reprojection residual (pixels).", default=1.0)
    sigma_log_depth: float = _doc("Standard deviation of the log-depth residual (dimensionless).", default=10.0)
    huber: float = _doc("Huber threshold on whitened residuals (standard deviations).", default=1.345)
    max_iter: int = _doc("Gauss-Newton iterations at most.", default=50)
    rel_cost_tol: float = _doc("Stop when the cost changes by less than this fraction.", default=1e-3)
    step_tol: float = _doc("Stop when the update's norm is below this (tangent units).", default=1e-3)
    check_every: int = _doc(
        "Convergence is tested every this many iterations on CUDA, where each test is a device-to-host "
        "sync; on the CPU every iteration is tested.",
        default=5,
    )
    min_match_fraction: float = _doc("Lost when fewer than this fraction of pixels survive matching.", default=0.05)
    min_depth: float = _doc("Points closer than this to a camera are not used (metres).", default=1e-3)


@dataclass(frozen=True)
class KeyframeConfig:
    """When a frame becomes a keyframe."""

    min_overlap: float = _doc(
        "Sensor front end: a new keyframe when the ICP inlier fraction against the current keyframe "
        "drops below this (0..1).",
        default=0.75,
    )
    omega_threshold: float = _doc(
        "Two-view front ends: a new keyframe when ω_k (the smaller of the fraction of keyframe pixels matched "
        "and the fraction of distinct frame pixels they hit) drops below this.",
        default=0.333,
    )
    map_only: bool = _doc(
        "Store map-only keyframes (geometry for the map, no estimator state; paper III-F), in every front end.",
        default=True,
    )
    map_only_omega: float = _doc("Two-view front ends: a tracked frame with omega_threshold <= ω_k < this becomes "
                                 "map-only.", default=0.45)
    map_only_overlap: float = _doc(
        "Sensor front end: a tracked frame whose ICP overlap with its keyframe is min_overlap <= overlap < this "
        "becomes map-only (it sees a part of the scene its keyframe does not).",
        default=0.9,
    )
    map_only_min_gap: int = _doc("At least this many input frames between two map-only keyframes.", default=5)
    map_only_max: int = _doc("At most this many map-only keyframes per sequence.", default=200)
    reinit_after_lost: int = _doc(
        "After this many consecutive lost frames, the next frame with valid depth starts a new keyframe "
        "at the predicted pose (frames).",
        default=3,
    )


@dataclass(frozen=True)
class MapConfig:
    """The fused point cloud written at the end of a run."""

    conf_threshold: float = _doc("Points with confidence at or below this are left out.", default=0.5)
    voxel_size: float = _doc("Voxel down-sampling of the fused cloud (metres); 0 = keep every point.", default=0.01)
    depth_max: float = _doc("Keyframe points farther than this from their camera are left out (metres).", default=6.0)


@dataclass(frozen=True)
class TsdfConfig:
    """TSDF fusion of the map for mesh export (Open3D VoxelBlockGrid, marching cubes)."""

    mesh_at_end: bool = _doc("`run` also writes mesh.ply (TSDF of the final map) and surface.ply (its vertices as a "
                             "cloud) into its output folder (`run --no-mesh` sets false).", default=True)
    voxel_size: float = _doc("Voxel edge (metres).", default=0.01)
    trunc_voxels: float = _doc("Truncation distance in voxels (3 measured best of 3, 4 and 6 on ICL and the kitchen).",
                               default=3.0)
    depth_max: float = _doc("Depth beyond this is not fused (metres).", default=4.0)
    conf_threshold: float = _doc("Pixels with confidence at or below this are not fused.", default=0.5)
    weight_threshold: float = _doc(
        "Marching cubes keeps voxels whose weight exceeds this; each fused view adds 1, so 0.5 keeps surface "
        "seen once and 1.5 only surface seen twice.",
        default=0.5,
    )
    block_count: int = _doc("Voxel blocks allocated up front (16³ voxels, ~80 KiB each); the hash map grows "
                            "beyond it when needed.", default=4000)
    clean: bool = _doc("Clean the mesh with pymeshlab (duplicates, small components) when it is installed.",
                       default=True)
    decimate_to_faces: int | None = _doc("Quadric decimation to at most this many faces; null = none.",
                                         default=None)


@dataclass(frozen=True)
class OracleConfig:
    """Perturbations of the oracle predictor (exact pointmaps from sensor depth and GT poses)."""

    confidence: float = _doc("Confidence of every pixel with sensor depth (Pow3R's scale: >= 1).", default=2.0)
    global_scale: float = _doc("Unknown global scale multiplying every prediction (1 = metric).", default=1.0)
    scale_error: float = _doc("Std. dev. of the per-pass log-scale error (0 = none).", default=0.0)
    point_noise: float = _doc("Std. dev. of Gaussian noise added to every point (metres).", default=0.0)
    outlier_fraction: float = _doc("Fraction of points displaced as outliers (0..1).", default=0.0)
    outlier_distance: float = _doc("Distance an outlier is displaced by, in a random direction (metres).",
                                   default=0.5)
    hole_fraction: float = _doc("Fraction of pixels whose prediction has confidence 0 (0..1).", default=0.0)
    seed: int = _doc("Seed of the perturbations (runs are reproducible).", default=0)


@dataclass(frozen=True)
class BackendConfig:
    """The global Sim(3) optimisation over keyframes (paper Sec. III-E, Eq. 5-7)."""

    enabled: bool = _doc("Run the backend after every new keyframe (false = front end only).", default=True)
    mode: Literal["single", "thread"] = _doc(
        "single = the front end waits for each solve (deterministic, the paper's evaluation mode); "
        "thread = solves run on a background thread behind the same interface.",
        default="single",
    )
    solve: Literal["auto", "every_keyframe", "on_loop"] = _doc(
        "When to solve: every_keyframe (the paper), on_loop (only when a loop or relocalisation edge arrives); "
        "auto = every_keyframe for two-view front ends, on_loop for the sensor front end, whose consecutive edges "
        "already hold the ICP estimates (a solve would only re-fit them from pixel correspondences).",
        default="auto",
    )
    scope: Literal["local", "global"] = _doc(
        "What a solve optimises. local: the keyframes the new edges touch and their graph neighbours within "
        "backend.local_hops, every other keyframe that shares an edge with them held fixed, so the work per keyframe "
        "does not grow with the map; a loop or relocalisation edge that the current poses do not explain "
        "(median reprojection error above backend.global_px) gets a global solve instead. global: every solve "
        "optimises all keyframes over all edges (the paper).",
        default="local",
    )
    scale: Literal["auto", "free", "fixed"] = _doc(
        "free: every keyframe's scale is optimised with its pose (Sim(3), the paper); fixed: scales are held (SE(3)); "
        "auto = fixed for the sensor front end, whose depth is metric (a free scale drifts there by several per cent "
        "between loop closures and bends the fused map), free for the two-view front ends.",
        default="auto",
    )
    local_hops: int = _doc("A local solve frees the new edges' keyframes and their neighbours this many edges away.",
                           default=2)
    global_px: float = _doc(
        "A new loop or relocalisation edge whose median reprojection error at the current poses exceeds this "
        "(pixels) is not explained by them: the solve is global.", default=6.0)
    redundant_px: float = _doc(
        "A near loop candidate (backend.redundant_hops) is redundant when its measured relative pose moves the new "
        "keyframe's points by at most this much (median, pixels) from where the current poses put them.",
        default=1.0)
    redundant_hops: int = _doc(
        "A loop candidate already joined to the new keyframe by a path of at most this many edges gets no edge when "
        "its measured relative pose agrees with the current poses within backend.redundant_px (the graph already "
        "holds that constraint); sensor front end only, whose candidates get a relative pose before any edge "
        "(0 = an edge for every verified candidate, the paper).", default=3)
    max_correspondences: int | None = _doc(
        "Correspondences kept per edge direction, spread evenly over the matched pixels (after pixel_stride); "
        "0 = all of them (the paper); null = 1024 for the sensor front end and 8192 for the two-view front ends, "
        "whose per-pixel network noise wants more averaging (7 DoF per edge either way).", default=None)
    sigma_pixel: float = _doc("Reprojection residual std. dev. (pixels).", default=1.0)
    sigma_log_depth: float = _doc("Log-depth residual std. dev. σ_z^g (dimensionless; 10 in tracking).", default=0.1)
    huber: float = _doc("Huber threshold on whitened residuals.", default=1.345)
    max_iter: int = _doc("Gauss-Newton iterations per solve (per new keyframe).", default=10)
    step_tol: float = _doc("Stop when the update's norm over all poses is below this (tangent units).", default=1e-6)
    cost_tol: float = _doc(
        "Stop when a Gauss-Newton step lowers the robust cost by less than this fraction of it (a step that raises "
        "it is undone).", default=1e-3)
    q_min: float = _doc("Correspondences are kept when their calibrated confidence Q exceeds this (Eq. 7).",
                        default=1.5)
    confidence_map: str | None = _doc(
        "File with the 1024-knot quantile map φ of Eq. 7 (pow3rmap/tools/fit_confidence_map.py); null = the shipped default.",
        default=None,
    )
    min_match_fraction: float = _doc(
        "A loop edge is added when the smaller of its two match fractions is at least this (ω_l).", default=0.25
    )
    pixel_stride: int | None = _doc(
        "Keep the correspondences of every stride-th pixel row and column in the backend (1 = all pixels); "
        "null = 1 for network front ends (the paper) and 4 for the sensor front end, whose CPU users would "
        "otherwise wait seconds per loop closure (12k correspondences per edge direction still over-determine "
        "7 DoF).",
        default=None,
    )
    min_depth: float = _doc("Points closer than this are not used (metres).", default=1e-6)
    edge_chunk: int = _doc("Most directed edges linearised together (bounds the solve's working memory).",
                           default=64)
    chunk_correspondences: int | None = _doc(
        "Padded correspondences linearised at once (~350 B each): the solve's working memory is one such chunk, "
        "whatever the graph's size; null = 65536 on the CPU (cache-sized), 2097152 on a GPU (~0.7 GB).",
        default=None)
    solve_cache_mb: int = _doc(
        "A solve keeps its chunks' fixed planes (28 B per correspondence) between iterations up to this many MiB "
        "and rebuilds the rest each iteration (0 = always rebuild).", default=256)
    solve_on: Literal["auto", "host", "device"] = _doc(
        "Where each Gauss-Newton step's reduced (pose) system is assembled and factorised. host: SciPy assembly "
        "and CHOLMOD (cholespy) in host memory; device: torch assembly on the keyframes' device, then a dense "
        "Cholesky there (torch.linalg.cholesky_ex) up to backend.dense_solve_max_dim unknowns, else CHOLMOD "
        "through cholespy on device tensors (its factorisation runs on the host, its triangular solves on the "
        "device); auto = device on a GPU, host on the CPU (device on the CPU exists to test that path there).",
        default="auto")
    dense_solve_max_dim: int = _doc(
        "The device path factorises densely while the reduced system has at most this many unknowns (7 per free "
        "keyframe; 4096 = 585 keyframes, a 128 MiB float64 matrix); larger systems go to sparse CHOLMOD (0 = always "
        "sparse).", default=4096)

    def __post_init__(self) -> None:
        if self.max_iter < 0 or (self.pixel_stride is not None and self.pixel_stride < 1) or self.edge_chunk < 1:
            raise ConfigError("backend.max_iter must be >= 0, backend.pixel_stride and backend.edge_chunk >= 1")
        if self.chunk_correspondences is not None and self.chunk_correspondences < 1:
            raise ConfigError("backend.chunk_correspondences must be >= 1 or null")
        if self.solve_cache_mb < 0 or self.dense_solve_max_dim < 0:
            raise ConfigError("backend.solve_cache_mb and backend.dense_solve_max_dim must be >= 0")
        if self.cost_tol < 0:
            raise ConfigError("backend.cost_tol must be >= 0")
        if self.local_hops < 0 or self.redundant_hops < 0 or self.global_px <= 0 or self.redundant_px < 0:
            raise ConfigError("backend.local_hops and backend.redundant_hops must be >= 0, backend.global_px > 0, "
                              "backend.redundant_px >= 0")
        if self.max_correspondences is not None and 0 < self.max_correspondences < 7 or (
                self.max_correspondences is not None and self.max_correspondences < 0):
            raise ConfigError("backend.max_correspondences must be 0 (all), >= 7 (a Sim(3) has 7 DoF) or null")
        if self.sigma_pixel <= 0 or self.sigma_log_depth <= 0 or self.huber <= 0:
            raise ConfigError("backend.sigma_pixel, backend.sigma_log_depth and backend.huber must be > 0")


@dataclass(frozen=True)
class RetrievalConfig:
    """Image retrieval for loop closure and relocalisation (ASMK; paper Sec. III-E; docs/backend.md §Retrieval)."""

    enabled: bool = _doc("Query the keyframe database for loop candidates on every new keyframe.", default=True)
    features: Literal["auto", "tokens", "sift"] = _doc(
        "Local features indexed: tokens = Pow3R encoder tokens of an unconditioned pass (needs a codebook fitted "
        "with `pow3rmap fit-codebook`), sift = OpenCV SIFT (a codebook ships with pow3rmap); auto = tokens for "
        "the pow3r model, sift otherwise.",
        default="auto",
    )
    codebook: str | None = _doc(
        "Codebook file from `pow3rmap fit-codebook`; null = the shipped SIFT codebook (tokens need one).",
        default=None,
    )
    k: int = _doc("Candidates retrieved per query.", default=3)
    min_score: float | None = _doc(
        "Minimum ASMK similarity score of a candidate; null = 0.005 for tokens (the paper) and 0.002 for SIFT, "
        "whose scores run lower (views 10 frames apart score 0.003-0.015 with the shipped codebook, unrelated "
        "datasets at most 0.0023); candidates are verified geometrically (match fractions) either way.",
        default=None,
    )
    max_features: int = _doc("Local features kept per image (strongest first).", default=300)
    min_gap: int = _doc(
        "Loop candidates must be at least this many keyframes older than the query (the previous keyframe is "
        "always connected).",
        default=1,
    )

    def __post_init__(self) -> None:
        if self.k < 1 or self.max_features < 1 or self.min_gap < 1:
            raise ConfigError("retrieval.k, retrieval.max_features and retrieval.min_gap must be >= 1")


@dataclass(frozen=True)
class RelocConfig:
    """Relocalisation when tracking is lost (paper Sec. III-E)."""

    enabled: bool = _doc("Try to relocalise lost frames against the keyframe database.", default=True)
    min_match_fraction: float = _doc("Every (strict) candidate must clear this match fraction.", default=0.3)
    strict: bool = _doc("true = every retrieved candidate must pass; false = at least one (ETH3D).", default=True)
    recover_keyframes: int = _doc(
        "A relocalised frame is also matched with this many of the keyframes made just before the loss, so the "
        "backend corrects what they drifted (0 = only the retrieved ones).", default=3)


@dataclass(frozen=True)
class SourceConfig:
    """How frames reach the pipeline: read ahead on a background thread, and from which streams."""

    prefetch: int = _doc(
        "Frames read ahead of the tracker on a background thread (decode, undistortion and resizing overlap "
        "tracking); 0 = read on the tracking thread.",
        default=4,
    )
    realtime: bool = _doc(
        "Keep up with the source's frame rate (CLI --realtime): when tracking falls behind, the oldest read-ahead "
        "frame is dropped for the newest (at most 8 in a row; counted in summary.json dropped_frames). "
        "Recordings and folders are then played at their time stamps' pace; without it every frame is processed.",
        default=False,
    )
    color_topic: str | None = _doc("ROS bags: the colour image topic; null = the bag's only colour topic.",
                                   default=None)
    depth_topic: str | None = _doc("ROS bags: the depth image topic; null = the bag's only depth topic.",
                                   default=None)

    def __post_init__(self) -> None:
        if self.prefetch < 0:
            raise ConfigError(f"source.prefetch must be >= 0, got {self.prefetch}")
        if self.realtime and self.prefetch == 0:
            raise ConfigError("source.realtime drops frames from the read-ahead queue: it needs source.prefetch >= 1")


@dataclass(frozen=True)
class ResumeConfig:
    """Continue a finished run's map with a new sequence (CLI --resume RUN_DIR, --map FILE)."""

    map: str | None = _doc("The map.npz to continue (--resume RUN_DIR sets RUN_DIR/map.npz); null = a new map.",
                           default=None)
    window: int = _doc("Frames of the new sequence that may try to relocalise against the map before on_fail "
                       "applies (CLI --resume-window).", default=30)
    on_fail: Literal["stop", "new_map"] = _doc(
        "When no frame of the window relocalises: stop (one line, exit 2, nothing written) or start a new map "
        "disconnected from the old one (both are written; a later loop closure may join them).",
        default="stop",
    )
    strict: bool = _doc(
        "Relocalising against the resumed map: true = every retrieved candidate must pass (reloc.strict), false = "
        "at least one. A session's first frame sees one part of a map that its retrieval's top candidates may "
        "span more widely (measured on the 7-Scenes kitchen halves: strict refused 30 frames in a row whose best "
        "candidate matched).",
        default=False,
    )

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ConfigError(f"resume.window must be >= 1, got {self.window}")


@dataclass(frozen=True)
class ViewerConfig:
    """The live web viewer of ``run --viewer`` (its address is CLI only: --viewer PORT, --viewer-host)."""

    max_rate_hz: float = _doc(
        "At most this many page updates a second (camera, path, new keyframes together). Each update makes the page "
        "draw for a moment, so the rate, not the map's size, sets what an open page costs; measured in "
        "docs/performance.md (a page drawn in software on the run's own 2 CPU cores: 0.6-1.0 of a core at 1 Hz, "
        "1.65 cores at 5 Hz).",
        default=2.0,
    )
    points_per_keyframe: int = _doc(
        "About this many confident points of each keyframe and map-only keyframe are sent to the page (between "
        "this and twice this): a regular subsample.",
        default=20000,
    )
    image_stride: int = _doc("The current frame's image in the camera frustum at 1/image_stride resolution.",
                             default=4)

    def __post_init__(self) -> None:
        if not self.max_rate_hz > 0:
            raise ConfigError(f"viewer.max_rate_hz must be > 0, got {self.max_rate_hz}")
        if self.points_per_keyframe < 1:
            raise ConfigError(f"viewer.points_per_keyframe must be >= 1, got {self.points_per_keyframe}")
        if self.image_stride < 1:
            raise ConfigError(f"viewer.image_stride must be >= 1, got {self.image_stride}")


@dataclass(frozen=True)
class RuntimeConfig:
    """Where and how the computation runs."""

    device: DeviceName = _doc("Compute device; auto = CUDA when present, else CPU.", default="auto")
    threads: int | None = _doc("CPU threads for torch; null = torch's default.", default=None)
    deterministic: bool = _doc(
        "`run` gives byte-identical outputs run to run on the CPU (wall times aside): Open3D's kernels run on one "
        "thread, whose sums have one order. Costs the sensor front end's ICP 36 -> 59 ms per frame on a 2-core CPU; "
        "false = Open3D's threads (runs differ by ~1e-7 m). CUDA kernels stay non-deterministic either way.",
        default=True,
    )
    profile: bool = _doc(
        "Synchronise the device at every stage boundary (`run --profile`), so that stage_ms in summary.json is each "
        "stage's own work on CUDA, where kernels run asynchronously (without it a stage's GPU time lands in the next "
        "stage that waits for its results: the network's in scale). Costs the overlap of host and device; on the CPU "
        "stage times are exact either way and nothing changes.",
        default=False,
    )


@dataclass(frozen=True)
class Config:
    """The whole run configuration, one attribute per section."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    feature_pose: FeaturePoseConfig = field(default_factory=FeaturePoseConfig)
    geometry_pose: GeometryPoseConfig = field(default_factory=GeometryPoseConfig)
    sites: SitesConfig = field(default_factory=SitesConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    map: MapConfig = field(default_factory=MapConfig)
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    hybrid: HybridConfig = field(default_factory=HybridConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    reloc: RelocConfig = field(default_factory=RelocConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    source: SourceConfig = field(default_factory=SourceConfig)
    resume: ResumeConfig = field(default_factory=ResumeConfig)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)

    def __post_init__(self) -> None:
        # Rules across sections: rejected at start, with the reason.
        if self.hybrid.enabled and self.model.name == "sensor":
            raise ConfigError("hybrid mode alternates network passes with ICP frames; the sensor model has no "
                              "network (use --model pow3r or oracle, or drop --mode hybrid)")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (YAML/JSON serialisable)."""
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        """The resolved configuration as YAML text, loadable by `load_config`."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


# ------------------------------------------------------------------------------------------------
# Loading


def load_config(
    path: str | Path | None = None,
    overrides: Sequence[str] = (),
    flags: Mapping[str, Any] | None = None,
) -> Config:
    """Build a `Config`.

    Args:
        path: optional YAML file (may chain ``base:`` files).
        overrides: ``section.key=value`` strings; values are parsed as YAML scalars/lists.
        flags: ``{"section.key": value}`` from dedicated CLI options; applied last, ``None`` values skipped.

    Raises:
        ConfigError: unreadable file, unknown section/key (the message lists the valid ones), bad value type.
    """
    tree: dict[str, Any] = {}
    if path is not None:
        tree = _load_yaml_chain(Path(path), seen=())
        _build(tree, str(path))  # validate this layer so errors name the file
    set_tree: dict[str, Any] = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or "." not in key:
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        section, _, name = key.strip().partition(".")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {key}: value {raw!r} is not valid YAML ({exc.problem})") from None
        _set_nested(set_tree.setdefault(section, {}), name, value)
    _build(set_tree, "--set")
    flag_tree: dict[str, Any] = {}
    for key, value in (flags or {}).items():
        if value is not None:
            section, _, name = key.partition(".")
            _set_nested(flag_tree.setdefault(section, {}), name, value)
    return _build(_deep_merge(_deep_merge(tree, set_tree), flag_tree), "command line")


def _set_nested(tree: dict[str, Any], dotted: str, value: Any) -> None:
    """``tree["icp"]["huber"] = value`` for ``dotted`` = ``icp.huber`` (a key of a nested section)."""
    *parents, leaf = dotted.split(".")
    for name in parents:
        child = tree.get(name)
        if not isinstance(child, dict):
            child = tree[name] = {}
        tree = child
    tree[leaf] = value


# Keys naming files: a relative path inside a configuration file is relative to that file (as base:
# is), so presets can point at each other wherever the command is run from.
_FILE_KEYS = (("data", "calib"), ("data", "colour_calib"), ("model", "checkpoint"), ("backend", "confidence_map"), ("retrieval", "codebook"),
              ("resume", "map"))


def _resolve_file_paths(tree: dict[str, Any], path: Path) -> None:
    for section, key in _FILE_KEYS:
        values = tree.get(section)
        if isinstance(values, dict) and isinstance(values.get(key), str) and values[key]:
            if not Path(values[key]).expanduser().is_absolute():
                values[key] = str((path.parent / values[key]).resolve())


def _load_yaml_chain(path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    resolved = path.resolve()
    if resolved in seen:
        raise ConfigError("base: chain is circular", path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read configuration ({exc.strerror})", path) from None
    try:
        tree = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML ({getattr(exc, 'problem', exc)})", path) from None
    if not isinstance(tree, dict):
        raise ConfigError("a configuration file must hold a mapping of sections", path)
    _resolve_file_paths(tree, path)
    base = tree.pop("base", None)
    if base is None:
        return tree
    if not isinstance(base, str):
        raise ConfigError("base: must be a file name", path)
    parent = _load_yaml_chain((path.parent / base), seen + (resolved,))
    return _deep_merge(parent, tree)


def _deep_merge(parent: dict[str, Any], child: dict[str, Any]) -> dict[str, Any]:
    out = dict(parent)
    for key, value in child.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _build(tree: dict[str, Any], source: str) -> Config:
    hints = typing.get_type_hints(Config)
    valid_sections = [f.name for f in dataclasses.fields(Config)]
    sections: dict[str, Any] = {}
    for name, values in tree.items():
        if name not in hints:
            raise ConfigError(f"{source}: unknown section '{name}'; valid sections: {', '.join(valid_sections)}")
        if values is None:
            values = {}
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section '{name}' must be a mapping of keys")
        sections[name] = _build_section(hints[name], name, values, source)
    return Config(**sections)


def _build_section(cls: type, section: str, values: dict[str, Any], source: str, base: Any = None) -> Any:
    """The section ``cls`` from ``values``; keys it does not name keep ``base``'s values (a nested section's
    defaults) or the class defaults."""
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in values.items():
        if key not in hints:
            raise ConfigError(f"{source}: unknown key '{section}.{key}'; {_moved(cls, section, key)}valid keys of "
                              f"'{section}': {', '.join(valid)}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):  # a nested section, e.g. hybrid.icp
            if value is None:
                value = {}
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: '{section}.{key}' must be a mapping of keys")
            default = next(f for f in dataclasses.fields(cls) if f.name == key).default_factory()  # type: ignore[misc]
            kwargs[key] = _build_section(tp, f"{section}.{key}", value, source, base=default)
        else:
            kwargs[key] = _coerce(value, tp, f"{section}.{key}", source)
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError as exc:  # a range check in __post_init__: say where the value came from
        raise ConfigError(f"{source}: {exc}") from None


def _moved(cls: type, section: str, key: str) -> str:
    """'it is now section.sub.key; ' when ``key`` belongs to a nested section of ``cls`` (old flat names)."""
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp) and key in {g.name for g in dataclasses.fields(tp)}:
            return f"it is now '{section}.{f.name}.{key}'; "
    return ""


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Check `value` against the annotation `tp`, converting int->float and list->tuple."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except ConfigError as exc:
                errors.append(exc)
        raise errors[0]
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{source}: {key} must be one of {', '.join(map(str, args))}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{source}: {key} must be a list, got {value!r}")
        inner = args[0] if args else Any
        return tuple(_coerce(v, inner, key, source) for v in value)
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {key} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {key} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {key} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {key} must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {tp!r} for {key}")  # a bug in this module, not user input


def describe() -> str:
    """Every section and key with its default and documentation (for ``pow3rmap config --list``)."""
    lines = []
    for sec in dataclasses.fields(Config):
        lines.append(f"{sec.name}:")
        _describe_fields(typing.get_type_hints(Config)[sec.name], "", lines)
    return "\n".join(lines)


def _describe_fields(cls: type, prefix: str, lines: list[str], defaults: Any = None) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if defaults is not None:
            default = getattr(defaults, f.name)
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if dataclasses.is_dataclass(hints[f.name]):
            lines.append(f"  {prefix}{f.name}:  # {f.metadata.get('doc', '')}")
            _describe_fields(hints[f.name], f"{prefix}{f.name}.", lines, default)
        else:
            lines.append(f"  {prefix}{f.name}: {default!r}  # {f.metadata.get('doc', '')}")
