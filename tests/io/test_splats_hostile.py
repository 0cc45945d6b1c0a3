"""Splat files as a hostile user makes them (#42): each one a one-line error naming the
file, exit 2, no traceback, or, where the file is valid but unusual, the right decode."""

import gzip
import json
import struct
import time
import tracemalloc
import zipfile

import numpy as np
import pytest

from gaussdet.cli import main
from gaussdet.errors import GaussDetError
from gaussdet.io.splats import detect_format, read_gaussians
from tests.io.test_splats import SPLATS

CPLY = SPLATS / "donut.compressed.ply"


def _cply_parts(raw: bytes):
    """(header lines, [(element line, property lines, data)]) of a compressed PLY."""
    end = raw.index(b"end_header\n")
    lines = raw[:end].decode().splitlines()
    sizes = {"float": 4, "uint": 4, "uchar": 1}
    head, elements, at = [], [], end + len(b"end_header\n")
    for ln in lines:
        if ln.startswith("element"):
            elements.append([ln, []])
        elif ln.startswith("property") and elements:
            elements[-1][1].append(ln)
        else:
            head.append(ln)
    out = []
    for ln, props in elements:
        n = int(ln.split()[2]) * sum(sizes[p.split()[1]] for p in props)
        out.append((ln, props, raw[at:at + n]))
        at += n
    return head, out


def _cply(head, elements) -> bytes:
    text = head + [x for ln, props, _ in elements for x in [ln, *props]] + ["end_header"]
    return ("\n".join(text) + "\n").encode() + b"".join(d for _, _, d in elements)


def test_compressed_ply_elements_in_any_order_decode_the_same(tmp_path):
    head, (chunk, vertex) = _cply_parts(CPLY.read_bytes())
    p = tmp_path / "vertex_first.compressed.ply"
    p.write_bytes(_cply(head, [vertex, chunk]))  # a valid PLY: elements are read by name
    a, b = read_gaussians(CPLY), read_gaussians(p)
    assert len(a) == len(b) and np.abs(b.means).max() < 10
    np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_array_equal(a.opacity_logits, b.opacity_logits)


def test_compressed_ply_with_a_long_header_is_still_compressed(tmp_path):
    head, elements = _cply_parts(CPLY.read_bytes())
    p = tmp_path / "comments.compressed.ply"
    p.write_bytes(_cply(head + [f"comment {'x' * 70}"] * 80, elements))  # over 4 KB of comments
    assert detect_format(p) == "compressed-ply"
    assert len(read_gaussians(p)) == len(read_gaussians(CPLY))


