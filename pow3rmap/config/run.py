"""Configuration sections of a run: input data, the predictor (and the oracle's perturbations), how frames are
read, resuming a map, the live viewer and the runtime."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..device import DeviceName
from ..errors import ConfigError
from .schema import Section, doc


@dataclass(frozen=True)
class DataConfig(Section, key="data"):
    """How a sequence is read and brought to network resolution."""

    format: str | None = doc(
        "Dataset layout (tum, 7scenes, 3dmatch, replica, eth3d, icl, folder) or source (realsense: a RealSense "
        "recording or camera); null = detect from marker files (a source claims its recordings and URLs).",
        default=None,
    )
    calib: str | None = doc(
        "Calibration YAML (fx fy cx cy depth_scale [distortion]); null = the sequence's own.", default=None
    )
    stride: int = doc("Use every stride-th frame of the sequence (frames).", ge=1, default=1)
    max_frames: int | None = doc("Stop after this many processed frames; null = all.", ge=1, default=None)
    long_side: int = doc("Network input: the image's long side is resized to this (pixels).", ge=1, default=512)
    multiple: int = doc("Network input: both sides are centre-cropped to a multiple of this (pixels).", ge=1, default=16)
    colour_calib: str | None = doc(
        "Colour camera calibration YAML (fx fy cx cy [distortion] translation [rotation]) for datasets whose colour "
        "is not registered to depth (7-Scenes): colour is resampled into the depth camera through the depth image.",
        default=None,
    )

    def validate(self) -> None:
        if self.long_side < self.multiple:
            raise ConfigError(f"data.long_side ({self.long_side}) must be >= data.multiple ({self.multiple}) >= 1")


@dataclass(frozen=True)
class ModelConfig(Section, key="model"):
    """Which predictor produces pointmaps."""

    name: Literal["pow3r", "sensor", "oracle"] = doc(
        "Predictor, and with it the front end: pow3r (network, needs a checkpoint), sensor (depth "
        "back-projection, no network; ICP front end) or oracle (exact pointmaps from sensor depth and "
        "ground-truth poses).",
        default="sensor",
    )
    checkpoint: str | None = doc(
        "Path to Pow3R_ViTLarge_BaseDecoder_512_linear.pth (the user's own download; the CLI also reads "
        "POW3RMAP_CHECKPOINT).",
        default=None,
    )
    priors: Literal["none", "intrinsics", "cond"] = doc(
        "Priors given to Pow3R: cond = normalised sensor depth + mask and the ray image of K (the paper's "
        "setting), intrinsics = rays only, none = images only (ablation rows L1-L3).",
        default="cond",
    )
    precision: Literal["auto", "fp32", "bf16", "fp16"] = doc(
        "Network precision: the dtype the encoder and decoders compute in, under autocast (heads always fp32); "
        "auto = bf16 on CUDA, on the CPU fp32 (or the weights' dtype when model.weights_dtype is reduced).",
        default="auto",
    )
    weights_dtype: Literal["auto", "float32", "bfloat16", "float16"] = doc(
        "Dtype the network's weights are stored in, cast once at load; the heads (downstream_head1/2) keep float32 "
        "weights, as upstream runs them in fp32 with autocast off. auto = the compute dtype on CUDA, float32 on the "
        "CPU (why: docs/performance.md, configuration choices). Reduced weights need a reduced precision of the "
        "same dtype.",
        default="auto",
    )
    compile: bool = doc(
        "torch.compile the encoder and the decoders (inductor, static shapes): the first pass at each image size "
        "compiles (tens of seconds on a GPU, minutes on a CPU), later ones run fused kernels. Needs a C++ compiler "
        "on the CPU and Triton on CUDA.",
        default=False,
    )

    def validate(self) -> None:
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
class OracleConfig(Section, key="oracle"):
    """Perturbations of the oracle predictor (exact pointmaps from sensor depth and GT poses)."""

    confidence: float = doc("Confidence of every pixel with sensor depth (Pow3R's scale: >= 1).", ge=1, default=2.0)
    global_scale: float = doc("Unknown global scale multiplying every prediction (1 = metric).", gt=0, default=1.0)
    scale_error: float = doc("Std. dev. of the per-pass log-scale error (0 = none).", ge=0, default=0.0)
    point_noise: float = doc("Std. dev. of Gaussian noise added to every point (metres).", ge=0, default=0.0)
    outlier_fraction: float = doc("Fraction of points displaced as outliers (0..1).", ge=0, le=1, default=0.0)
    outlier_distance: float = doc("Distance an outlier is displaced by, in a random direction (metres).", ge=0,
                                   default=0.5)
    hole_fraction: float = doc("Fraction of pixels whose prediction has confidence 0 (0..1).", ge=0, le=1,
                               default=0.0)
    seed: int = doc("Seed of the perturbations (runs are reproducible).", ge=0, default=0)



@dataclass(frozen=True)
class SourceConfig(Section, key="source"):
    """How frames reach the pipeline: read ahead on a background thread, and from which streams."""

    prefetch: int = doc(
        "Frames read ahead of the tracker on a background thread (decode, undistortion and resizing overlap "
        "tracking); 0 = read on the tracking thread.",
        ge=0, default=4,
    )
    realtime: bool = doc(
        "Keep up with the source's frame rate (CLI --realtime): when tracking falls behind, the oldest read-ahead "
        "frame is dropped for the newest (at most 8 in a row; counted in summary.json dropped_frames). "
        "Recordings and folders are then played at their time stamps' pace; without it every frame is processed.",
        default=False,
    )
    color_topic: str | None = doc("ROS bags: the colour image topic; null = the bag's only colour topic.",
                                   default=None)
    depth_topic: str | None = doc("ROS bags: the depth image topic; null = the bag's only depth topic.",
                                   default=None)

    def validate(self) -> None:
        if self.realtime and self.prefetch == 0:
            raise ConfigError("source.realtime drops frames from the read-ahead queue: it needs source.prefetch >= 1")


@dataclass(frozen=True)
class ResumeConfig(Section, key="resume"):
    """Continue a finished run's map with a new sequence (CLI --resume RUN_DIR, --map FILE)."""

    map: str | None = doc("The map.npz to continue (--resume RUN_DIR sets RUN_DIR/map.npz); null = a new map.",
                           default=None)
    window: int = doc("Frames of the new sequence that may try to relocalise against the map before on_fail "
                       "applies (CLI --resume-window).", ge=1, default=30)
    on_fail: Literal["stop", "new_map"] = doc(
        "When no frame of the window relocalises: stop (one line, exit 2, nothing written) or start a new map "
        "disconnected from the old one (both are written; a later loop closure may join them).",
        default="stop",
    )
    strict: bool = doc(
        "Relocalising against the resumed map: true = every retrieved candidate must pass (reloc.strict), false = "
        "at least one: a session's first frame sees one part of a map that its retrieval's top candidates may "
        "span more widely (docs/performance.md, configuration choices).",
        default=False,
    )



