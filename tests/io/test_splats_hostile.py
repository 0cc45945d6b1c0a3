"""Splat files as a hostile user makes them (#42): each one a one-line error naming the
file, exit 2, no traceback, or, where the file is valid but unusual, the right decode."""

import gzip
import struct
import tracemalloc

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
