"""A sweep of hostile splat files (#42), made afresh from the fixtures on every run and the
same on every run (seeded): truncations, bytes overwritten in the header and anywhere, every
header field of SPZ and .ksplat set to edge values, every value of a SOG's meta.json
replaced by each JSON type, and garbage or truncated SOG textures.

Each file must either decode to finite Gaussians or be refused with one GaussDetError naming
it; never any other exception or warning, never above 15 s, and never above twice the traced
memory (plus 1 MB) of the fixture's own decode: no mutant's header justifies more, since one
that claims more than its payload holds is refused before allocating.
"""

import gzip
import io
import json
import struct
import time
import tracemalloc
import zipfile

import numpy as np
import pytest

from gaussdet.errors import GaussDetError
from gaussdet.io.splats import read_gaussians
from tests.io.test_splats import SPLATS

FIXTURES = ["donut.compressed.ply", "garden.compressed.ply", "donut.sog", "donut.spz", "donut.v3.spz", "donut.splat",
            "garden.l1.ksplat", "garden.l2.ksplat", "donut_sub.ply"]
EDGE_U32 = (0, 1, 2, 255, 0x7FFFFFFF, 0xFFFFFFFF)
JSON_VALUES = (0, -1, 2**40, 1e308, 0.5, "x", None, True, [], {}, [0] * 3, {"x": 1})
MAX_SECONDS = 15.0
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")  # a warning before the one line is noise


