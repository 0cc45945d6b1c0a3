"""PlayCanvas SOG: lossless WebP textures described by ``meta.json``, bundled in a
``.sog`` zip or side by side (``meta.json`` + ``*.webp``).

Pixel ``i`` of every texture is Gaussian ``i`` (row-major from the top left).
Version 2 (what splat-transform 3.x writes and reads):

* ``means``: two textures, low and high byte of a 16-bit value per axis; the value
  lerps ``mins``/``maxs`` of ``n = sign(x) * ln(1 + |x|)``, so ``x = sign(n)(e^|n| - 1)``.
* ``quats``: smallest three; A = 252 + the index of the largest of (w, x, y, z), RGB
  the other three in index order as ``(b / 255 * 2 - 1) / sqrt(2)``; the largest is
  ``sqrt(1 - sum of squares)``.
* ``scales``: RGB index a 256-entry codebook of log scales.
* ``sh0``: RGB index a 256-entry codebook of ``f_dc``; A / 255 is the linear opacity.
* ``shN`` (optional): a palette of SH vectors; labels ``R + 256 G`` pick an entry, entry
  ``L`` is the ``K`` pixels from column ``(L % 64) * K`` of row ``L // 64`` of the
  centroids texture, pixel ``k``'s RGB indexing a 256-entry codebook for coefficient
  ``k`` of channels R, G, B.

The legacy layout (no ``version``: per-axis 8-bit lerps over ``mins``/``maxs``, the
opacity stored as a lerped logit) is read too. Version 3 (exponential-map rotations) is
not: splat-transform 3.7 does not read it either, so no file to check against exists.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.splats._common import logit, model, sigmoid, unit_quats
from gaussdet.utils.atomic import atomic_path

_SH_COEFFS = {1: 3, 2: 8, 3: 15}
_BAND_OF_COEFFS = {v: k for k, v in _SH_COEFFS.items()}
# palette entries addressable by 16-bit labels
MAX_PALETTE = 65536


# ---------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------
MAX_META_BYTES = 16 << 20  # a meta.json is a few KB; one of 16 MB is not a SOG's
MAX_ENTRY_RATIO = 1032  # deflate expands a stored byte to at most this many
MAX_SIDE = 16384


def read(path: str | os.PathLike) -> GaussianModel:
    """Gaussians from a ``.sog`` zip or an unbundled ``meta.json``. Every size is bounded
    before anything is decoded: a zip entry by what deflate can expand it to (and read no
    further than it declares), meta.json to 16 MB, a texture's pixels by the Gaussian count
    (its WebP header is read before its pixels)."""
    path = Path(path)
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as z:
                names = {Path(n).name: n for n in z.namelist()}
                if "meta.json" not in names:
                    raise GaussDetError("not a SOG file: the zip has no meta.json", path)

                def load(name: str, limit: int | None = None) -> bytes:
                    if not isinstance(name, str) or name not in names:
                        raise GaussDetError(f"SOG texture {name!r} is missing from the zip", path)
                    return _entry(path, z, names[name], limit)

                return _decode(path, _meta(path, load("meta.json", MAX_META_BYTES)), load)
        except (zipfile.BadZipFile, OSError, EOFError) as e:
            raise GaussDetError(f"damaged SOG zip ({type(e).__name__}: {e})", path) from None
    try:
        if path.stat().st_size > MAX_META_BYTES:
            raise GaussDetError(f"not a SOG meta.json ({path.stat().st_size} bytes; a meta.json is a few KB)", path)
        raw = path.read_bytes()
    except OSError as e:
        raise GaussDetError(f"not a SOG meta.json ({type(e).__name__}: {e})", path) from None

    def load_file(name: str, limit: int | None = None) -> bytes:
        f = path.parent / name if isinstance(name, str) else None
        if f is None or Path(name).name != name or not f.is_file():
            raise GaussDetError(f"SOG texture {name!r} is missing next to meta.json", path)
        if limit is not None and f.stat().st_size > limit:
            raise GaussDetError(f"SOG texture '{name}' is {f.stat().st_size} bytes, more than its Gaussians need", path)
        return f.read_bytes()

    return _decode(path, _meta(path, raw), load_file)


def _entry(path: Path, z: zipfile.ZipFile, name: str, limit: int | None) -> bytes:
    """A zip entry's bytes, refused when it would expand past what deflate allows or past
    ``limit``, and read no further than it declares."""
    info = z.getinfo(name)
    if info.flag_bits & 0x1:
        raise GaussDetError(f"SOG zip entry '{name}' is encrypted", path)
    if info.file_size > MAX_ENTRY_RATIO * max(info.compress_size, 1) + 1024 or (limit and info.file_size > limit):
        raise GaussDetError(f"SOG zip entry '{name}' declares {info.file_size} bytes from {info.compress_size}: "
                            f"not a SOG texture", path)
    try:
        with z.open(info) as f:
            data = f.read(info.file_size + 1)
    except RuntimeError as e:  # zipfile's word for a password or an unknown method
        raise GaussDetError(f"SOG zip entry '{name}' cannot be read ({e})", path) from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise GaussDetError(f"damaged SOG zip entry '{name}' ({type(e).__name__}: {e})", path) from None
    if len(data) != info.file_size:
        raise GaussDetError(f"SOG zip entry '{name}' holds {len(data)} bytes, its header says {info.file_size}", path)
    return data


def _meta(path: Path, raw: bytes):
    try:
        return json.loads(raw)
    except (ValueError, RecursionError) as e:  # RecursionError: JSON nested thousands deep
        raise GaussDetError(f"SOG meta.json is not valid JSON ({type(e).__name__})", path) from None


def _decode(path: Path, meta, load) -> GaussianModel:
    if not isinstance(meta, dict) or "means" not in meta:
        raise GaussDetError("not a SOG meta.json (no 'means')", path)
    version = meta.get("version")
    if version not in (None, 2):
        raise GaussDetError(f"SOG version {version!r} is not supported (versions 1 and 2 are)", path)
    try:
        if version == 2:
            _check_v2(path, meta)
            return _decode_v2(path, meta, load)
        return _decode_v1(path, meta, load)
    except (KeyError, TypeError, IndexError, ValueError) as e:
        raise GaussDetError(f"SOG meta.json lacks or misstates {e}", path) from None


def _check_v2(path: Path, meta: dict) -> None:
    """The types version 2's meta.json must have, named where one is wrong."""
    def bad(where: str, what: str):
        raise GaussDetError(f"SOG meta.json '{where}' must be {what}, got {_short(_get(meta, where))}", path)

    def numbers(where: str, k: int):
        v = _get(meta, where)
        if not (isinstance(v, list) and len(v) == k and all(_is_number(x) for x in v)):
            bad(where, f"{k} numbers")

    def files(where: str, k: int):
        v = _get(meta, where)
        if not (isinstance(v, list) and len(v) >= k and all(isinstance(x, str) for x in v)):
            bad(where, f"a list of {k} file names")

    for key in ("means", "quats", "scales", "sh0"):
        if not isinstance(meta.get(key), dict):
            bad(key, "an object")
    numbers("means.mins", 3)
    numbers("means.maxs", 3)
    files("means.files", 2)
    files("quats.files", 1)
    files("scales.files", 1)
    files("sh0.files", 1)
    numbers("scales.codebook", 256)
    numbers("sh0.codebook", 256)
    if meta.get("shN"):
        if not isinstance(meta["shN"], dict):
            bad("shN", "an object")
        b = meta["shN"].get("bands")
        if not isinstance(b, int) or isinstance(b, bool) or b not in _SH_COEFFS:
            bad("shN.bands", "1, 2 or 3")
        numbers("shN.codebook", 256)
        files("shN.files", 2)
        c = meta["shN"].get("count")
        if not isinstance(c, int) or isinstance(c, bool) or not 0 < c <= MAX_PALETTE:
            bad("shN.count", f"an integer in 1..{MAX_PALETTE}")