@dataclass(frozen=True)
class ViewerConfig(Section, key="viewer"):
    """The live web viewer of ``run --viewer`` (its address is CLI only: --viewer PORT, --viewer-host)."""

    max_rate_hz: float = doc(
        "At most this many page updates a second (camera, path, new keyframes together). Each update makes the page "
        "draw for a moment, so the rate, not the map's size, sets what an open page costs (measured in "
        "docs/performance.md).",
        gt=0, default=2.0,
    )
    points_per_keyframe: int = doc(
        "About this many confident points of each keyframe and map-only keyframe are sent to the page (between "
        "this and twice this): a regular subsample.",
        ge=1, default=20000,
    )
    image_stride: int = doc("The current frame's image in the camera frustum at 1/image_stride resolution.",
                             ge=1, default=4)



@dataclass(frozen=True)
class RuntimeConfig(Section, key="runtime"):
    """Where and how the computation runs."""

    device: DeviceName = doc("Compute device; auto = CUDA when present, else CPU.", default="auto")
    threads: int | None = doc("CPU threads for torch; null = torch's default.", ge=1, default=None)
    deterministic: bool = doc(
        "`run` gives byte-identical outputs run to run on the CPU (wall times aside): Open3D's kernels run on one "
        "thread, whose sums have one order (its cost: docs/performance.md); false = Open3D's threads. CUDA kernels "
        "stay non-deterministic either way.",
        default=True,
    )
    profile: bool = doc(
        "Synchronise the device at every stage boundary (`run --profile`), so that stage_ms in summary.json is each "
        "stage's own work on CUDA, where kernels run asynchronously (without it a stage's GPU time lands in the next "
        "stage that waits for its results: the network's in scale). Costs the overlap of host and device; on the CPU "
        "stage times are exact either way and nothing changes.",
        default=False,
    )

