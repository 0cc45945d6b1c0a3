"""mkkellogg ``.ksplat`` (GaussianSplats3D's ``SplatBuffer``), compression levels 0-2.

Layout: a 4096-byte main header (``u8`` major 0, minor >= 1; ``u32`` max sections @4,
splats @16; ``u16`` compression level @20; ``f32`` SH range @36/@40, 0 meaning
-1.5/1.5), ``max sections`` 1024-byte section headers, then each section's partial
bucket sizes (``u32``), bucket centres (``f32 x3``) and records. A record holds the
centre (level 0: ``f32``; 1-2: ``u16`` around its bucket centre,
``(u - range) * block / 2 / range``), the *linear* scale and the (w, x, y, z) rotation
(``f32`` or ``f16``), RGBA bytes as in ``.splat``, and SH (``f32``/``f16``/``u8`` over the
SH range) ordered band by band, channel-major within a band (R x3, G x3, B x3, then
R x5 ...). splat-transform's reader (``read-ksplat.ts``) is followed where the two
writers' docs are silent.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import SH_C0, GaussianModel
from gaussdet.io.splats._common import logit, model, read_bytes, sh_from_rest

MAIN_HEADER, SECTION_HEADER = 4096, 1024
# level -> (centre, scale, rotation, colour bytes, bytes per SH value)
_LEVELS = {0: (12, 12, 16, 4, 4), 1: (6, 6, 8, 4, 2), 2: (6, 6, 8, 4, 1)}
_SH_COUNT = {0: 0, 1: 9, 2: 24, 3: 45}


def read(path: str | os.PathLike) -> GaussianModel:
    """Gaussians from a ``.ksplat`` file (SH degree up to 2)."""
    raw = read_bytes(path)
    if len(raw) < MAIN_HEADER:
        raise GaussDetError(f"not a .ksplat file: {len(raw)} bytes, shorter than its 4096-byte header", path)
    major, minor = raw[0], raw[1]
    if major != 0 or minor < 1:
        raise GaussDetError(f"not a .ksplat file (version {major}.{minor}; expected 0.1 or later)", path)
    max_sections, n_total = struct.unpack_from("<I", raw, 4)[0], struct.unpack_from("<I", raw, 16)[0]
    level = struct.unpack_from("<H", raw, 20)[0]
    if level not in _LEVELS:
        raise GaussDetError(f"unknown .ksplat compression level {level} (0-2)", path)
    if n_total == 0:
        raise GaussDetError(".ksplat file holds no splats", path)
    sh_min, sh_max = struct.unpack_from("<ff", raw, 36)
    sh_min, sh_max = sh_min or -1.5, sh_max or 1.5
    if MAIN_HEADER + max_sections * SECTION_HEADER > len(raw):
        raise GaussDetError(f"truncated .ksplat file ({max_sections} section headers do not fit)", path)
    heads = [_section(raw, MAIN_HEADER + i * SECTION_HEADER, level) for i in range(max_sections)]
    degree = max((h["degree"] for h in heads if h["count"]), default=0)
    if degree > 3:
        raise GaussDetError(f".ksplat section with SH degree {degree} (0-3)", path)
    k_out = _SH_COUNT[degree]
    parts = []
    offset = MAIN_HEADER + max_sections * SECTION_HEADER
    for i, h in enumerate(heads):
        end = offset + h["storage"] + h["record"] * h["max_count"]
        if end > len(raw):
            raise GaussDetError(f"truncated .ksplat file: a section ends at byte {end} of {len(raw)}", path)
        if h["count"]:
            _check_section(path, i, h, level)
            parts.append(_decode_section(raw, offset, h, level, (sh_min, sh_max), k_out, path))
        offset = end
    if not parts:
        raise GaussDetError(f".ksplat file's {max_sections} sections hold no splats (its header says {n_total})", path)
    cat = [np.concatenate(p) for p in zip(*parts)]
    if len(cat[0]) != n_total:
        raise GaussDetError(f".ksplat header says {n_total} splats, its sections hold {len(cat[0])}", path)
    means, scales, quats, rgba, rest = cat
    dc = (rgba[:, :3] / 255.0 - 0.5) / SH_C0
    return model(means, np.where(scales > 0, np.log(np.maximum(scales, 1e-30)), -10.0), quats,
                 logit(rgba[:, 3] / 255.0), sh_from_rest(dc, rest if k_out else None))


def _section(raw: bytes, at: int, level: int) -> dict:
    count, max_count, bucket_size, bucket_count = struct.unpack_from("<IIII", raw, at)
    block = struct.unpack_from("<f", raw, at + 16)[0]
    storage = struct.unpack_from("<H", raw, at + 20)[0]
    qrange = struct.unpack_from("<I", raw, at + 24)[0] or (1 if level == 0 else 32767)
    full, partial = struct.unpack_from("<II", raw, at + 32)
    degree = struct.unpack_from("<H", raw, at + 40)[0]
    c, s, r, col, shb = _LEVELS[level]
    k = _SH_COUNT.get(degree, 0)
    return {"count": count, "max_count": max_count, "bucket_size": bucket_size, "bucket_count": bucket_count,
            "block": block, "qrange": qrange, "full": full, "partial": partial, "degree": degree,
            "storage": storage * bucket_count + 4 * partial, "bucket_storage": storage,
            "record": c + s + r + col + k * shb, "k": k}


def _check_section(path, i: int, h: dict, level: int) -> None:
    """What a section's records need, named: room for them, and (levels 1-2, positions
    relative to bucket centres) buckets with their centres stored."""
    def bad(what: str):
        raise GaussDetError(f".ksplat section {i}: {what}", path)

    if h["count"] > h["max_count"]:
        bad(f"{h['count']} splats in room for {h['max_count']}")
    if level == 0:
        return
    if h["bucket_count"] < 1:
        bad(f"{h['count']} splats and no bucket (compression level {level} stores positions by bucket)")
    if h["full"] and h["bucket_size"] < 1:
        bad(f"{h['full']} full buckets of size 0")
    if h["bucket_storage"] < 12:
        bad(f"buckets of {h['bucket_storage']} bytes (a bucket's centre takes 12)")
    if h["full"] + h["partial"] > h["bucket_count"]:
        bad(f"{h['full']} full and {h['partial']} partial buckets of {h['bucket_count']}")
    if h["full"] * h["bucket_size"] < h["count"] and not h["partial"]:
        bad(f"{h['count']} splats in {h['full']} buckets of {h['bucket_size']}")


def _decode_section(raw: bytes, at: int, h: dict, level: int, sh_range: tuple[float, float], k_out: int,
                    path=None):
    n, k = h["count"], h["k"]
    c, s, r, col, shb = _LEVELS[level]
    partial_sizes = np.frombuffer(raw, "<u4", h["partial"], at).astype(np.int64)
    centres = np.frombuffer(raw, "<f4", 3 * h["bucket_count"], at + 4 * h["partial"]).reshape(-1, 3)
    rec = np.frombuffer(raw, np.uint8, h["record"] * h["max_count"], at + h["storage"])
    rec = rec.reshape(h["max_count"], h["record"])[:n]

    def field(start: int, nbytes: int, dtype: str, width: int) -> np.ndarray:
        return np.ascontiguousarray(rec[:, start:start + nbytes]).view(dtype).reshape(n, width).astype(np.float64)

    fdt = "<f4" if level == 0 else "<f2"
    if level == 0:
        means = field(0, 12, "<f4", 3)
    else:
        # bucket of each record: full buckets of bucket_size, then the partial ones
        full_n = h["full"] * h["bucket_size"]
        idx = np.arange(n)
        bucket = np.where(idx < full_n, idx // max(h["bucket_size"], 1), 0)
        if n > full_n:
            bounds = full_n + np.cumsum(partial_sizes)
            bucket[full_n:] = h["full"] + np.searchsorted(bounds, idx[full_n:], side="right")
        if bucket.max() >= len(centres):
            raise GaussDetError(".ksplat records refer to a bucket past the section's bucket centres", path)
        step = h["block"] / 2.0 / h["qrange"]
        means = (field(0, 6, "<u2", 3) - h["qrange"]) * step + centres[bucket]
    scales = field(c, s, fdt, 3)
    quats = field(c + s, r, fdt, 4)
    rgba = rec[:, c + s + r:c + s + r + 4].astype(np.float64)
    rest = np.zeros((n, k_out))
    if k:
        start = c + s + r + col
        if level == 2:
            v = rec[:, start:start + k].astype(np.float64) / 255.0
            vals = sh_range[0] + v * (sh_range[1] - sh_range[0])
        else:
            vals = field(start, k * shb, fdt, k)
        # stored band by band, channel-major within a band -> f_rest channel-major overall
        for i in range(k):
            if i < 9:
                ch, co = divmod(i, 3)
            elif i < 24:
                ch, co = divmod(i - 9, 5)
                co += 3
            else:
                ch, co = divmod(i - 24, 7)
                co += 8
            rest[:, ch * (k_out // 3) + co] = vals[:, i]
    return means, scales, quats, rgba, rest

