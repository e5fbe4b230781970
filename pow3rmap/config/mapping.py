"""Configuration sections of the map and the backend: the fused cloud, TSDF, the Sim(3) optimisation, retrieval
and relocalisation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import ConfigError
from .schema import Section, doc, redefault
from .solver import SolverSettings


@dataclass(frozen=True)
class MapConfig(Section, key="map"):
    """The fused point cloud written at the end of a run."""

    conf_threshold: float = doc("Points with confidence at or below this are left out (0 keeps every point with "
                                "data; a hole has confidence 0).", ge=0, default=0.5)
    voxel_size: float = doc("Voxel down-sampling of the fused cloud (metres); 0 = keep every point.", ge=0,
                            default=0.01)
    depth_max: float = doc("Keyframe points farther than this from their camera are left out (metres).", gt=0,
                           default=6.0)
    spill_after_mb: float | None = doc(
        "Map-only entries held in memory up to this many MiB (~1.3 MiB each at 512×384); later ones go to a "
        "memory-mapped file and are read from it (docs/map.md §Spilling to disk). null: never.",
        ge=0.0, default=2048.0)
    spill_dir: str | None = doc("Folder of the spill file; null: beside the run's output folder.", default=None)


@dataclass(frozen=True)
class TsdfConfig(Section, key="tsdf"):
    """TSDF fusion of the map for mesh export (Open3D VoxelBlockGrid, marching cubes)."""

    mesh_at_end: bool = doc("`run` also writes mesh.ply (TSDF of the final map) and surface.ply (its vertices as a "
                             "cloud) into its output folder (`run --no-mesh` sets false).", default=True)
    voxel_size: float = doc("Voxel edge (metres).", gt=0, default=0.01)
    trunc_voxels: float = doc("Truncation distance in voxels (chosen by measurement: docs/performance.md).", gt=0,
                               default=3.0)
    depth_max: float = doc("Depth beyond this is not fused (metres).", gt=0, default=4.0)
    conf_threshold: float = doc("Pixels with confidence at or below this are not fused.", ge=0, default=0.5)
    weight_threshold: float = doc(
        "Marching cubes keeps voxels whose weight exceeds this; each fused view adds 1, so 0.5 keeps surface "
        "seen once and 1.5 only surface seen twice.",
        ge=0, default=0.5,
    )
    block_count: int | None = doc("Voxel blocks of the TSDF (16³ voxels, ~80 KiB each). null: exactly the blocks "
                                   "the map's entries touch, counted first; an int allocates that many up front, "
                                   "and the hash map grows beyond it when needed.", ge=1, default=None)
    clean: bool = doc("Clean the mesh with pymeshlab (duplicates, small components) when it is installed.",
                       default=True)
    decimate_to_faces: int | None = doc("Quadric decimation to at most this many faces; null = none.", ge=1,
                                         default=None)



@dataclass(frozen=True)
class BackendConfig(SolverSettings, key="backend"):
    """The global Sim(3) optimisation over keyframes (paper Sec. III-E, Eq. 5-7); the solver's settings are
    tracking's kind (`SolverSettings`)."""

    enabled: bool = doc("Run the backend after every new keyframe (false = front end only).", default=True)
    mode: Literal["auto", "single", "deferred", "thread"] = doc(
        "single = the front end waits for each keyframe's backend work (deterministic, the paper's evaluation "
        "mode); deferred = that work runs on a background thread while the front end tracks, and is joined at "
        "points the code defines (the next keyframe, a lost frame, the end), so the outputs are single's, byte "
        "for byte (docs/backend.md §Two cores); thread = solves run on a background thread and land when they "
        "finish (not deterministic); auto = deferred for the sensor front end tracking against its keyframe on a "
        "CPU, else single (two-view edges need the network, which tracking uses; CUDA is not measured yet).",
        default="auto",
    )
    solve: Literal["auto", "every_keyframe", "on_loop"] = doc(
        "When to solve: every_keyframe (the paper), on_loop (only when a loop or relocalisation edge arrives); "
        "auto = every_keyframe for two-view front ends, on_loop for the sensor front end, whose consecutive edges "
        "already hold the ICP estimates (a solve would only re-fit them from pixel correspondences).",
        default="auto",
    )
    scope: Literal["local", "global"] = doc(
        "What a solve optimises. local: the keyframes the new edges touch and their graph neighbours within "
        "backend.local_hops, every other keyframe that shares an edge with them held fixed, so the work per keyframe "
        "does not grow with the map; a loop or relocalisation edge that the current poses do not explain "
        "(median reprojection error above backend.global_px) gets a global solve instead. global: every solve "
        "optimises all keyframes over all edges (the paper).",
        default="local",
    )
    scale: Literal["auto", "free", "fixed"] = doc(
        "free: every keyframe's scale is optimised with its pose (Sim(3), the paper); fixed: scales are held (SE(3)); "
        "auto = fixed for the sensor front end, whose depth is metric (a free scale drifts there by several per cent "
        "between loop closures and bends the fused map), free for the two-view front ends.",
        default="auto",
    )
    local_hops: int = doc("A local solve frees the new edges' keyframes and their neighbours this many edges away.",
                           ge=0, default=2)
    global_px: float = doc(
        "A new loop or relocalisation edge whose median reprojection error at the current poses exceeds this "
        "(pixels) is not explained by them: the solve is global.", gt=0, default=6.0)
    redundant_px: float = doc(
        "A near loop candidate (backend.redundant_hops) is redundant when its measured relative pose moves the new "
        "keyframe's points by at most this much (median, pixels) from where the current poses put them.",
        ge=0, default=1.0)
    redundant_hops: int = doc(
        "A loop candidate already joined to the new keyframe by a path of at most this many edges gets no edge when "
        "its measured relative pose agrees with the current poses within backend.redundant_px (the graph already "
        "holds that constraint); sensor front end only, whose candidates get a relative pose before any edge "
        "(0 = an edge for every verified candidate, the paper).", ge=0, default=3)
    loop_turn_per_hop: float = doc(
        "Sensor front end: a loop candidate joined to the new keyframe by a path of h edges gets no edge when its "
        "measured relative pose turns the current one by more than h times this (degrees): tracked edges drift a "
        "few degrees each, a registration that swaps two faces of a symmetric object turns by 90-180° "
        "(docs/backend.md §Loop consistency). 0 = no check.", ge=0, default=15.0)
    max_correspondences: int | None = doc(
        "Correspondences kept per edge direction, spread evenly over the matched pixels (after pixel_stride); "
        "0 = all of them (the paper); null = 1024 for the sensor front end and 8192 for the two-view front ends, "
        "whose per-pixel network noise wants more averaging (7 DoF per edge either way).", ge=0, default=None)
    sigma_pixel: float = redefault(SolverSettings, "sigma_pixel", 1.0)
    sigma_log_depth: float = redefault(SolverSettings, "sigma_log_depth", 0.1, "σ_z^g of the global solve. "
                                       "Tracking has its own, tracking.sigma_log_depth (10).")
    huber: float = redefault(SolverSettings, "huber", 1.345)
    max_iter: int = redefault(SolverSettings, "max_iter", 10, "Per solve (per new keyframe).")
    step_tol: float = redefault(SolverSettings, "step_tol", 1e-6, "The norm is over all poses.")
    cost_tol: float = doc(
        "Stop when a Gauss-Newton step lowers the robust cost by less than this fraction of it (a step that raises "
        "it is undone).", ge=0, default=1e-3)
    q_min: float = doc("Correspondences are kept when their calibrated confidence Q exceeds this (Eq. 7; 0 keeps "
                        "every one).", ge=0, default=1.5)
    confidence_map: str | None = doc(
        "File with the 1024-knot quantile map φ of Eq. 7 (pow3rmap/tools/fit_confidence_map.py); null = the shipped default.",
        default=None,
    )
    min_match_fraction: float = doc(
        "A loop edge is added when the smaller of its two match fractions is at least this (ω_l; 0..1).", ge=0,
        le=1, default=0.25
    )
    pixel_stride: int | None = doc(
        "Keep the correspondences of every stride-th pixel row and column in the backend (1 = all pixels); "
        "null = 1 for network front ends (the paper) and 4 for the sensor front end, whose CPU users would "
        "otherwise wait seconds per loop closure (12k correspondences per edge direction still over-determine "
        "7 DoF).",
        ge=1, default=None,
    )
    min_depth: float = redefault(SolverSettings, "min_depth", 1e-6)
    edge_chunk: int = doc("Most directed edges linearised together (bounds the solve's working memory).",
                           ge=1, default=64)
    chunk_correspondences: int | None = doc(
        "Padded correspondences linearised at once (~350 B each): the solve's working memory is one such chunk, "
        "whatever the graph's size; null = 65536 on the CPU (cache-sized), 2097152 on a GPU (~0.7 GB).",
        ge=1, default=None)
    solve_cache_mb: int = doc(
        "A solve keeps its chunks' fixed planes (28 B per correspondence) between iterations up to this many MiB "
        "and rebuilds the rest each iteration (0 = always rebuild).", ge=0, default=256)
    solve_on: Literal["auto", "host", "device"] = doc(
        "Where each Gauss-Newton step's reduced (pose) system is assembled and factorised. host: SciPy assembly "
        "and CHOLMOD (cholespy) in host memory; device: torch assembly on the keyframes' device, then a dense "
        "Cholesky there (torch.linalg.cholesky_ex) up to backend.dense_solve_max_dim unknowns, else CHOLMOD "
        "through cholespy on device tensors (its factorisation runs on the host, its triangular solves on the "
        "device); auto = device on a GPU, host on the CPU (device on the CPU exists to test that path there).",
        default="auto")
    dense_solve_max_dim: int = doc(
        "The device path factorises densely while the reduced system has at most this many unknowns (7 per free "
        "keyframe; 4096 = 585 keyframes, a 128 MiB float64 matrix); larger systems go to sparse CHOLMOD (0 = always "
        "sparse).", ge=0, default=4096)

    def validate(self) -> None:
        if self.max_correspondences is not None and not (self.max_correspondences == 0 or self.max_correspondences >= 7):
            raise ConfigError("backend.max_correspondences must be 0 (all), >= 7 (a Sim(3) has 7 DoF) or null, "
                              f"got {self.max_correspondences}")