def _get(meta: dict, where: str):
    v = meta
    for k in where.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    return v


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _short(v) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _image(path: Path, load, name: str, max_pixels: int) -> np.ndarray:
    """[H, W, 4] uint8 of a lossless WebP entry, its size checked from its header first."""
    try:
        # a lossless WebP is never larger than its raw RGBA pixels (plus its headers)
        with Image.open(io.BytesIO(load(name, 4 * max_pixels + 65536))) as im:
            if im.format != "WEBP":
                raise GaussDetError(f"SOG texture '{name}' is {im.format}, not WebP", path)
            w, h = im.size
            if w > MAX_SIDE or h > MAX_SIDE or w * h > max_pixels:
                raise GaussDetError(f"SOG texture '{name}' is {w}x{h} pixels, more than {max_pixels} "
                                    f"this file's Gaussians need", path)
            return np.asarray(im.convert("RGBA"), np.uint8)
    except Image.DecompressionBombError:  # Pillow's own bound, below which ours refuses first
        raise GaussDetError(f"SOG texture '{name}' claims an image too large to decode", path) from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise GaussDetError(f"SOG texture '{name}' is unreadable ({type(e).__name__})", path) from None


def _texture(path: Path, load, name: str, count: int) -> np.ndarray:
    """[count, 4] uint8 RGBA of the first ``count`` pixels of a lossless WebP (a texture
    holds a pixel a Gaussian, rows rounded up: more than twice that is not a SOG's)."""
    flat = _image(path, load, name, 2 * count + 65536).reshape(-1, 4)
    if len(flat) < count:
        raise GaussDetError(f"SOG texture '{name}' has {len(flat)} pixels for {count} Gaussians", path)
    return flat[:count]