def _truncated(raw: bytes):
    for n in sorted({0, 1, 4, 16, 64, 200, 1000, len(raw) // 3, len(raw) // 2, len(raw) - 1}):
        if n < len(raw):
            yield f"truncated to {n}", raw[:n]


def _overwritten(raw: bytes, seed: int, count: int = 24):
    rng = np.random.default_rng(seed)
    for i in range(count):
        b = bytearray(raw)
        span = 512 if i < 2 * count // 3 else len(raw)  # mostly the header: that is where counts live
        for at in rng.integers(0, min(span, len(raw)), rng.integers(1, 5)):
            b[at] = int(rng.integers(0, 256))
        yield f"bytes overwritten #{i}", bytes(b)


def _u32_fields(raw: bytes, offsets):
    for at in offsets:
        old = struct.unpack_from("<I", raw, at)[0]
        for v in sorted(set(EDGE_U32) | {(old * 2) & 0xFFFFFFFF, (old + 1) & 0xFFFFFFFF}):
            if v != old:
                b = bytearray(raw)
                struct.pack_into("<I", b, at, v)
                yield f"u32 at {at} = {v}", bytes(b)


def _spz(raw: bytes):
    """Header fields of the payload: magic, version, count (u32), then degree, fractional
    bits, flags, reserved (u8); each written both plain and gzip-compressed."""
    body = gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw

    def both(what, b):
        yield what, b
        yield f"{what} (gzip)", gzip.compress(b, mtime=0)

    for name, b in _u32_fields(body, (0, 4, 8)):
        yield from both(f"payload {name}", b)
    for at, what in ((12, "degree"), (13, "fractional bits"), (14, "flags"), (15, "reserved")):
        for v in (0, 1, 3, 4, 7, 24, 255):
            b = bytearray(body)
            b[at] = v
            yield from both(f"payload {what} = {v}", bytes(b))
    yield from both("payload cut short", body[: len(body) // 2])
    yield from both("payload with a tail", body + body[16:1000])


def _ksplat(raw: bytes):
    """Main header words (4..44) and the first section header's (4096..4140)."""
    yield from _u32_fields(raw, [*range(0, 44, 4), *range(4096, 4140, 4)])


def _ply_header(raw: bytes):
    """Each element count set to edge values, the format line and each property's type
    changed, and a property dropped (PLY and compressed PLY)."""
    end = raw.index(b"end_header\n")
    lines, body = raw[:end].decode().split("\n"), raw[end:]
    for i, ln in enumerate(lines):
        w = ln.split()
        if w[:1] == ["element"]:
            n = int(w[2])
            edits = [f"element {w[1]} {v}" for v in (0, 1, n - 1, n + 1, 2**31, 2**32, -1, 10**12)]
        elif w[:1] == ["format"]:
            edits = ["format ascii 1.0", "format binary_big_endian 1.0", "format binary_little_endian 9.0"]
        elif w[:1] == ["property"] and i % 3 == 0:  # a third of them: the sweep stays short
            edits = [ln.replace(w[1], t, 1) for t in ("double", "uchar", "list uchar int")] + [None]
        else:
            continue
        for e in edits:
            new = lines[:i] + ([] if e is None else [e]) + lines[i + 1:]
            yield f"header line {i} -> {e}", "\n".join(new).encode() + body


def _leaves(x, path=()):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(x, list) and x and not all(isinstance(v, (int, float)) for v in x):
        for i, v in enumerate(x):
            yield from _leaves(v, path + (i,))
    yield path


def _set(x, path, value):
    if not path:
        return value
    y = json.loads(json.dumps(x))
    at = y
    for k in path[:-1]:
        at = at[k]
    at[path[-1]] = value
    return y


def _sog(raw: bytes):
    """Each value of meta.json (leaves, lists and objects) as each JSON type; each texture
    garbage, truncated, or swapped for another."""
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        files = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(files["meta.json"])

    def zipped(changes):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for n, data in {**files, **changes}.items():
                z.writestr(n, data)
        return buf.getvalue()

    paths = list(dict.fromkeys(_leaves(meta)))
    for path in paths:
        for v in JSON_VALUES:
            yield f"meta {'/'.join(map(str, path)) or '(root)'} = {json.dumps(v)[:20]}", \
                zipped({"meta.json": json.dumps(_set(meta, path, v)).encode()})
    webps = sorted(n for n in files if n.endswith(".webp"))
    for n in webps:
        yield f"{n} garbage", zipped({n: b"RIFF\x00\x00\x00\x00WEBPVP8 " + bytes(64)})
        yield f"{n} truncated", zipped({n: files[n][: len(files[n]) // 2]})
        yield f"{n} swapped", zipped({n: files[webps[(webps.index(n) + 1) % len(webps)]]})
    yield "no meta.json", zipped({"meta.json": b""})


def _mutants(name: str):
    raw = (SPLATS / name).read_bytes()
    yield from _truncated(raw)
    yield from _overwritten(raw, seed=len(name))
    if name.endswith(".ply"):
        yield from _ply_header(raw)
    elif name.endswith(".spz"):
        yield from _spz(raw)
    elif name.endswith(".ksplat"):
        yield from _ksplat(raw)
    elif name.endswith(".sog"):
        yield from _sog(raw)


@pytest.mark.parametrize("name", FIXTURES)
def test_hostile_sweep(tmp_path, name):
    suffix = "." + name.split(".", 1)[1].split(".", 1)[-1] if name.count(".") > 1 else "." + name.split(".")[-1]
    tracemalloc.start()
    read_gaussians(SPLATS / name)
    max_traced = 2 * tracemalloc.get_traced_memory()[1] + (1 << 20)
    tracemalloc.stop()
    bad, counts = [], {"decoded": 0, "refused": 0}
    for i, (what, data) in enumerate(_mutants(name)):
        path = tmp_path / f"m{i}{'.compressed.ply' if 'compressed' in name else suffix}"
        path.write_bytes(data)
        tracemalloc.start()
        t = time.perf_counter()
        try:
            g = read_gaussians(path)
            ok = all(np.isfinite(a).all() for a in (g.means, g.scales, g.quats, g.opacities, g.sh))
            counts["decoded"] += 1
            if not ok:
                bad.append(f"{what}: non-finite values decoded")
        except GaussDetError as e:
            counts["refused"] += 1
            if str(path) not in str(e) or "\n" in str(e):
                bad.append(f"{what}: refusal does not name the file in one line: {e}")
        except Exception as e:  # noqa: BLE001 - the sweep reports any other exception
            bad.append(f"{what}: {type(e).__name__}: {e}"[:300])
        finally:
            seconds = time.perf_counter() - t
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        if seconds > MAX_SECONDS or peak > max_traced:
            bad.append(f"{what}: {seconds:.1f} s, {peak / 2**20:.0f} MB traced")
        path.unlink()
    assert counts["refused"] > 0, counts  # the sweep reaches the checks
    assert not bad, f"{len(bad)} of {sum(counts.values()) + len(bad)} mishandled:\n" + "\n".join(bad[:40])
