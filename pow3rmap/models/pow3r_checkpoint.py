"""Reading Pow3R checkpoint files safely and loading their weights strictly.

Official layout (``Pow3R_ViTLarge_BaseDecoder_512_linear.pth``)::

    {'definition': "Pow3R(...)", 'weights': state_dict, 'epoch': int}

Fallback (upstream's training-era layout): ``{'args': Namespace(model="Pow3R(...)"), 'model':
state_dict}`` with ``_downstream_head`` key prefixes. Files are read with ``weights_only=True``
(``argparse.Namespace`` is allowed for the fallback); nothing in them is ever executed.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from .pow3r_config import CheckpointError

_SHOW = 5  # how many offending keys an error message lists


def read_checkpoint(path: str | Path) -> tuple[str, dict[str, torch.Tensor]]:
    """Return (definition string, state_dict) from a checkpoint file.

    Raises:
        CheckpointError: missing file, not a PyTorch file, not loadable with weights_only, or not
            one of the two layouts.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError("checkpoint file not found", path)
    if not path.is_file():
        raise CheckpointError("checkpoint path is not a file", path)
    ckpt = _torch_load(path)

    if isinstance(ckpt, Mapping) and "definition" in ckpt and "weights" in ckpt:
        definition, weights = ckpt["definition"], ckpt["weights"]
    elif isinstance(ckpt, Mapping) and "model" in ckpt and isinstance(getattr(ckpt.get("args"), "model", None), str):
        # Training-era layout: same edits upstream's _load_model makes (see docs/network.md §Checkpoint).
        definition = ckpt["args"].model.replace("convManyAR", "convP")
        weights = _as_mapping(ckpt["model"], path)
        weights = {k.replace("_downstream_head", "downstream_head"): v for k, v in weights.items()}
    else:
        found = f"a dict with keys {sorted(map(str, ckpt))[:8]}" if isinstance(ckpt, Mapping) else type(ckpt).__name__
        raise CheckpointError(
            "not a Pow3R checkpoint: expected a dict with 'definition' (str) and 'weights' (state_dict), "
            f"found {found}",
            path,
        )
    if not isinstance(definition, str):
        raise CheckpointError(f"'definition' must be a string, found {type(definition).__name__}", path)
    return definition, _as_mapping(weights, path)


def _torch_load(path: Path):
    last: Exception | None = None
    # mmap avoids a second 2.2 GB copy for the real file; old (non-zip) files need mmap=False.
    for mmap in (True, False):
        for allowed in ((), (argparse.Namespace,)):
            try:
                with torch.serialization.safe_globals(list(allowed)):
                    return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
            except Exception as e:  # noqa: BLE001 - every failure mode ends in one CheckpointError
                last = e
    first_line = str(last).strip().splitlines()[0] if last and str(last).strip() else type(last).__name__
    raise CheckpointError(
        f"cannot be read as a PyTorch checkpoint with torch.load(weights_only=True): {first_line[:200]}", path
    )


def _as_mapping(weights, path) -> dict[str, torch.Tensor]:
    if not isinstance(weights, Mapping):
        raise CheckpointError(f"'weights' must be a state_dict (dict of tensors), found {type(weights).__name__}", path)
    if not weights:
        raise CheckpointError("'weights' is an empty state_dict", path)
    bad = [str(k) for k, v in weights.items() if not (isinstance(k, str) and isinstance(v, torch.Tensor))]
    if bad:
        raise CheckpointError(f"'weights' holds entries that are not named tensors: {', '.join(bad[:_SHOW])}", path)
    return dict(weights)


def _listing(keys: list[str]) -> str:
    more = f", … ({len(keys) - _SHOW} more)" if len(keys) > _SHOW else ""
    return ", ".join(keys[:_SHOW]) + more


def load_strict(model: nn.Module, weights: dict[str, torch.Tensor], source=None) -> None:
    """Assign ``weights`` to ``model`` (which may live on the meta device), exactly and completely.

    Floating tensors are stored as float32 (the release file already is).

    Raises:
        CheckpointError: missing or unexpected keys (the first few are listed), shape mismatches, or
            non-floating tensors.
    """
    expected = model.state_dict()
    missing = [k for k in expected if k not in weights]
    unexpected = [k for k in weights if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s): {_listing(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s): {_listing(unexpected)}")
        raise CheckpointError("the weights do not match the configuration: " + "; ".join(parts), source)
    wrong = [
        f"{k} {tuple(weights[k].shape)} in the file, {tuple(t.shape)} expected"
        for k, t in expected.items()
        if tuple(weights[k].shape) != tuple(t.shape)
    ]
    if wrong:
        raise CheckpointError(f"{len(wrong)} tensor(s) have the wrong shape: {_listing(wrong)}", source)
    not_float = [k for k in expected if not weights[k].is_floating_point()]
    if not_float:
        raise CheckpointError(f"tensor(s) that are not floating point: {_listing(not_float)}", source)
    model.load_state_dict({k: weights[k].to(torch.float32) for k in expected}, strict=True, assign=True)