def _count(path: Path, meta) -> int:
    n = meta["count"]
    if not isinstance(n, int) or isinstance(n, bool) or not 0 < n <= MAX_SIDE * MAX_SIDE:
        raise GaussDetError(f"SOG meta.json count is {n!r}; expected a positive integer", path)
    return n


def _decode_v2(path: Path, meta: dict, load) -> GaussianModel:
    n = _count(path, meta)
    lo = _texture(path, load, meta["means"]["files"][0], n).astype(np.int64)
    hi = _texture(path, load, meta["means"]["files"][1], n).astype(np.int64)
    mins, maxs = np.asarray(meta["means"]["mins"], np.float64), np.asarray(meta["means"]["maxs"], np.float64)
    span = np.where(maxs - mins != 0, maxs - mins, 1.0)
    v = mins + span * ((lo[:, :3] | (hi[:, :3] << 8)) / 65535.0)
    means = np.sign(v) * np.expm1(np.abs(v))

    q = _texture(path, load, meta["quats"]["files"][0], n)
    quats = _unpack_quats(q)

    s_code = _codebook(path, meta["scales"]["codebook"], "scales")
    scales = s_code[_texture(path, load, meta["scales"]["files"][0], n)[:, :3]]

    c0 = _texture(path, load, meta["sh0"]["files"][0], n)
    c_code = _codebook(path, meta["sh0"]["codebook"], "sh0")
    dc = c_code[c0[:, :3]]
    opacity = logit(c0[:, 3] / 255.0)

    sh = np.zeros((n, 1, 3))
    sh[:, 0] = dc
    shn = meta.get("shN")
    if shn:
        bands = shn["bands"]
        if bands not in _SH_COEFFS:
            raise GaussDetError(f"SOG shN bands is {bands!r}; expected 1, 2 or 3", path)
        k = _SH_COEFFS[bands]
        code = _codebook(path, shn["codebook"], "shN")
        labels_px = _texture(path, load, shn["files"][1], n).astype(np.int64)
        labels = labels_px[:, 0] | (labels_px[:, 1] << 8)
        cen = _image(path, load, shn["files"][0], 64 * k * (MAX_PALETTE // 64))
        if cen.shape[1] != 64 * k:
            raise GaussDetError(f"SOG shN centroids are {cen.shape[1]} pixels wide; {bands} bands need {64 * k}", path)
        palette = cen.reshape(-1, k, 4)[:, :, :3]  # [rows * 64, K, RGB]
        count = min(int(shn["count"]), len(palette))
        ok = labels < count  # out-of-range labels decode to zero SH, as splat-transform does
        rest = np.zeros((n, k, 3))
        rest[ok] = code[palette[labels[ok]]]
        sh = np.concatenate([sh, rest], axis=1)
    return model(means, scales, quats, opacity, sh)


def _decode_v1(path: Path, meta: dict, load) -> GaussianModel:
    """The legacy layout: no ``version``, per-axis 8-bit lerps (splat-transform's
    ``read-sog-v1``)."""
    means_meta = meta["means"]
    shape = means_meta.get("shape") or [0]
    n = int(meta.get("count") or shape[0])
    if n <= 0:
        raise GaussDetError("SOG meta.json gives no Gaussian count", path)
    lo = _texture(path, load, means_meta["files"][0], n).astype(np.int64)
    hi = _texture(path, load, means_meta["files"][1], n).astype(np.int64)
    mins, maxs = np.asarray(means_meta["mins"], np.float64), np.asarray(means_meta["maxs"], np.float64)
    v = mins + (maxs - mins) * ((lo[:, :3] | (hi[:, :3] << 8)) / 65535.0)
    means = np.sign(v) * np.expm1(np.abs(v))
    quats = _unpack_quats(_texture(path, load, meta["quats"]["files"][0], n))
    sc = meta["scales"]
    s = _texture(path, load, sc["files"][0], n)[:, :3] / 255.0
    scales = np.asarray(sc["mins"]) + (np.asarray(sc["maxs"]) - np.asarray(sc["mins"])) * s
    c = meta["sh0"]
    c0 = _texture(path, load, c["files"][0], n) / 255.0
    cmin, cmax = np.asarray(c["mins"], np.float64), np.asarray(c["maxs"], np.float64)
    vals = cmin + (cmax - cmin) * c0
    sh = vals[:, None, :3]
    opacity = vals[:, 3]  # a logit, lerped
    shn = meta.get("shN")
    if shn:
        labels_px = _texture(path, load, shn["files"][1], n).astype(np.int64)
        labels = labels_px[:, 0] | (labels_px[:, 1] << 8)
        cen = _image(path, load, shn["files"][0], 15 * 64 * (MAX_PALETTE // 64))
        k = cen.shape[1] // 64
        if k not in _BAND_OF_COEFFS:
            raise GaussDetError(f"SOG shN centroids are {cen.shape[1]} pixels wide (192, 512 or 960 expected)", path)
        palette = cen.reshape(-1, k, 4)[:, :, :3] / 255.0
        lo_, hi_ = float(shn["mins"]), float(shn["maxs"])
        rest = np.zeros((n, k, 3))
        ok = labels < len(palette)
        rest[ok] = lo_ + (hi_ - lo_) * palette[labels[ok]]
        sh = np.concatenate([sh, rest], axis=1)
    return model(means, scales, quats, opacity, sh)


def _codebook(path: Path, values, name: str) -> np.ndarray:
    code = np.asarray(values, np.float64)
    if code.shape != (256,):
        raise GaussDetError(f"SOG {name} codebook has {code.size} entries; expected 256", path)
    return code


# the other three components' indices for each largest one (w, x, y, z order)
_OTHERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def _unpack_quats(px: np.ndarray) -> np.ndarray:
    tag = px[:, 3].astype(np.int64) - 252
    ok = (tag >= 0) & (tag <= 3)
    t = np.where(ok, tag, 0)
    abc = (px[:, :3] / 255.0 * 2.0 - 1.0) / math.sqrt(2.0)
    q = np.zeros((len(px), 4))
    rows = np.arange(len(px))[:, None]
    q[rows, _OTHERS[t]] = abc
    q[np.arange(len(px)), t] = np.sqrt(np.maximum(0.0, 1.0 - (abc ** 2).sum(1)))
    q[~ok] = (1.0, 0.0, 0.0, 0.0)  # a tag outside 252-255: identity, as splat-transform
    return q


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------
def write(path: str | os.PathLike, g: GaussianModel, bundled: bool | None = None) -> None:
    """Write SOG version 2: a ``.sog`` zip, or (a path named ``meta.json``) the meta
    and its WebP textures side by side. Deterministic for the same Gaussians."""
    path = Path(path)
    files = encode(g)
    if bundled is None:
        bundled = path.name.lower() != "meta.json"
    if bundled:
        with atomic_path(path) as tmp:
            with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as z:
                for name, data in files.items():
                    info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))  # reproducible bytes
                    z.writestr(info, data)
        return
    for name, data in files.items():  # textures first, meta.json last: a reader never sees a half set
        with atomic_path(path.parent / name) as tmp:
            tmp.write_bytes(data)


def encode(g: GaussianModel) -> dict[str, bytes]:
    """The SOG v2 files (name -> bytes) of ``g``, ``meta.json`` last."""
    n = len(g)
    w = int(math.ceil(math.sqrt(n) / 4) * 4)
    h = int(math.ceil(n / w / 4) * 4)

    def webp(rgba: np.ndarray, width: int = w, height: int = h) -> bytes:
        img = np.zeros((width * height, 4), np.uint8)
        img[:len(rgba)] = rgba
        buf = io.BytesIO()
        # exact: keep RGB where A is 0 (the quaternion tag or an opacity of 0)
        Image.fromarray(img.reshape(height, width, 4), "RGBA").save(buf, format="WEBP", lossless=True, exact=True)
        return buf.getvalue()

    files: dict[str, bytes] = {}
    means = g.means.astype(np.float64)
    nl = np.sign(means) * np.log1p(np.abs(means))
    mins, maxs = nl.min(0), nl.max(0)
    span = np.where(maxs > mins, maxs - mins, 1.0)
    q16 = np.clip(np.round((nl - mins) / span * 65535), 0, 65535).astype(np.int64)
    alpha = np.full((n, 1), 255, np.uint8)
    files["means_l.webp"] = webp(np.hstack([(q16 & 255).astype(np.uint8), alpha]))
    files["means_u.webp"] = webp(np.hstack([(q16 >> 8).astype(np.uint8), alpha]))

    q, big = unit_quats(g.quats_raw)
    others = q[np.arange(n)[:, None], _OTHERS[big]] * math.sqrt(2.0)
    qpx = np.clip(np.round((others * 0.5 + 0.5) * 255), 0, 255).astype(np.uint8)
    files["quats.webp"] = webp(np.hstack([qpx, (252 + big).astype(np.uint8)[:, None]]))

    s_code, s_idx = _quantise(g.log_scales.astype(np.float64))
    files["scales.webp"] = webp(np.hstack([s_idx, alpha]))

    c_code, c_idx = _quantise(g.sh[:, 0].astype(np.float64))
    op = np.clip(np.round(sigmoid(g.opacity_logits) * 255), 0, 255).astype(np.uint8)[:, None]
    files["sh0.webp"] = webp(np.hstack([c_idx, op]))

    meta: dict = {
        "version": 2, "asset": {"generator": "gaussdet"}, "count": n,
        "means": {"mins": mins.tolist(), "maxs": maxs.tolist(), "files": ["means_l.webp", "means_u.webp"]},
        "scales": {"codebook": s_code.tolist(), "files": ["scales.webp"]},
        "quats": {"files": ["quats.webp"]},
        "sh0": {"codebook": c_code.tolist(), "files": ["sh0.webp"]},
    }
    k = g.sh.shape[1] - 1
    if k:
        palette, labels = _palette(g.sh[:, 1:].astype(np.float64))
        p_code, p_idx = _quantise(palette.reshape(len(palette), k * 3))
        p_idx = p_idx.reshape(len(palette), k, 3)
        rows = int(math.ceil(len(palette) / 64))
        cen = np.zeros((rows * 64, k, 4), np.uint8)
        cen[:len(palette), :, :3] = p_idx
        cen[:, :, 3] = 255
        files["shN_centroids.webp"] = webp(cen.reshape(-1, 4), 64 * k, rows)
        lab = np.zeros((n, 4), np.uint8)
        lab[:, 0], lab[:, 1], lab[:, 3] = labels & 255, labels >> 8, 255
        files["shN_labels.webp"] = webp(lab)
        meta["shN"] = {"count": int(len(palette)), "bands": _BAND_OF_COEFFS[k], "codebook": p_code.tolist(),
                       "files": ["shN_centroids.webp", "shN_labels.webp"]}
    files["meta.json"] = json.dumps(meta).encode()
    return files


def _quantise(values: np.ndarray, size: int = 256, iters: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A ``size``-entry codebook for all of ``values`` (1-D k-means from quantiles) and
    each value's index in it (same shape, uint8)."""
    flat = values.ravel()
    uniq = np.unique(flat)
    if len(uniq) <= size:  # few distinct values: the codebook holds them exactly
        code = np.concatenate([uniq, np.full(size - len(uniq), uniq[-1])])
    else:
        code = np.quantile(uniq, np.linspace(0, 1, size))
        srt = np.sort(flat)
        for _ in range(iters):
            cuts = np.searchsorted(srt, (code[1:] + code[:-1]) / 2)
            sums = np.add.reduceat(srt, np.r_[0, cuts]) if len(srt) else np.zeros(size)
            counts = np.diff(np.r_[0, cuts, len(srt)])
            # reduceat repeats a value where a bin is empty; keep the old centre there
            sums = np.where(counts > 0, sums, code * np.maximum(counts, 1))
            code = np.where(counts > 0, sums / np.maximum(counts, 1), code)
            code = np.maximum.accumulate(code)
        # k-means pulls the end entries inwards; the extremes (the brightest colour,
        # the largest scale) are few but visible, so keep them exact
        code[0], code[-1] = uniq[0], uniq[-1]
        code = np.maximum.accumulate(code)
    idx = _nearest(code, flat)
    return code, idx.reshape(values.shape).astype(np.uint8)


def _nearest(code: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Index of the nearest entry of the sorted ``code`` for each of ``x``."""
    i = np.clip(np.searchsorted(code, x), 1, len(code) - 1)
    return np.where(np.abs(x - code[i - 1]) <= np.abs(code[i] - x), i - 1, i)


def _palette(rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The SH vectors' palette ([P, K, 3]) and each Gaussian's label ([N] int64): for at
    most 65,536 Gaussians their distinct vectors (exact); beyond, a median-cut palette of
    65,536 cells (deterministic; splat-transform runs k-means on a GPU instead)."""
    n = len(rest)
    flat = rest.reshape(n, -1)
    if n <= MAX_PALETTE:
        uniq, labels = np.unique(flat, axis=0, return_inverse=True)
        return uniq.reshape(len(uniq), *rest.shape[1:]), labels.ravel().astype(np.int64)
    labels = _median_cut(_principal(flat, 8), int(math.log2(MAX_PALETTE)))
    counts = np.bincount(labels, minlength=MAX_PALETTE).astype(np.float64)
    sums = np.zeros((MAX_PALETTE, flat.shape[1]))
    np.add.at(sums, labels, flat)
    palette = sums / np.maximum(counts, 1)[:, None]
    return palette.reshape(MAX_PALETTE, *rest.shape[1:]), labels


def _principal(x: np.ndarray, d: int) -> np.ndarray:
    """[N, d] coordinates along the d directions of largest variance (from a fixed
    sample): where to cut, at a fraction of the cost of all 3K dimensions."""
    sample = x[:: max(1, len(x) // 65536)]
    mu = sample.mean(0)
    _, _, vt = np.linalg.svd(sample - mu, full_matrices=False)
    return (x - mu) @ vt[:d].T


def _median_cut(x: np.ndarray, levels: int) -> np.ndarray:
    """[N] labels in [0, 2**levels): each level splits every cell at the median of its
    widest dimension (all cells at once: one stable sort per level)."""
    n = len(x)
    order = np.arange(n)
    cell = np.zeros(n, np.int64)  # cell of order[i], cells contiguous in order
    for _ in range(levels):
        xs = x[order]
        starts = np.r_[0, np.flatnonzero(np.diff(cell)) + 1]
        sizes = np.diff(np.r_[starts, n])
        lo = np.minimum.reduceat(xs, starts)
        hi = np.maximum.reduceat(xs, starts)
        dim = np.argmax(hi - lo, axis=1)
        key = xs[np.arange(n), np.repeat(dim, sizes)]
        perm = np.lexsort((key, cell))
        order, cell = order[perm], cell[perm]
        rank = np.arange(n) - np.repeat(starts, sizes)
        cell = cell * 2 + (rank >= np.repeat(sizes // 2, sizes))
    labels = np.empty(n, np.int64)
    labels[order] = cell
    return labels