@pytest.mark.parametrize("count", ["abc", "1e3", "-5", "18.0"])
def test_compressed_ply_count_that_is_no_whole_number(tmp_path, capsys, count):
    raw = CPLY.read_bytes().replace(b"element chunk 18", f"element chunk {count}".encode(), 1)
    p = tmp_path / "x.compressed.ply"
    p.write_bytes(raw)
    with pytest.raises(GaussDetError, match="not a whole number") as e:
        read_gaussians(p)
    assert str(p) in str(e.value)
    assert main(["info", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "not a whole number" in err


def _spz_with(tmp, n=None, version=None):
    raw = bytearray(gzip.decompress((SPLATS / "garden.v3.spz").read_bytes()))
    if n is not None:
        struct.pack_into("<I", raw, 8, n)
    if version is not None:
        struct.pack_into("<I", raw, 4, version)
    p = tmp / "x.spz"
    p.write_bytes(gzip.compress(bytes(raw)))
    return p


@pytest.mark.parametrize("n, match", [(10, "header's 10 Gaussians"), (1501, "header's 1501 Gaussians"),
                                      (10_000_000, "more than a file of")])
def test_spz_whose_header_disagrees_with_its_payload(tmp_path, n, match):
    p = _spz_with(tmp_path, n=n)
    tracemalloc.start()
    with pytest.raises(GaussDetError, match=match) as e:
        read_gaussians(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert str(p) in str(e.value) and peak < 8 * 2 ** 20  # refused before any large buffer


def test_spz_version_1_is_refused_by_name(tmp_path):
    with pytest.raises(GaussDetError, match="version 1 .float16 positions. is not read"):
        read_gaussians(_spz_with(tmp_path, version=1))


# -- SOG ----------------------------------------------------------------------------------------------
SOG = SPLATS / "donut.sog"


def _sog(tmp, meta_edit=None, entries=None, name="x.sog", raw_meta=None):
    """donut.sog with its meta.json edited (``meta_edit(meta)``) or replaced (``raw_meta``),
    and entries replaced or added (``entries``: name -> bytes)."""
    p = tmp / name
    with zipfile.ZipFile(SOG) as zin, zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as zout:
        files = {n: zin.read(n) for n in zin.namelist()}
        meta = json.loads(files["meta.json"])
        if meta_edit:
            meta_edit(meta)
        files["meta.json"] = raw_meta if raw_meta is not None else json.dumps(meta).encode()
        files.update(entries or {})
        for n, data in files.items():
            zout.writestr(n, data)
    return p


def _webp_header_size(data: bytes, w: int, h: int) -> bytes:
    """A lossless WebP whose VP8L header claims w x h (its pixels unchanged)."""
    i = data.index(b"VP8L") + 8
    assert data[i] == 0x2F
    bits = struct.unpack_from("<I", data, i + 1)[0]
    bits = (bits & ~0x0FFFFFFF) | (w - 1) | ((h - 1) << 14)
    return data[:i + 1] + struct.pack("<I", bits) + data[i + 5:]


def _set(path: str, value):
    def edit(meta):
        *parents, last = path.split(".")
        d = meta
        for k in parents:
            d = d[k]
        d[last] = value
    return edit


SOG_BAD = {
    "mins as strings": (lambda t: _sog(t, _set("means.mins", ["a", "b", "c"])), "'means.mins' must be 3 numbers"),
    "mins too short": (lambda t: _sog(t, _set("means.mins", [0.0, 1.0])), "'means.mins' must be 3 numbers"),
    "string in a codebook": (lambda t: _sog(t, lambda m: m["scales"]["codebook"].__setitem__(3, "x")),
                             "'scales.codebook' must be 256 numbers"),
    "count true": (lambda t: _sog(t, _set("count", True)), "count is True"),
    "version as text": (lambda t: _sog(t, _set("version", "2")), "SOG version '2' is not supported"),
    "bands a list": (lambda t: _sog(t, _set("shN", {"bands": [1], "codebook": [0.0] * 256, "count": 1,
                                                    "files": ["a.webp", "b.webp"]})), "'shN.bands' must be 1, 2 or 3"),
    "files not names": (lambda t: _sog(t, _set("quats.files", [7])), "'quats.files' must be a list of 1 file names"),
    "deeply nested": (lambda t: _sog(t, raw_meta=b"[" * 100000 + b"]" * 100000), "not valid JSON"),
    "garbage texture": (lambda t: _sog(t, entries={"quats.webp": b"\x00garbage" * 100}),
                        "SOG texture 'quats.webp' is unreadable"),
    "a header claiming 16384 x 16384": (
        lambda t: _sog(t, entries={"quats.webp": _webp_header_size(zipfile.ZipFile(SOG).read("quats.webp"),
                                                                   16384, 16384)}), "too large to decode"),
    "a header claiming 10000 x 9000": (
        lambda t: _sog(t, entries={"sh0.webp": _webp_header_size(zipfile.ZipFile(SOG).read("sh0.webp"),
                                                                 10000, 9000)}), "10000x9000 pixels"),
    "an entry that deflates to 256 MB": (lambda t: _sog(t, entries={"scales.webp": bytes(256 << 20)}),
                                         "scales.webp"),
    "meta.json padded to 32 MB": (lambda t: _sog(t, raw_meta=json.dumps(json.loads(
        zipfile.ZipFile(SOG).read("meta.json"))).encode() + b" " * (32 << 20)), "meta.json"),
}


@pytest.mark.parametrize("case", sorted(SOG_BAD))
def test_hostile_sog(tmp_path, capsys, case):
    make, match = SOG_BAD[case]
    p = make(tmp_path)
    tracemalloc.start()
    t = time.perf_counter()
    with pytest.raises(GaussDetError) as e:
        read_gaussians(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    msg = str(e.value)
    assert str(p) in msg and match in msg and "\n" not in msg, msg
    assert peak < 64 * 2 ** 20 and time.perf_counter() - t < 15, (peak, msg)  # refused before the bomb
    assert main(["info", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_encrypted_sog_entry(tmp_path):
    p = _sog(tmp_path)
    raw = bytearray(p.read_bytes())
    # set the 'encrypted' flag of every entry, local and central headers alike
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        i = raw.find(sig)
        while i >= 0:
            struct.pack_into("<H", raw, i + off, struct.unpack_from("<H", raw, i + off)[0] | 1)
            i = raw.find(sig, i + 4)
    p.write_bytes(bytes(raw))
    with pytest.raises(GaussDetError, match="encrypted") as e:
        read_gaussians(p)
    assert str(p) in str(e.value)


# -- .ksplat ------------------------------------------------------------------------------------------
KSPLAT = SPLATS / "garden.l1.ksplat"  # 1 section of 1500 splats in 6 buckets of 256 (5 full, 1 partial)


def _ksplat(tmp, **fields):
    """garden.l1.ksplat with header fields set: main (max_sections) or its one section's."""
    raw = bytearray(KSPLAT.read_bytes())
    at = {"max_sections": (4, "<I"), "count": (4096, "<I"), "bucket_size": (4096 + 8, "<I"),
          "bucket_count": (4096 + 12, "<I"), "storage": (4096 + 20, "<H"), "full": (4096 + 32, "<I")}
    for k, v in fields.items():
        off, fmt = at[k]
        struct.pack_into(fmt, raw, off, v)
    p = tmp / "x.ksplat"
    p.write_bytes(bytes(raw))
    return p


@pytest.mark.parametrize("fields, match", [
    ({"max_sections": 0}, "sections hold no splats"),
    ({"count": 0}, "sections hold no splats"),
    ({"count": 2000}, "2000 splats in room for 1500"),
    ({"bucket_count": 0}, "no bucket"),
    ({"bucket_size": 0}, "full buckets of size 0"),
    ({"storage": 0}, "buckets of 0 bytes"),
    ({"full": 9}, "9 full and 1 partial buckets of 6"),
])
def test_hostile_ksplat(tmp_path, capsys, fields, match):
    p = _ksplat(tmp_path, **fields)
    with pytest.raises(GaussDetError, match=match) as e:
        read_gaussians(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)
    assert main(["info", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
