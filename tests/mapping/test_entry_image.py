"""pow3rmap/mapping/keyframes.py EntryImage: a map-only entry kept as int16 millimetres, float16 confidence, colour."""

import numpy as np
import torch

from pow3rmap.geometry.camera import backproject_depth
from pow3rmap.mapping.keyframes import EntryImage
from pow3rmap.types import Pointmap


def test_an_entry_keeps_its_depth_to_half_a_millimetre_and_drops_what_it_cannot_hold():
    K = np.array([[200.0, 0.0, 31.5], [0.0, 200.0, 23.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    depth = torch.from_numpy(rng.uniform(0.2, 8.0, (48, 64)).astype(np.float32))
    depth[0, :4] = torch.tensor([0.0, 40.0, float("nan"), 1.0])  # none, beyond 32.767 m, not finite, no confidence
    C = torch.from_numpy(rng.uniform(1.0, 30.0, (48, 64)).astype(np.float32))
    C[0, 3] = 0.0
    rgb = torch.from_numpy(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    X = backproject_depth(torch.nan_to_num(depth), torch.from_numpy(K).float())
    X[0, 2] = float("nan")
    image = EntryImage.of(Pointmap(X=X, C=C, rgb=rgb))
    assert image.depth_mm.dtype == torch.int16 and image.conf.dtype == torch.float16 and image.rgb is rgb
    assert image.nbytes == 48 * 64 * 7  # 2 + 2 + 3 bytes a pixel
    back = image.pointmap(K)
    valid = torch.ones(48, 64, dtype=torch.bool)
    valid[0, :4] = False
    assert torch.equal(back.C > 0, valid) and torch.all(back.X[0, :4] == 0)
    # Rounded to the millimetre: 0.5 mm along the ray at most (float32 adds ~1e-7 relative); points stay on their rays.
    assert float((back.X[..., 2] - depth).abs()[valid].max()) <= 0.5e-3 + 1e-6
    assert float((back.X - X).norm(dim=-1)[valid].max()) <= 0.5e-3 * float(X.norm(dim=-1)[valid].div(depth[valid]).max()) + 1e-5
    # float16 confidence: 3 significant digits (relative error 2^-11).
    assert float(((back.C - C) / C)[valid].abs().max()) <= 2**-11
