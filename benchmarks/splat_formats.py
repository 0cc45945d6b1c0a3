"""Load (and write) times and sizes of every splat format (#24): the real donut
(tests/data, 45,624 Gaussians, SH 0) and a seeded synthetic 1M-Gaussian scene with SH
degree 3, each written by GaussDet's writers (``.splat`` and ``.ksplat``, which GaussDet
only reads, by this script's encoders) and read back with ``read_gaussians``.

    python benchmarks/splat_formats.py [--n 1000000] [--repeat 3] > benchmarks/results/splat_formats.json
    python benchmarks/splat_formats.py --part roundtrip > benchmarks/results/splat_roundtrip.json

``--part roundtrip`` (#42): how much a compressed-PLY round trip costs in rendered PSNR, for
GaussDet's writer as it writes (Morton order), the same writer on the input order, and
splat-transform's own writer (run here when $GAUSSDET_SPLAT_TRANSFORM or splat-transform
on PATH is there, else absent), each rendered at 8 orbit views against the source's renders.

``load_s``: best of ``--repeat`` reads in this process after a first one (``first_load_s``:
the first read in the process, which includes loading gsply's compiled kernels).
splat-transform is not timed beside it: with a ``null`` output it decodes lazily, so its
time would not be a load.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gaussdet.io.gaussians import SH_C0, GaussianModel, read_ply  # noqa: E402
from gaussdet.io.splats import read_gaussians, write_gaussians  # noqa: E402
from gaussdet.io.splats.splat import RECORD  # noqa: E402


def synthetic(n: int, seed: int = 0) -> GaussianModel:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-4, 4, (64, 3))
    means = centres[rng.integers(0, 64, n)] + rng.normal(0, 0.4, (n, 3))
    sh = np.concatenate([rng.normal(0, 0.8, (n, 1, 3)), rng.normal(0, 0.08, (n, 15, 3))], 1)
    return GaussianModel(means.astype(np.float32), rng.normal(-4, 0.6, (n, 3)).astype(np.float32),
                         rng.normal(size=(n, 4)).astype(np.float32), rng.normal(0, 2, n).astype(np.float32),
                         sh.astype(np.float32))


def write_splat(path: Path, g: GaussianModel) -> None:
    rec = np.zeros(len(g), RECORD)
    rec["pos"], rec["scale"] = g.means, g.scales
    rgba = np.concatenate([0.5 + SH_C0 * g.sh[:, 0], g.opacities[:, None]], 1)
    rec["rgba"] = np.clip(np.round(rgba * 255), 0, 255)
    rec["rot"] = np.clip(np.round((g.quats * 0.5 + 0.5) * 255), 0, 255)
    path.write_bytes(rec.tobytes())


def write_ksplat(path: Path, g: GaussianModel, bucket: int = 256, block: float = 5.0) -> None:
    """Level 1, SH degree 0, one section (vectorised form of the fixture script's encoder)."""
    n, qr = len(g), 32767
    full, rem = divmod(n, bucket)
    nb = full + (1 if rem else 0)
    b = np.arange(n) // bucket
    lo = np.full((nb, 3), np.inf)
    hi = np.full((nb, 3), -np.inf)
    np.minimum.at(lo, b, g.means)
    np.maximum.at(hi, b, g.means)
    centres = ((lo + hi) / 2).astype(np.float32)
    step = block / 2 / qr
    rec = np.zeros((n, 24), np.uint8)
    rec[:, 0:6] = np.clip(np.round((g.means - centres[b]) / step) + qr, 0, 65535).astype("<u2").view(np.uint8)
    rec[:, 6:12] = g.scales.astype("<f2").view(np.uint8)
    rec[:, 12:20] = g.quats.astype("<f2").view(np.uint8)
    rgba = np.concatenate([0.5 + SH_C0 * g.sh[:, 0], g.opacities[:, None]], 1)
    rec[:, 20:24] = np.clip(np.round(rgba * 255), 0, 255)
    head = bytearray(4096)
    struct.pack_into("<BB", head, 0, 0, 1)
    struct.pack_into("<IIII", head, 4, 1, 1, n, n)
    struct.pack_into("<H", head, 20, 1)
    sec = bytearray(1024)
    struct.pack_into("<IIII", sec, 0, n, n, bucket, nb)
    struct.pack_into("<f", sec, 16, block)
    struct.pack_into("<H", sec, 20, 12)
    struct.pack_into("<I", sec, 24, qr)
    struct.pack_into("<II", sec, 32, full, 1 if rem else 0)
    tail = np.array([rem] if rem else [], "<u4").tobytes()
    path.write_bytes(bytes(head) + bytes(sec) + tail + centres.tobytes() + rec.tobytes())


FILES = {"ply": ".ply", "compressed-ply": ".compressed.ply", "sog": ".sog", "spz": ".spz", "splat": ".splat",
         "ksplat": ".ksplat"}


def bench(name: str, g: GaussianModel, folder: Path, repeat: int) -> dict:
    out = {"gaussians": len(g), "sh_degree": g.sh_degree, "formats": {}}
    for fmt, ext in FILES.items():
        p = folder / f"{name}{ext}"
        t = time.perf_counter()
        if fmt == "splat":
            write_splat(p, g)
        elif fmt == "ksplat":
            write_ksplat(p, g)
        else:
            write_gaussians(p, g, fmt)
        w = time.perf_counter() - t
        t = time.perf_counter()
        h = read_gaussians(p)
        first = time.perf_counter() - t
        loads = []
        for _ in range(repeat):
            t = time.perf_counter()
            read_gaussians(p)
            loads.append(time.perf_counter() - t)
        row = {"bytes": p.stat().st_size, "write_s": round(w, 3), "first_load_s": round(first, 3),
               "load_s": round(min(loads), 3), "sh_degree_read": h.sh_degree,
               "written_by": "gaussdet" if fmt not in ("splat", "ksplat") else "this script"}
        out["formats"][fmt] = row
        p.unlink()
    return out


def _orbit(g: GaussianModel, n: int = 8, W: int = 320, H: int = 240):
    from gaussdet.io.cameras import Camera, intrinsics, look_at

    c = np.median(g.means, 0)
    r = np.quantile(np.linalg.norm(g.means - c, axis=1), 0.9)
    return [Camera(f"v{i}", look_at(c + 2.2 * r * np.array([np.cos(a), np.sin(a), 0.5]), c),
                   intrinsics(W / 1.2, W / 1.2, W / 2, H / 2), W, H)
            for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]


def roundtrip(name: str, path: Path, folder: Path) -> dict:
    """Mean rendered PSNR (dB) of each compressed-PLY writer's round trip of ``path``."""
    import shutil
    import subprocess

    from gaussdet.io.splats import compressed_ply
    from gaussdet.render.view import render_view

    g = read_gaussians(path)
    cams = _orbit(g)
    ref = [render_view(g, c).colors.numpy() for c in cams]

    def psnr(m: GaussianModel) -> float:
        vals = [10 * np.log10(1 / max(float(np.mean((np.clip(render_view(m, c).colors.numpy(), 0, 1)
                                                      - np.clip(r, 0, 1)) ** 2)), 1e-12)) for c, r in zip(cams, ref)]
        return round(float(np.mean(vals)), 2)

    out = {"gaussians": len(g), "views": len(cams), "psnr_db": {}}
    ours = folder / f"{name}.compressed.ply"
    write_gaussians(ours, g, "compressed-ply")
    out["psnr_db"]["gaussdet (Morton order)"] = psnr(read_gaussians(ours))
    morton, compressed_ply.morton_order = compressed_ply.morton_order, lambda m: np.arange(len(m))
    try:
        write_gaussians(ours, g, "compressed-ply")
    finally:
        compressed_ply.morton_order = morton
    out["psnr_db"]["gaussdet, input order"] = psnr(read_gaussians(ours))
    tool = os.environ.get("GAUSSDET_SPLAT_TRANSFORM") or shutil.which("splat-transform")
    if tool and shutil.which("node"):
        theirs = folder / f"{name}.st.compressed.ply"
        src = folder / f"{name}.ply"
        write_gaussians(src, g, "ply")
        subprocess.run([tool, "-w", str(src), str(theirs)], check=True, capture_output=True, timeout=300)
        out["psnr_db"]["splat-transform 3.7.0"] = psnr(read_gaussians(theirs))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--part", default="load", choices=["load", "roundtrip"])
    args = ap.parse_args()
    res = {"benchmark": "splat_formats", "machine_cores": os.cpu_count(), "python": sys.version.split()[0]}
    if args.part == "roundtrip":
        res["part"] = "roundtrip"
        with tempfile.TemporaryDirectory() as d:
            for name, p in (("donut", ROOT / "tests" / "data" / "donut_3dgs" / "fused.ply"),
                            ("garden_sub", ROOT / "tests" / "data" / "splats" / "garden_sub.ply")):
                if p.is_file():
                    res[name] = roundtrip(name, p, Path(d))
        json.dump(res, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return
    with tempfile.TemporaryDirectory() as d:
        res["donut"] = bench("donut", read_ply(ROOT / "tests" / "data" / "donut_3dgs" / "fused.ply"), Path(d),
                             args.repeat)
        res[f"synthetic_{args.n}"] = bench("synth", synthetic(args.n), Path(d), args.repeat)
    json.dump(res, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
