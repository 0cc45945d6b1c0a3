"""What the splat decoders share: safe file reads, the opacity logit, and the
smallest-three quaternion packing."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import OPACITY_EPS, GaussianModel



def read_bytes(path: str | os.PathLike) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise GaussDetError(f"cannot read ({e.strerror or e})", path) from None


def logit(alpha: np.ndarray) -> np.ndarray:
    """[N] float32 opacity logits from linear opacities, clamped to stay finite."""
    a = np.clip(np.asarray(alpha, np.float64), OPACITY_EPS, 1 - OPACITY_EPS)
    return np.log(a / (1 - a)).astype(np.float32)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def model(means, log_scales, quats, opacity_logits, sh) -> GaussianModel:
    """A :class:`GaussianModel` from decoded arrays (float32, contiguous)."""
    f = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return GaussianModel(means=f(means), log_scales=f(log_scales), quats_raw=f(quats),
                         opacity_logits=f(opacity_logits), sh=f(sh))


def unit_quats(q: np.ndarray) -> np.ndarray:
    """[N, 4] (w, x, y, z) normalised, with the largest-magnitude component made >= 0
    (the sign smallest-three encodings drop); a zero quaternion becomes identity."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(n > 0, q / np.where(n > 0, n, 1), np.array([1.0, 0, 0, 0]))
    big = np.abs(q).argmax(1)
    sign = np.where(q[np.arange(len(q)), big] < 0, -1.0, 1.0)
    return q * sign[:, None], big


def sh_from_rest(dc: np.ndarray, rest: np.ndarray | None) -> np.ndarray:
    """[N, 3] DC and [N, 3*(K-1)] channel-major rest -> [N, K, 3]."""
    n = len(dc)
    k = 0 if rest is None else rest.shape[1] // 3
    sh = np.zeros((n, 1 + k, 3), np.float32)
    sh[:, 0] = dc
    if k:
        sh[:, 1:] = rest.reshape(n, 3, k).transpose(0, 2, 1)
    return sh
