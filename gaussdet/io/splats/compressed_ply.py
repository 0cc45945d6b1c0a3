"""PlayCanvas compressed PLY (``*.compressed.ply``), through gsply.

A binary PLY with a ``chunk`` element (per 256 Gaussians: position, log-scale and, in
newer files, colour ranges), a ``vertex`` element of four packed ``uint`` (position
11-10-11 bits, rotation 2-10-10-10 smallest three, log-scale 11-10-11, RGBA 8 bits
each, A the linear opacity) and an optional ``sh`` element of bytes over [-4, 4].
gsply decodes it exactly as splat-transform does (checked against its decode in the
tests); the header and the file size are checked here first so a damaged file gets
one line, not a NumPy error.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import gsply
import numpy as np

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import MAX_OPACITY_LOGIT, GaussianModel
from gaussdet.io.splats._common import model, unit_quats
from gaussdet.utils.atomic import atomic_path

_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
          "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_PACKED = ("packed_position", "packed_rotation", "packed_scale", "packed_color")


def read(path: str | os.PathLike) -> GaussianModel:
    """Gaussians from a compressed PLY (SH degree 0-3)."""
    path = Path(path)
    header = _header(path)
    n = check(path, header)
    try:
        d = gsply.plyread(path) if _in_order(header) else gsply.decompress_from_bytes(_reordered(path, header))
    except Exception as e:  # gsply raises ValueError, struct.error, IndexError... on bad data
        raise GaussDetError(f"unreadable compressed PLY ({type(e).__name__}: {e})", path) from None
    if len(d.means) != n:
        raise GaussDetError(f"compressed PLY decoded {len(d.means)} Gaussians, its header says {n}", path)
    shn = np.asarray(d.shN, np.float32).reshape(n, -1, 3) if d.shN is not None and np.size(d.shN) else None
    sh = np.asarray(d.sh0, np.float32)[:, None, :]
    if shn is not None:
        sh = np.concatenate([sh, shn], axis=1)
    # an A byte of 255 (or 0) is an infinite logit; clamp as splat-transform's engine does
    op = np.clip(np.asarray(d.opacities, np.float64), -MAX_OPACITY_LOGIT, MAX_OPACITY_LOGIT)
    return model(d.means, d.scales, d.quats, op, sh)


def check(path: Path, parsed=None) -> int:
    """Validate the header and the file size; the vertex count. ``parsed``: what
    :func:`_header` already read of the file."""
    header, elements = parsed or _header(path)
    names = {e[0]: e for e in elements}
    if "vertex" not in names or "chunk" not in names:
        raise GaussDetError("not a compressed PLY (needs 'chunk' and 'vertex' elements)", path)
    vprops = [p for p, _ in names["vertex"][2]]
    missing = [p for p in _PACKED if p not in vprops]
    if missing:
        raise GaussDetError(f"not a compressed PLY: vertex lacks {', '.join(missing)}", path)
    n, chunks = names["vertex"][1], names["chunk"][1]
    if n == 0:
        raise GaussDetError("compressed PLY has no Gaussians", path)
    if chunks != math.ceil(n / 256):
        raise GaussDetError(f"compressed PLY has {chunks} chunks for {n} Gaussians "
                            f"(expected {math.ceil(n / 256)})", path)
    if "sh" in names and len(names["sh"][2]) not in (9, 24, 45):
        raise GaussDetError(f"compressed PLY sh element has {len(names['sh'][2])} properties (9, 24 or 45)", path)
    expected = header + sum(count * sum(_SIZES[t] for _, t in props) for _, count, props in elements)
    size = path.stat().st_size
    if size != expected:
        raise GaussDetError(f"truncated or padded compressed PLY: {size} bytes, its header implies {expected}", path)
    return n


_ORDER = ("chunk", "vertex", "sh")  # the order PlayCanvas writes, which gsply's decoder reads by position


def _in_order(parsed) -> bool:
    names = [e[0] for e in parsed[1]]
    return names == [e for e in _ORDER if e in names]


def _reordered(path: Path, parsed) -> bytes:
    """The file with its elements in PlayCanvas's order (a PLY may list them in any order:
    they are read by name). ``parsed``: its :func:`_header`."""
    start, elements = parsed
    data = path.read_bytes()
    blocks, at = {}, start
    for name, count, props in elements:
        size = count * sum(_SIZES[t] for _, t in props)
        blocks[name] = (count, props, data[at:at + size])
        at += size
    head = ["ply", "format binary_little_endian 1.0"]
    for name in (e for e in _ORDER if e in blocks):
        count, props, _ = blocks[name]
        head += [f"element {name} {count}"] + [f"property {t} {p}" for p, t in props]
    body = b"".join(blocks[e][2] for e in _ORDER if e in blocks)
    return ("\n".join(head) + "\nend_header\n").encode("ascii") + body


def _header(path: Path) -> tuple[int, list[tuple[str, int, list[tuple[str, str]]]]]:
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply") or end < 0:
        raise GaussDetError("not a PLY file (no complete header)", path)
    lines = head[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in [ln.strip() for ln in lines]:
        raise GaussDetError("compressed PLY must be binary little-endian", path)
    elements: list = []
    for ln in lines:
        parts = ln.split()
        if parts[:1] == ["element"] and len(parts) == 3:
            if not parts[2].isdigit():
                raise GaussDetError(f"compressed PLY element '{parts[1]}' has count '{parts[2]}', not a whole number",
                                    path)
            if parts[1] in [e[0] for e in elements]:
                raise GaussDetError(f"compressed PLY has two '{parts[1]}' elements", path)
            elements.append((parts[1], int(parts[2]), []))
        elif parts[:1] == ["property"] and elements:
            if len(parts) != 3 or parts[1] not in _SIZES:
                raise GaussDetError(f"compressed PLY has an unexpected property line '{ln.strip()}'", path)
            elements[-1][2].append((parts[2], parts[1]))
    return end + len(b"end_header\n"), elements


def write(path: str | os.PathLike, g: GaussianModel) -> None:
    """Write the PlayCanvas compressed PLY (gsply's encoder), atomically. The Gaussians
    are put in Morton order first, as PlayCanvas's writer does: each chunk of 256 then
    holds neighbours, and its ranges (which every value is quantised within) are tight."""
    g = g.subset(morton_order(g.means))
    q, _ = unit_quats(g.quats_raw)
    shn = g.sh[:, 1:].astype(np.float32) if g.sh.shape[1] > 1 else None
    data = gsply.compress_to_bytes(np.ascontiguousarray(g.means, np.float32),
                                   np.ascontiguousarray(g.log_scales, np.float32),
                                   np.ascontiguousarray(q, np.float32),
                                   np.ascontiguousarray(g.opacity_logits, np.float32),
                                   np.ascontiguousarray(g.sh[:, 0], np.float32), shn)
    with atomic_path(path, suffix=".compressed.ply") as tmp:
        tmp.write_bytes(data)


MORTON_BITS = 10  # per axis: a 30-bit code
REFINE_ABOVE = 256  # a run of more Gaussians with one code (a chunk's worth) is ordered again within its own extent


def morton_order(means: np.ndarray) -> np.ndarray:
    """[N] permutation of ``means`` [N, 3] into Z-order: positions quantised to 10 bits an
    axis over their extent, codes sorted stably; a run of more than 256 sharing a code is
    ordered the same way within its own extent (dense clusters get finer cells)."""
    means = np.asarray(means, np.float64)
    order = np.arange(len(means))
    _morton_sort(means, order)
    return order


def _morton_sort(means: np.ndarray, idx: np.ndarray) -> None:
    """Sort ``idx`` (a view, in place) by the Morton code of ``means[idx]``."""
    p = means[idx]
    lo, hi = p.min(0), p.max(0)
    span = hi - lo
    if not np.isfinite(span).all() or not span.any():
        return  # one position (or no finite extent): nothing to order
    cells = 1 << MORTON_BITS
    q = np.floor((p - lo) * np.where(span > 0, cells / np.where(span > 0, span, 1), 0))
    q = np.clip(q, 0, cells - 1).astype(np.uint64)
    code = _spread(q[:, 0]) | (_spread(q[:, 1]) << np.uint64(1)) | (_spread(q[:, 2]) << np.uint64(2))
    k = np.argsort(code, kind="stable")
    idx[:] = idx[k]
    code = code[k]
    starts = np.flatnonzero(np.r_[True, code[1:] != code[:-1]])
    ends = np.r_[starts[1:], len(code)]
    for a, b in zip(starts, ends):
        if b - a > REFINE_ABOVE:
            _morton_sort(means, idx[a:b])


def _spread(v: np.ndarray) -> np.ndarray:
    """10-bit integers [N] with two zero bits inserted after each bit."""
    v = v & np.uint64(0x3FF)
    v = (v | (v << np.uint64(16))) & np.uint64(0xFF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
    return v