@dataclass(frozen=True)
class RetrievalConfig(Section, key="retrieval"):
    """Image retrieval for loop closure and relocalisation (ASMK; paper Sec. III-E; docs/backend.md §Retrieval)."""

    enabled: bool = doc("Query the keyframe database for loop candidates on every new keyframe.", default=True)
    features: Literal["auto", "tokens", "sift"] = doc(
        "Local features indexed: tokens = Pow3R encoder tokens of an unconditioned pass (needs a codebook fitted "
        "with `pow3rmap fit-codebook`), sift = OpenCV SIFT (a codebook ships with pow3rmap); auto = tokens for "
        "the pow3r model, sift otherwise.",
        default="auto",
    )
    codebook: str | None = doc(
        "Codebook file from `pow3rmap fit-codebook`; null = the shipped SIFT codebook (tokens need one).",
        default=None,
    )
    k: int = doc("Candidates retrieved per query.", ge=1, default=3)
    min_score: float | None = doc(
        "Minimum ASMK similarity score of a candidate; null = 0.005 for tokens (the paper) and 0.002 for SIFT, "
        "whose scores run lower (docs/performance.md, configuration choices); candidates are verified "
        "geometrically (match fractions) either way.",
        ge=0, default=None,
    )
    max_features: int = doc("Local features kept per image (strongest first).", ge=1, default=300)
    min_gap: int = doc(
        "Loop candidates must be at least this many keyframes older than the query (the previous keyframe is "
        "always connected).",
        ge=1, default=1,
    )



@dataclass(frozen=True)
class RelocConfig(Section, key="reloc"):
    """Relocalisation when tracking is lost (paper Sec. III-E)."""

    enabled: bool = doc("Try to relocalise lost frames against the keyframe database.", default=True)
    min_match_fraction: float = doc("Every (strict) candidate must clear this match fraction (0..1).", ge=0, le=1,
                                    default=0.3)
    strict: bool = doc("true = every retrieved candidate must pass; false = at least one (ETH3D).", default=True)
    recover_keyframes: int = doc(
        "A relocalised frame is also matched with this many of the keyframes made just before the loss, so the "
        "backend corrects what they drifted (0 = only the retrieved ones).", ge=0, default=3)

