"""Every splat format users have, behind one reader and one writer.

================  =======================  ===========================================
format            files                    decoder
================  =======================  ===========================================
``ply``           ``*.ply`` (INRIA 3DGS)   :func:`gaussdet.io.gaussians.read_ply`
``compressed-ply``  ``*.compressed.ply``     gsply (``plyread`` / ``plywrite``)
``sog``           ``*.sog``, ``meta.json``  own (:mod:`.sog`; Pillow decodes the WebP)
``spz``           ``*.spz``                gsply (``read_spz`` / ``write_spz``)
``splat``         ``*.splat``              own (:mod:`.splat`, antimatter15)
``ksplat``        ``*.ksplat``             own (:mod:`.ksplat`, mkkellogg)
================  =======================  ===========================================

The format is taken from the file's content (PLY header, zip, gzip or NGSP magic) and,
for the two header-less formats, from its name. Every reader returns the same
:class:`GaussianModel` a PLY gives (stored values: log scales, opacity logits, SH
``[N, K, 3]``), in the PLY frame: every format here stores that frame as written by
splat-transform and the Niantic CLI, so no axis is flipped.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.io.gaussians import GaussianModel, read_ply, write_ply
from gaussdet.io.splats import compressed_ply, ksplat, sog, splat, spz


@dataclass(frozen=True)
class SplatFormat:
    """What a format is and keeps (what ``gaussdet info`` says about a file)."""

    name: str
    suffix: str  # what a written file's name ends with
    keeps: str  # SH degree and quantisation, in words
    library: str  # who decodes it
    writable: bool


FORMATS: dict[str, SplatFormat] = {f.name: f for f in (
    SplatFormat("ply", ".ply", "float32 everything, SH degree 0-3, extra properties", "plyfile", True),
    SplatFormat("compressed-ply", ".compressed.ply",
                "chunks of 256: position 11-10-11 bits, log-scale 11-10-11 bits and colour 8 bits per "
                "channel within each chunk's range, rotation 2-10-10-10 (smallest three), SH 8 bits "
                "over [-4, 4], SH degree 0-3", "gsply", True),
    SplatFormat("sog", ".sog",
                "lossless WebP textures: position 16 bits per axis (log-encoded), rotation 8 bits "
                "(smallest three), scales and colours through 256-entry codebooks, opacity 8 bits, "
                "SH 1-3 bands through a palette of SH vectors", "own (Pillow for WebP)", True),
    SplatFormat("spz", ".spz",
                "position 24-bit fixed point (12 fractional bits), log-scale, opacity and colour 8 "
                "bits, rotation 24-bit (v2, the version written: w >= 0 implied) or 32-bit smallest three "
                "(v3-4), SH 8 bits, SH degree 0-3", "gsply; version 2 written by our encoder", True),
    SplatFormat("splat", ".splat",
                "float32 position and linear scale, 8-bit RGBA and rotation, no SH (degree 0)",
                "own", False),
    SplatFormat("ksplat", ".ksplat",
                "level 0 float32; levels 1-2: 16-bit positions per bucket, float16 scale and "
                "rotation, 8-bit RGBA, SH float16 (1) or 8 bits (2), SH degree 0-2", "own", False),
)}
WRITE_FORMATS = tuple(n for n, f in FORMATS.items() if f.writable)
# every suffix a splat file may have, longest first (".compressed.ply" before ".ply")
SUFFIXES = (".compressed.ply", ".ply", ".sog", ".spz", ".splat", ".ksplat")


def detect_format(path: str | os.PathLike) -> str:
    """The format of a splat file (a key of :data:`FORMATS`), from its content and name;
    a one-line :class:`GaussDetError` for a file that is none of them."""
    path = Path(path)
    if not path.is_file():
        raise GaussDetError("file not found", path)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)  # a PLY header with long comments still ends inside it
    except OSError as e:
        raise GaussDetError(f"cannot read ({e.strerror or e})", path) from None
    name = path.name.lower()
    if head.startswith(b"ply\n") or head.startswith(b"ply\r\n"):
        return "compressed-ply" if b"packed_position" in head.split(b"end_header")[0] else "ply"
    if head.startswith(b"PK\x03\x04"):
        return "sog"
    if name.endswith(".json") and head.lstrip().startswith(b"{"):
        return "sog"  # unbundled SOG: meta.json next to its WebP textures
    if head.startswith(b"\x1f\x8b") or head.startswith(b"NGSP"):
        return "spz"
    if name.endswith(".ksplat"):
        return "ksplat"
    if name.endswith(".splat"):
        return "splat"
    for fmt, what in ((".ply", "a PLY (no 'ply' header)"), (".sog", "a SOG (not a zip)"),
                      (".spz", "an SPZ (no gzip or NGSP magic)")):
        if name.endswith(fmt):
            raise GaussDetError(f"not {what}", path)
    raise GaussDetError("not a splat file GaussDet reads (expected .ply, .compressed.ply, .sog, meta.json, "
                        ".spz, .splat or .ksplat)", path)


def is_splat_path(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a splat file by its name (no reading)."""
    name = Path(path).name.lower()
    return name.endswith(SUFFIXES) or name == "meta.json"


def read_gaussians(path: str | os.PathLike, drop_invalid: bool = False, format: str | None = None) -> GaussianModel:
    """Read Gaussians from any supported splat file (see the module table); ``format``:
    what :func:`detect_format` already said of it (detected here when None).

    +-inf opacity logits are clamped; other NaN/Inf values are an error unless
    ``drop_invalid`` (then those rows are dropped), as for a PLY
    (:meth:`GaussianModel.checked`). Every problem is one :class:`GaussDetError` naming the file."""
    path = Path(path)
    fmt = format or detect_format(path)
    if fmt == "ply":
        return read_ply(path, drop_invalid=drop_invalid)
    reader = {"compressed-ply": compressed_ply.read, "sog": sog.read, "spz": spz.read,
              "splat": splat.read, "ksplat": ksplat.read}[fmt]
    with np.errstate(all="ignore"):  # damaged values are judged by checked(), in one line
        return reader(path).checked(path, drop_invalid)


def format_for_path(path: str | os.PathLike) -> str:
    """The writable format a file name asks for (``x.sog`` -> ``sog``)."""
    name = Path(path).name.lower()
    for fmt in ("compressed-ply", "ply", "sog", "spz"):
        if name.endswith(FORMATS[fmt].suffix):
            return fmt
    raise ConfigError("cannot tell the splat format from the name (end it in "
                      f"{', '.join(FORMATS[f].suffix for f in WRITE_FORMATS)})", path)


def write_gaussians(path: str | os.PathLike, model: GaussianModel, format: str | None = None) -> Path:
    """Write ``model`` as ``format`` (default: from the file name), atomically."""
    fmt = format or format_for_path(path)
    if fmt not in WRITE_FORMATS:
        raise ConfigError(f"cannot write '{fmt}' (writable: {', '.join(WRITE_FORMATS)})")
    if len(model) == 0 and fmt != "ply":  # an empty PLY is valid; the packed formats hold >= 1
        raise GaussDetError(f"no Gaussians to write ({fmt} cannot hold an empty set)", path)
    if fmt == "ply":
        write_ply(path, model)
    else:
        {"compressed-ply": compressed_ply.write, "sog": sog.write, "spz": spz.write}[fmt](path, model)
    return Path(path)


__all__ = ["FORMATS", "SUFFIXES", "WRITE_FORMATS", "SplatFormat", "detect_format",
           "format_for_path", "is_splat_path", "read_gaussians", "write_gaussians"]
