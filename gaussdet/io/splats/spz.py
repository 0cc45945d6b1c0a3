"""Niantic SPZ (``.spz``), through gsply.

Versions 2-3 are one gzip stream (16-byte header, then positions as 24-bit fixed point,
alphas, colours, log-scales, rotations, SH); version 4 is an uncompressed 32-byte
header and a table of ZSTD streams. Version 1 (float16 positions) is refused by name.
Before a gzip stream is decoded its header's count is bounded by what the file can hold
(gzip expands at most 1032x), and the stream is read in pieces up to the size that count
implies: a payload longer or shorter than its header says is refused, never read as
another count of Gaussians. gsply decodes both exactly as splat-transform does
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
from gaussdet.io.gaussians import MAX_OPACITY_LOGIT, GaussianModel
from gaussdet.io.splats._common import model, unit_quats
from gaussdet.utils.atomic import atomic_path

MAGIC = 0x5053474E  # "NGSP"
VERSIONS = (1, 2, 3, 4)
# Version 2 is what every common reader takes: Niantic's, splat-transform, the PlayCanvas
# engine, spz-js 1.2.5 and GaussianSplats3D 0.4.7 (the last two refuse 3 and 4) and
# @spz-loader/core; version 3 (32-bit rotations) on request, for readers that take it.
WRITE_VERSION = 2
WRITE_VERSIONS = (2, 3)
COLOR_SCALE = 0.15
FRACTIONAL_BITS = 12  # positions within +-2048 at 1/4096 steps, as Niantic's writer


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


_ROTATION = {1: "24-bit (x, y, z 8 bits each, w >= 0 implied)", 2: "24-bit (x, y, z 8 bits each, w >= 0 implied)",
             3: "32-bit smallest three", 4: "32-bit smallest three"}


def describe(v: int) -> str:
    """What an SPZ file of version ``v`` keeps, in words (``gaussdet info``)."""
    pos = "float16" if v == 1 else "24-bit fixed point (12 fractional bits)"
    box = "one gzip stream" if v < 4 else "ZSTD streams per attribute"
    return (f"version {v}, {box}: position {pos}, log-scale, opacity and colour 8 bits, rotation {_ROTATION[v]}, "
            f"SH 8 bits, SH degree 0-3")


GZIP_MAX_RATIO = 1032  # deflate's limit: one stored byte expands to at most this many
_SH_DIM = {0: 0, 1: 3, 2: 8, 3: 15}


def check_gzip_payload(path: Path, v: int) -> int:
    """The point count of a gzip SPZ (v2-3), after checking that its payload holds exactly
    what the header declares; read in 1 MB pieces, never more than that size plus one."""
    if v == 1:
        raise GaussDetError("SPZ version 1 (float16 positions) is not read; rewrite it as version 2 or 3 "
                            "(Niantic's spz tools)", path)
    try:
        with gzip.open(path, "rb") as f:
            head = f.read(16)
            n, deg = struct.unpack_from("<I", head, 8)[0], head[12]
            if deg not in _SH_DIM:
                raise GaussDetError(f"SPZ SH degree {deg} is not supported (0-3)", path)
            expected = 16 + n * (9 + 1 + 3 + 3 + (4 if v >= 3 else 3) + 3 * _SH_DIM[deg])
            if expected > GZIP_MAX_RATIO * path.stat().st_size + 64:
                raise GaussDetError(f"SPZ header declares {n} Gaussians ({expected} bytes), more than a file of "
                                    f"{path.stat().st_size} bytes can hold", path)
            got = 16
            while got <= expected:
                piece = f.read(min(1 << 20, expected + 1 - got))
                if not piece:
                    break
                got += len(piece)
    except (OSError, EOFError, zlib.error) as e:
        raise GaussDetError(f"damaged SPZ file ({type(e).__name__}: {e})", path) from None
    if got != expected:
        what = "more" if got > expected else f"{got}"
        raise GaussDetError(f"SPZ payload holds {what} bytes, its header's {n} Gaussians take {expected}", path)
    return n


def read(path: str | os.PathLike) -> GaussianModel:
    """Gaussians from an SPZ file (SH degree 0-3)."""
    path = Path(path)
    v = version(path)
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    if gz:
        check_gzip_payload(path, v)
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
    op = np.clip(np.asarray(d.opacities, np.float64), -MAX_OPACITY_LOGIT, MAX_OPACITY_LOGIT)
    return model(d.means, d.scales, d.quats, op, sh)


def write(path: str | os.PathLike, g: GaussianModel, version: int = WRITE_VERSION) -> None:
    """Write SPZ ``version`` 2 (our encoder: 24-bit rotations, w >= 0 implied) or 3
    (gsply's: 32-bit smallest three), atomically. Positions beyond +-2048 (the 24-bit fixed
    point at 12 fractional bits) are refused rather than wrapped."""
    if version not in WRITE_VERSIONS:
        raise GaussDetError(f"SPZ version {version} is not written (versions {WRITE_VERSIONS})", path)
    far = float(np.abs(g.means).max())
    if far >= 2 ** (23 - FRACTIONAL_BITS):
        raise GaussDetError(f"SPZ stores positions within +-{2 ** (23 - FRACTIONAL_BITS)}; these reach {far:.1f}", path)
    if version == 2:
        with atomic_path(path, suffix=".spz") as tmp:
            tmp.write_bytes(gzip.compress(encode_v2(g), compresslevel=6, mtime=0))
        return
    q, _ = unit_quats(g.quats_raw)
    n = len(g)
    shn = g.sh[:, 1:].astype(np.float32) if g.sh.shape[1] > 1 else np.zeros((n, 0, 3), np.float32)
    data = gsply.GSData.from_arrays(np.ascontiguousarray(g.means, np.float32),
                                    np.ascontiguousarray(g.log_scales, np.float32),
                                    np.ascontiguousarray(q, np.float32),
                                    np.ascontiguousarray(g.opacity_logits, np.float32),
                                    np.ascontiguousarray(g.sh[:, 0], np.float32), shn, format="ply")
    with atomic_path(path, suffix=".spz") as tmp:
        gsply.write_spz(tmp, data, version=3, fractional_bits=FRACTIONAL_BITS)


def encode_v2(g: GaussianModel) -> bytes:
    """The uncompressed SPZ version 2 stream of ``g``: the 16-byte header, then positions
    (24-bit fixed point), alphas, colours, log-scales, rotations (x, y, z of the unit
    quaternion with w >= 0, 8 bits each) and SH (8 bits, coefficient-major), attribute by
    attribute."""
    n, k = len(g), g.sh.shape[1] - 1
    degree = {0: 0, 3: 1, 8: 2, 15: 3}[k]
    u8 = lambda x: np.clip(np.round(x), 0, 255).astype(np.uint8)  # noqa: E731
    fixed = np.round(np.asarray(g.means, np.float64) * (1 << FRACTIONAL_BITS)).astype(np.int64) & 0xFFFFFF
    pos = np.stack([fixed & 0xFF, (fixed >> 8) & 0xFF, (fixed >> 16) & 0xFF], -1).astype(np.uint8)
    alpha = u8(1.0 / (1.0 + np.exp(-np.asarray(g.opacity_logits, np.float64))) * 255.0)
    colour = u8(np.asarray(g.sh[:, 0], np.float64) * (COLOR_SCALE * 255.0) + 127.5)
    scale = u8((np.asarray(g.log_scales, np.float64) + 10.0) * 16.0)
    q = np.asarray(g.quats_raw, np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), np.array([1.0, 0, 0, 0]))
    q = np.where(q[:, :1] < 0, -q, q)  # w >= 0: the reader derives it
    rot = u8(q[:, 1:] * 127.5 + 127.5)
    sh = u8(np.asarray(g.sh[:, 1:], np.float64).reshape(n, -1) * 128.0 + 128.0)
    header = struct.pack("<IIIBBBB", MAGIC, 2, n, degree, FRACTIONAL_BITS, 0, 0)
    return header + b"".join(a.tobytes() for a in (pos, alpha, colour, scale, rot, sh))
