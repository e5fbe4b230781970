"""The ``pow3r`` front end: Pow3R passes on pipeline frames, with the depth site **cond**.

For a pass F(I^f, I^k, Ω) the images are normalised to [-1, 1] and the priors Ω are built from the
frames' own sensor depth and K (`make_priors`): ``model.priors`` selects ``cond`` (depth + rays, the
paper's setting), ``intrinsics`` (rays only) or ``none`` — the paper's ablation rows L1–L3. Encoder
tokens depend only on their frame, so each frame is encoded once: the keyframe's tokens serve every
frame tracked against it, and a frame that becomes a keyframe keeps those of its own pass. The encoder
and decoders run under autocast in reduced precision where configured (``model.precision``), with their
weights stored in that precision on CUDA (``model.weights_dtype``); the heads always run in float32 with
float32 weights (their exp overflows in fp16). ``model.compile`` compiles the encoder and decoders.

The checkpoint is the user's own download (`Pow3R_ViTLarge_BaseDecoder_512_linear.pth`, from the Pow3R
authors) under its own licence; pow3rmap ships no weights.
"""

from __future__ import annotations

from collections import OrderedDict
from contextlib import nullcontext

import torch

from ..config import ModelConfig
from ..device import is_cuda
from ..errors import ConfigError
from ..frames import Frame
from ..types import PairPrediction, Pointmap
from .pow3r import Pow3R, make_priors
from .pow3r_priors import rays_from_intrinsics

CHECKPOINT_NAME = "Pow3R_ViTLarge_BaseDecoder_512_linear.pth"
_TOKEN_CACHE = 4  # encoder outputs kept: the current keyframe and the most recent frames
_RAY_CACHE = 4  # ray images kept: one per camera (a sequence has one; a resumed map may add its own)


