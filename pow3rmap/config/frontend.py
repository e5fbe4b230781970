"""Configuration sections of the front ends: ICP, the feature and geometric poses, the hybrid variant, the depth
sites, matching, tracking and keyframe selection."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import ConfigError
from .schema import Section, doc, redefault
from .solver import SolverSettings


@dataclass(frozen=True)
class IcpConfig(Section, key="icp"):
    """Point-to-plane ICP on projective association (the sensor front end; ``hybrid.icp`` for hybrid frames)."""

    iterations: tuple[int, ...] = doc(
        "Gauss-Newton iterations per pyramid level, coarse to fine; its length is the number of levels.",
        ge=1, default=(10, 6, 4),
    )
    source_stride: int = doc(
        "Frame tracking aligns every this-many-th source pixel on every level but the coarsest, against every "
        "target pixel: 2 reads a quarter of the points at the same accuracy (docs/performance.md §Real time on two "
        "cores); loop and relocalisation checks align every pixel. 1 = every pixel everywhere.",
        choices=(1, 2), default=2,
    )
    converged: float = doc(
        "A pyramid level stops before its iterations are done when one step moves the pose by less than this "
        "(metres of translation and radians of rotation); 0 = every iteration.", ge=0, default=3e-4,
    )
    huber: float = doc(
        "Huber threshold on the point-to-plane distance (metres at depth_noise.reference_depth; the sensor front end "
        "scales it by σ(z)/σ(reference) elsewhere, docs/sensor_tracking.md §Depth noise).", gt=0, default=0.05)
    gate: float = doc(
        "Associations whose point-to-plane distance exceeds this are rejected (metres, scaled as icp.huber).", gt=0,
        default=0.07)
    depth_max: float = doc("Sensor depth beyond this is ignored by ICP (metres).", gt=0, default=6.0)
    normal_filter: int = doc(
        "Bilateral kernel applied to the depth that normals are computed from (pixels); 0 = raw depth.", ge=0, default=5
    )
    normal_sigma: float = doc("Range sigma of that bilateral filter (metres; > 0 when the filter is on).", ge=0,
                              default=0.05)
    max_cost_rise: float = doc(
        "Lost when the finest-level RMSE rises by more than this fraction over its iterations (0 = any rise).",
        ge=0, default=0.05
    )
    cost_floor: float = doc(
        "A cost rise counts only when the finest-level RMSE ends above this (metres): on clean synthetic depth the "
        "RMSE is float32 rounding (~1e-7 m) and its jitter is no sign of divergence.",
        ge=0, default=1e-4,
    )
    min_inlier_fraction: float = doc(
        "Lost when fewer valid pixels than this fraction are inliers (above 1 refuses every result: a hybrid "
        "frame then always falls back to its network pass).", ge=0, default=0.30)
    target: Literal["keyframe", "local_model"] = doc(
        "Sensor front end: what a frame is aligned with. keyframe = the current keyframe's depth (the paper's "
        "frame-to-keyframe structure); local_model = the depth of the last model_keyframes keyframes rendered at "
        "the frame's predicted pose (frame-to-model, as KinectFusion).",
        default="keyframe",
    )
    model_keyframes: int = doc("Keyframes rendered into the local model (icp.target local_model).", ge=1, default=3)

    def validate(self) -> None:
        if not self.iterations:  # (each is >= 1: the field's rule)
            raise ConfigError(f"icp.iterations must be a non-empty list of positive integers, got {self.iterations}")
        if self.normal_filter > 0 and not self.normal_sigma > 0:
            raise ConfigError(f"icp.normal_filter must be >= 0 (pixels) and icp.normal_sigma > 0 (metres) when it is "
                              f"on, got {self.normal_filter} and {self.normal_sigma}")


# The sensor models a calibration file may name for its camera (`depth_noise` there; `custom` needs coefficients,
# which belong in the run's configuration).
SENSOR_NOISE_MODELS = ("kinect_v1", "time_of_flight", "stereo", "uniform")


@dataclass(frozen=True)
class DepthNoiseConfig(Section, key="depth_noise"):
    """The depth sensor's axial noise σ(z) = c0 + c1·z + c2·z² (metres), which weighs every depth reading by its
    information 1/σ² wherever depth is weighed: the sensor front end's ICP and overlap, and the map's fusion
    (`pow3rmap.geometry.depth_noise` cites where each model comes from; docs/sensor_tracking.md §Depth noise)."""

    model: Literal["auto", "kinect_v1", "time_of_flight", "stereo", "uniform", "custom"] = doc(
        "auto = the sequence's calibration file's depth_noise when it names one, else kinect_v1; kinect_v1 = "
        "structured light (Kinect v1, Asus Xtion, PrimeSense; Nguyen et al. 2012), time_of_flight = Kinect v2 / "
        "Azure Kinect class (Fankhauser et al. 2015), stereo = active stereo (RealSense D400 class), uniform = every "
        "reading alike (no weighting; noise-free synthetic depth), custom = depth_noise.coefficients.",
        default="auto")
    coefficients: tuple[float, ...] = doc(
        "c0, c1, c2 of σ(z) (metres, z in metres) for model custom; σ must stay positive up to icp.depth_max.",
        length=3, default=(0.0015, 0.0, 0.002))
    reference_depth: float = doc(
        "Depth whose reading has weight 1 (metres): a threshold in metres (icp.huber) holds there and scales with "
        "σ(z)/σ(reference_depth) elsewhere.", gt=0, default=1.0)

    def validate(self) -> None:
        c = self.coefficients  # three of them: the field's rule
        if self.model == "custom":
            # The quadratic's smallest value on (0, 20] m: at an end, or at its vertex when that lies inside.
            zs = [1e-3, 20.0] + ([-c[1] / (2 * c[2])] if c[2] > 0 and 0 < -c[1] / (2 * c[2]) < 20.0 else [])
            low = min(c[0] + c[1] * z + c[2] * z * z for z in zs)
            if not low > 0:
                raise ConfigError(f"depth_noise.coefficients must give a positive σ(z) = c0 + c1 z + c2 z² for "
                                  f"0 < z <= 20 m, got {list(c)} (minimum {low:.3g} m)")


@dataclass(frozen=True)
class FeaturePoseConfig(Section, key="feature_pose"):
    """Sensor front end: a second, feature-based pose for a frame (SIFT matches to the keyframe, lifted by the
    frame's depth, PnP RANSAC), which checks ICP and restarts it when ICP converged to the wrong place."""

    when: Literal["suspect", "always", "lost", "never"] = doc(
        "When the feature pose is computed: suspect = when ICP is lost or its overlap would make the frame a "
        "keyframe (the frames that moved furthest from the keyframe, where ICP's start is worst), always = every "
        "frame, lost = only when ICP is lost, never = ICP from the motion prior alone.",
        default="suspect",
    )
    agree_px: float = doc(
        "ICP and feature poses agree when the frame's points moved by each land within this median distance in "
        "the keyframe image (pixels at network resolution); a frame whose ICP pose disagrees is re-tracked from "
        "the feature pose, and lost when that does not agree either.",
        gt=0, default=20.0,
    )
    min_inliers: int = doc("Fewest RANSAC inliers for a feature pose ('not enough support' below; PnP needs 6).", ge=6,
                           default=20)
    unverified_min_overlap: float = doc(
        "A suspect frame whose feature pose has not enough support keeps its ICP pose only when ICP's inlier "
        "fraction is at least this (0..1); below it the frame is lost (docs/performance.md, configuration "
        "choices).",
        ge=0, le=1, default=0.5,
    )
    max_features: int = doc(
        "SIFT features per image for the feature pose (strongest first); retrieval indexes the strongest "
        "retrieval.max_features of them (at least 6, for PnP).",
        ge=6, default=1000,
    )



@dataclass(frozen=True)
class GeometryPoseConfig(Section, key="geometry_pose"):
    """Sensor front end: a pose from the depth's geometry alone (FPFH features, RANSAC), used where the colour
    gives the feature pose too little support (feature check, loop verification, relocalisation), and the
    test of whether a frame's geometry constrains ICP at all (docs/sensor_tracking.md)."""

    enabled: bool = doc("Use geometric registration where SIFT has too little support.", default=True)
    voxel: float = doc("Voxel size the depth is down-sampled to before normals and FPFH (metres); FPFH's radius "
                        "is 5 voxels.", gt=0, default=0.05)
    depth_max: float = doc("Depth beyond this is left out of the geometric features (metres).", gt=0,
                            default=4.0)
    inlier_voxels: float = doc("RANSAC inlier distance, in voxels.", gt=0, default=1.5)
    min_inliers: int = doc("Fewest RANSAC inliers (down-sampled points) for a geometric pose.", ge=3,
                            default=100)
    min_fitness: float = doc("Smallest fraction of the frame's down-sampled points that the geometric pose "
                              "places within the inlier distance of the other frame's (0..1).", ge=0, le=1,
                              default=0.3)
    ransac_iterations: int = doc("RANSAC iterations at most (it stops earlier at 0.999 confidence).", ge=1,
                                  default=5000)
    colour_decides: bool = doc(
        "When ICP's pose and a geometric pose disagree (feature check, loop and relocalisation poses), keep the "
        "one under which the two images' grey levels correlate better (geometry alone is ambiguous where the "
        "scene is symmetric); false = the rules before it: a restart from the geometric pose decides, views "
        "whose voxel clouds are degenerate get no geometric pose.", default=True)
    weak_ratio: float = doc(
        "A pose direction is unconstrained when its eigenvalue of the point-to-plane normal matrix (points "
        "centred, rotations scaled by their spread) is below this fraction of the largest. One plane leaves 3, "
        "two planes 1.", gt=0, lt=1, default=0.01)
    min_texture: int = doc(
        "A keyframe with fewer SIFT features than this has too little texture for retrieval: its loop "
        "candidates, and a lost frame's relocalisation candidates, come from the poses (nearby keyframes whose "
        "view overlaps) and are verified geometrically (0 = never too little).", ge=0, default=100)
    nearby: int = doc("Candidates taken from the poses for such a keyframe or lost frame (0 = none).", ge=0,
                      default=3)
    nearby_min_overlap: float = doc(
        "Fraction of a keyframe's points (at the current poses) that must fall inside a candidate's view.",
        ge=0, le=1, default=0.3)



@dataclass(frozen=True)
class HybridConfig(Section, key="hybrid"):
    """The hybrid variant (paper Sec. III-G): every ``every``-th processed frame is tracked by point-to-plane
    ICP of its sensor depth against the current keyframe's canonical pointmap instead of a network pass.
    Defaults are the paper's ICP settings."""

    enabled: bool = doc("Track alternate frames by ICP (two-view front ends only; CLI --mode hybrid).", default=False)
    every: int = doc("Every every-th processed frame is an ICP frame (2 = alternate frames).", ge=2,
                     default=2)
    kernel: Literal["torch", "open3d"] = doc(
        "torch = pow3rmap's point-to-plane ICP with the paper's rules (normals away from depth steps > 5 %, "
        "normal-angle gate); open3d = Open3D's odometry kernel (faster on a CPU, no normal-angle gate).",
        default="torch",
    )
    normal_angle_deg: float = doc("Correspondences whose normals differ by more than this are rejected (degrees; "
                                   "torch kernel only; 180 = no gate).", gt=0, le=180, default=30.0)
    icp: IcpConfig = doc(
        "The ICP of ICP frames, as the sensor front end's icp section (target and model_keyframes do not apply); "
        "max_cost_rise and min_inlier_fraction decide when a frame falls back to a network pass. Defaults are the "
        "paper's ICP settings.",
        default_factory=lambda: HYBRID_ICP,
    )



# The paper's ICP settings for hybrid frames (Sec. III-G): fewer iterations and a tighter Huber threshold than
# the sensor front end's, whose frames have no network pass to fall back on.
# Every pixel and every iteration, as the paper's (and the torch kernel, which has no convergence test, reads only
# iterations).
HYBRID_ICP = IcpConfig(iterations=(6, 4, 3), source_stride=1, converged=0.0, huber=0.02, gate=0.10, depth_max=6.0,
                       normal_filter=5, normal_sigma=0.05, max_cost_rise=0.05, cost_floor=1e-4, min_inlier_fraction=0.30)


@dataclass(frozen=True)
class SitesConfig(Section, key="sites"):
    """Where sensor depth enters the estimator (paper Sec. III-B); each site is an ablation switch."""

    scale: bool = doc("Scale site: rescale every pass to the sensor depth (paper Eq. 1).", default=True)
    scale_min_pixels: int = doc("Passes with fewer valid depth pixels than this stay unscaled.", ge=0, default=50)
    anchor: bool = doc(
        "Anchor site: before each backend solve, keyframe depths are replaced along their rays by the sensor "
        "depth where it has data (paper Sec. III-E); needs the scale site.",
        default=True,
    )

    def validate(self) -> None:
        if self.anchor and not self.scale:
            raise ConfigError("sites.anchor needs sites.scale (the paper disables anchoring when scale is disabled); "
                              "set sites.anchor=false as well")


@dataclass(frozen=True)
class MatchingConfig(Section, key="matching"):
    """Projective matching of pointmaps in ray space (paper Sec. III-C; docs/tracking.md §Projective matching)."""

    max_iter: int = doc("Levenberg-Marquardt iterations per pixel (0 = the starting pixel).", ge=0, default=10)
    lambda_init: float = doc("Initial LM damping (dimensionless); each step multiplies it by 0.1 or 10, so at 0 "
                             "it would stay 0 (undamped Gauss-Newton).", gt=0, default=1e-8)
    converged: float = doc("A match is accepted when its squared ray error is below this (unit rays; at 0 none "
                           "would be).", gt=0, default=1e-6)
    max_distance: float = doc("Matches whose 3D points are farther apart than this are rejected (metres).", gt=0,
                               default=0.10)


@dataclass(frozen=True)
class TrackingConfig(SolverSettings, key="tracking"):
    """Frame-to-keyframe tracking: the starting pose, and the Sim(3) solve from matched pointmaps
    (paper Sec. III-D, Eq. 3-4); the solver's settings are the backend's kind (`SolverSettings`)."""

    init: Literal["previous", "constant_velocity"] = doc(
        "Starting pose of each frame (both front ends): the previous frame's pose relative to the keyframe, "
        "or that pose moved on by the last inter-frame motion.",
        default="constant_velocity",
    )
    sigma_pixel: float = redefault(SolverSettings, "sigma_pixel", 1.0)
    sigma_log_depth: float = redefault(
        SolverSettings, "sigma_log_depth", 10.0, "Frame-to-keyframe tracking's: 10 weighs depth lightly against the "
        "pixel rows. Not the global solve's: that is backend.sigma_log_depth.")
    huber: float = redefault(SolverSettings, "huber", 1.345)
    max_iter: int = redefault(SolverSettings, "max_iter", 50)
    rel_cost_tol: float = doc("Stop when the cost changes by less than this fraction (0 = never on the cost).", ge=0,
                              default=1e-3)
    step_tol: float = redefault(SolverSettings, "step_tol", 1e-3)
    check_every: int = doc(
        "Convergence is tested every this many iterations on CUDA, where each test is a device-to-host "
        "sync; on the CPU every iteration is tested.",
        ge=1, default=5,
    )
    min_match_fraction: float = doc("Lost when fewer than this fraction of pixels survive matching (0..1).", ge=0,
                                    le=1, default=0.05)
    min_depth: float = redefault(SolverSettings, "min_depth", 1e-3)


@dataclass(frozen=True)
class KeyframeConfig(Section, key="keyframes"):
    """When a frame becomes a keyframe."""

    min_overlap: float = doc(
        "Sensor front end: a new keyframe when the ICP inlier fraction against the current keyframe "
        "drops below this (0..1).",
        ge=0.0, le=1.0, default=0.75,
    )
    omega_threshold: float = doc(
        "Two-view front ends: a new keyframe when ω_k (the smaller of the fraction of keyframe pixels matched "
        "and the fraction of distinct frame pixels they hit) drops below this (0..1).",
        ge=0.0, le=1.0, default=0.333,
    )
    map_only: bool = doc(
        "Store map-only keyframes (geometry for the map, no estimator state; paper III-F), in every front end.",
        default=True,
    )
    map_only_omega: float = doc("Two-view front ends: a tracked frame with omega_threshold <= ω_k < this becomes "
                                 "map-only (0..1).", ge=0.0, le=1.0, default=0.45)
    map_only_overlap: float = doc(
        "Sensor front end: a tracked frame whose ICP overlap with its keyframe is min_overlap <= overlap < this "
        "becomes map-only (it sees a part of the scene its keyframe does not; 0..1).",
        ge=0.0, le=1.0, default=0.9,
    )
    map_only_min_gap: int = doc("At least this many input frames between two map-only keyframes.", ge=0, default=5)
    map_only_max: int = doc("At most this many map-only keyframes per sequence (0 = none).", ge=0, default=200)
    map_only_seen: float = doc(
        "A map-only candidate is redundant, and not kept, when more than this fraction of its points lies "
        "in the view of a map-only entry kept before (a revisit of a place already densified; 0..1, "
        "1 keeps every candidate).",
        ge=0.0, le=1.0, default=0.9,
    )
    revisit: Literal["auto", "reuse", "never"] = doc(
        "Revisits reuse the map: where a new keyframe is due, the frame is first tracked against the "
        "existing keyframes its view overlaps most, and one that holds revisit_overlap becomes the current "
        "keyframe instead (reuse); never: always a new keyframe. auto: reuse with the sensor front end "
        "(two-view front ends do not reuse keyframes yet; reuse with them is a configuration error).",
        default="auto",
    )
    revisit_overlap: float = doc(
        "Sensor front end: the ICP overlap with an existing keyframe that reuses it instead of making a new "
        "keyframe (0..1; above min_overlap, so that the reused keyframe lasts a while).",
        ge=0.0, le=1.0, default=0.85,
    )
    revisit_candidates: int = doc(
        "Existing keyframes tried per revisit check, most overlapping view (at the tracked pose) first.",
        ge=1, default=2,
    )
    reinit_after_lost: int = doc(
        "After this many consecutive lost frames, the next frame with valid depth starts a new keyframe "
        "at the predicted pose (frames).",
        ge=1, default=3,
    )
