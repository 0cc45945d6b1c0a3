"""antimatter15 ``.splat``: headerless 32-byte records, no SH.

Record: ``f32 x, y, z`` | ``f32`` *linear* scale x3 | ``u8`` RGBA | ``u8`` rotation
(w, x, y, z), each byte ``b`` meaning ``b / 255 * 2 - 1`` before renormalising
(splat-transform's reading; antimatter15's ``(b - 128) / 128`` differs by <= 0.006
after renormalising). RGB is the DC colour ``0.5 + SH_C0 * f_dc`` and A the linear
opacity, both times 255.
"""

from __future__ import annotations

import os

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import SH_C0, GaussianModel
from gaussdet.io.splats._common import logit, model, read_bytes

RECORD = np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
# a linear scale of 0 has no log; the smallest float32 normal keeps it finite
_MIN_SCALE = np.float32(1e-30)


def read(path: str | os.PathLike) -> GaussianModel:
    """Gaussians from a ``.splat`` file (SH degree 0)."""
    raw = read_bytes(path)
    if len(raw) == 0:
        raise GaussDetError("empty .splat file", path)
    if len(raw) % RECORD.itemsize:
        raise GaussDetError(f"not a .splat file: {len(raw)} bytes is not a multiple of the "
                            f"{RECORD.itemsize}-byte record", path)
    rec = np.frombuffer(raw, RECORD)
    q = rec["rot"].astype(np.float64) / 255.0 * 2.0 - 1.0
    n = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(n > 0, q / np.where(n > 0, n, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    rgba = rec["rgba"].astype(np.float64) / 255.0
    return model(rec["pos"], np.log(np.maximum(rec["scale"], _MIN_SCALE)), q, logit(rgba[:, 3]),
                 ((rgba[:, :3] - 0.5) / SH_C0)[:, None, :])