def checkpoint_missing_message() -> str:
    return (f"--model pow3r needs the checkpoint {CHECKPOINT_NAME}: pass --checkpoint PATH or set "
            "POW3RMAP_CHECKPOINT; download it from the Pow3R authors (naver/pow3r) - it is under their "
            "licence (CC BY-NC-SA 4.0), which applies to your use")


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The reduced-precision dtype for the network on ``device``, or None for float32.

    ``auto``: bfloat16 on CUDA (range of fp32, so no overflow in attention), float32 on the CPU
    (where bf16 pays off only on CPUs with AMX; measure with python -m pow3rmap.tools.bench_network and opt in).
    """
    if precision == "auto":
        return torch.bfloat16 if is_cuda(device) else None
    return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]


_WEIGHTS_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def network_dtypes(cfg: ModelConfig, device: torch.device) -> tuple[torch.dtype | None, torch.dtype]:
    """(autocast dtype or None for none, weights dtype) of the network on ``device`` for ``cfg``.

    ``weights_dtype: auto`` follows the compute dtype on CUDA (bf16 weights under bf16 autocast) and stays
    float32 on the CPU, whatever ``precision`` says there. Explicitly reduced weights make ``precision: auto``
    compute in their dtype on either device (`ModelConfig` refuses fp32 or a different reduced precision).
    """
    weights = _WEIGHTS_DTYPES.get(cfg.weights_dtype)  # None: auto
    if weights is not None and weights != torch.float32 and cfg.precision == "auto":
        return weights, weights
    compute = autocast_dtype(cfg.precision, device)
    if weights is None:
        weights = compute if compute is not None and is_cuda(device) else torch.float32
    return compute, weights


class Pow3rPredictor:
    """Pow3R two-view passes for the pipeline (``two_view`` True)."""

    name = "pow3r"
    two_view = True  # runs two-view passes: Sim(3) tracking of matched pointmaps (paper Sec. III-C)
    needs_ground_truth = False

    def __init__(self, model: Pow3R, cfg: ModelConfig, device: torch.device):
        """Takes ``model`` over: its weights are cast to the configured dtype (in place), it is moved to
        ``device`` and, with ``cfg.compile``, its encoder and decoders are compiled."""
        self.dtype, self.weights_dtype = network_dtypes(cfg, device)
        self.model = model.cast_weights(self.weights_dtype).to(device).eval()
        if cfg.compile:
            self.model.compile_network()
        self.cfg = cfg
        self.device = device
        self._tokens: OrderedDict[int, torch.Tensor] = OrderedDict()
        self._ray_images: dict[tuple, torch.Tensor] = {}  # by camera (K's bytes, (H, W)): `_rays`

    @classmethod
    def from_config(cls, cfg: ModelConfig, device: torch.device) -> "Pow3rPredictor":
        """Load the checkpoint named by ``cfg.checkpoint``; a missing one is a one-line error."""
        if not cfg.checkpoint:
            raise ConfigError(checkpoint_missing_message())
        weights = network_dtypes(cfg, device)[1]  # cast at load: the device never holds the fp32 weights
        return cls(Pow3R.from_checkpoint(cfg.checkpoint, device=device, weights_dtype=weights), cfg, device)

    # -- the predictor protocol -----------------------------------------------------------------

    @torch.inference_mode()
    def predict_pair(self, frame: Frame, keyframe: Frame) -> PairPrediction:
        grid = self._grid(frame)
        f_tokens = self._tokens_of(frame)
        k_tokens = self._tokens_of(keyframe)
        with self._autocast():
            dec1, dec2 = self.model.decode(f_tokens, k_tokens, grid)
        pred1, pred2 = self.model.heads(dec1.float(), dec2.float(), grid)
        return PairPrediction(
            X_ii=pred1["pts3d"][0], C_ii=pred1["conf"][0],
            X_ji=pred2["pts3d_in_other_view"][0], C_ji=pred2["conf"][0],
            X_jj=pred2["pts3d2"][0], C_jj=pred2["conf2"][0],
        )

    def keyframe_pointmap(self, frame: Frame) -> Pointmap:
        """Single-view prediction: the pass F(I, I) with the frame as both views (as MASt3R-SLAM)."""
        pred = self.predict_pair(frame, frame)
        return Pointmap(X=pred.X_ii, C=pred.C_ii, rgb=frame.on(self.device).rgb)

    @torch.inference_mode()
    def retrieval_tokens(self, frame: Frame) -> torch.Tensor:
        """Encoder tokens without priors (N, E), the features loop-closure retrieval indexes."""
        with self._autocast():
            return self.model.encode(self._image(frame))[0].float()

    # -- helpers --------------------------------------------------------------------------------

    def _tokens_of(self, frame: Frame) -> torch.Tensor:
        """Encoder tokens of a frame, from a small most-recently-used cache.

        Encoder tokens depend on the frame alone, so the keyframe (used by every pass) is encoded once,
        a single-view pass F(I, I) encodes once, and a tracked frame that becomes the next keyframe is
        not encoded again.
        """
        tokens = self._tokens.get(frame.index)
        if tokens is not None:
            self._tokens.move_to_end(frame.index)
            return tokens
        tokens = self._encode(frame)
        self._tokens[frame.index] = tokens
        while len(self._tokens) > _TOKEN_CACHE:
            self._tokens.popitem(last=False)
        return tokens

    def _encode(self, frame: Frame) -> torch.Tensor:
        priors = self._priors(frame)
        with self._autocast():
            return self.model.encode(self._image(frame), priors.get("known_rays"), priors.get("known_depth"))

    def _image(self, frame: Frame) -> torch.Tensor:
        rgb = frame.on(self.device).rgb  # (H, W, 3) uint8
        return (rgb.permute(2, 0, 1)[None].float() / 255.0 - 0.5) / 0.5  # (1, 3, H, W) in [-1, 1]

    def _priors(self, frame: Frame) -> dict[str, torch.Tensor]:
        use_depth = self.cfg.priors == "cond"
        use_rays = self.cfg.priors in ("cond", "intrinsics")
        priors = make_priors(depth=frame.on(self.device).depth if use_depth else None, shape=frame.shape,
                             device=self.device)
        if use_rays:
            priors["known_rays"] = self._rays(frame)
        return priors

    def _rays(self, frame: Frame) -> torch.Tensor:
        """(1, 3, H, W) K⁻¹·[x, y, 1]ᵀ of the frame's camera, computed once per camera (K and size) and kept:
        a sequence has one camera, so no frame pays for the inverse and the ray image again."""
        key = (frame.K.tobytes(), frame.shape)
        rays = self._ray_images.get(key)
        if rays is None:
            rays = rays_from_intrinsics(frame.on(self.device).K[None], frame.shape)
            if len(self._ray_images) >= _RAY_CACHE:
                self._ray_images.pop(next(iter(self._ray_images)))
            self._ray_images[key] = rays
        return rays

    def _grid(self, frame: Frame) -> tuple[int, int]:
        p = self.model.config.patch_size
        return frame.shape[0] // p, frame.shape[1] // p

    def _autocast(self):
        if self.dtype is None:
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.dtype)
