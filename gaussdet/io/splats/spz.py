"""Niantic SPZ (``.spz``), through gsply.

Versions 1-3 are one gzip stream (16-byte header, then positions as 24-bit fixed point,
alphas, colours, log-scales, rotations, SH); version 4 is an uncompressed 32-byte
header and a table of ZSTD streams. gsply decodes both exactly as splat-transform does
(checked in the tests): colour ``f_dc = (b / 255 - 0.5) / 0.15``, SH ``(b - 128) / 128``
stored coefficient-major, v3-4 rotations as 32-bit smallest three over (x, y, z, w).
The data are kept in the frame they were written in: splat-transform and Niantic's
own ``ply_to_spz`` store the PLY frame unchanged, so no axis is flipped.
"""

from __future__ import annotations

import gzip
import math
import os
import struct
import zlib
from pathlib import Path

import gsply
import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.splats._common import OPACITY_EPS, model, unit_quats
from gaussdet.utils.atomic import atomic_path

MAGIC = 0x5053474E  # "NGSP"
VERSIONS = (1, 2, 3, 4)
WRITE_VERSION = 3  # gzip: read by every SPZ reader (Niantic's, splat-transform, the PlayCanvas engine)
FRACTIONAL_BITS = 12  # positions within +-2048 at 1/4096 steps, as Niantic's writer
_MAX_LOGIT = math.log((1 - OPACITY_EPS) / OPACITY_EPS)


def version(path: str | os.PathLike) -> int:
    """The SPZ file version from its header; a one-line error if it is not an SPZ."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(64)
        if head.startswith(b"\x1f\x8b"):
            with gzip.open(path, "rb") as f:
                head = f.read(16)
    except (OSError, EOFError, zlib.error) as e:
        raise GaussDetError(f"damaged SPZ file ({type(e).__name__}: {e})", path) from None
    if len(head) < 16 or struct.unpack_from("<I", head, 0)[0] != MAGIC:
        raise GaussDetError("not an SPZ file (no NGSP magic)", path)
    v = struct.unpack_from("<I", head, 4)[0]
    if v not in VERSIONS:
        raise GaussDetError(f"unknown SPZ version {v} (versions {VERSIONS[0]}-{VERSIONS[-1]} are known)", path)
    return v


def read(path: str | os.PathLike) -> GaussianModel:
    """Gaussians from an SPZ file (SH degree 0-3)."""
    path = Path(path)
    version(path)
    try:
        d = gsply.read_spz(path)
    except Exception as e:  # gsply raises ValueError, EOFError, zstd/zlib errors on bad data
        raise GaussDetError(f"unreadable SPZ file ({type(e).__name__}: {e})", path) from None
    n = len(d.means)
    if n == 0:
        raise GaussDetError("SPZ file holds no Gaussians", path)
    sh = np.asarray(d.sh0, np.float32)[:, None, :]
    if d.shN is not None and np.size(d.shN):
        shn = np.asarray(d.shN, np.float32).reshape(n, -1, 3)
        if shn.shape[1] not in (3, 8, 15):
            raise GaussDetError(f"SPZ SH degree {int(math.isqrt(shn.shape[1] + 1)) - 1} is not supported (0-3)", path)
        sh = np.concatenate([sh, shn], axis=1)
    op = np.clip(np.asarray(d.opacities, np.float64), -_MAX_LOGIT, _MAX_LOGIT)
    return model(d.means, d.scales, d.quats, op, sh)


def write(path: str | os.PathLike, g: GaussianModel) -> None:
    """Write SPZ version 3 (gsply's encoder), atomically. Positions beyond +-2048 (the
    24-bit fixed point at 12 fractional bits) are refused rather than wrapped."""
    far = float(np.abs(g.means).max())
    if far >= 2 ** (23 - FRACTIONAL_BITS):
        raise GaussDetError(f"SPZ stores positions within +-{2 ** (23 - FRACTIONAL_BITS)}; these reach {far:.1f}", path)
    q, _ = unit_quats(g.quats_raw)
    n = len(g)
    shn = g.sh[:, 1:].astype(np.float32) if g.sh.shape[1] > 1 else np.zeros((n, 0, 3), np.float32)
    data = gsply.GSData.from_arrays(np.ascontiguousarray(g.means, np.float32),
                                    np.ascontiguousarray(g.log_scales, np.float32),
                                    np.ascontiguousarray(q, np.float32),
                                    np.ascontiguousarray(g.opacity_logits, np.float32),
                                    np.ascontiguousarray(g.sh[:, 0], np.float32), shn, format="ply")
    with atomic_path(path, suffix=".spz") as tmp:
        gsply.write_spz(tmp, data, version=WRITE_VERSION, fractional_bits=FRACTIONAL_BITS)
