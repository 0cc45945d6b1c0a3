"""Regenerate the splat-format fixtures with the ecosystem's own converter.

    python tests/data/splats/make_fixtures.py [--splat-transform PATH]

Sources (committed, made here from the repo's own real data):

* ``donut_sub.ply``: every 10th Gaussian of ``donut_3dgs/fused.ply`` (MIT, SH 0).
* ``garden_sub.ply``: 1,500 Gaussians of gsplat's garden test points (Apache-2.0) as
  :func:`gaussdet.io.gsplat_npz.load_gsplat_test_npz` builds them (seed 0), with seeded
  degree-3 SH coefficients (N(0, 0.15)) added so every format's SH path is exercised.

Each source is encoded by ``@playcanvas/splat-transform`` into ``.compressed.ply``,
``.spz`` (v4 and v3), ``.sog`` (bundled) and ``meta.json`` + WebP (unbundled); the donut
also into antimatter15 ``.splat``. ``.ksplat`` (which the tool reads but does not write)
is written by this script's own encoder (levels 1 and 2, mkkellogg's layout). Every
encoded file is then decoded *by splat-transform* back to a float PLY, kept as ``*.st.npz`` (its
properties, float32, compressed): that is the reference GaussDet's readers are tested against. ``fixtures.json`` records the
tool's version and each file's size.
"""

from __future__ import annotations

import argparse
import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
from plyfile import PlyData

HERE = Path(__file__).resolve().parent
DATA = HERE.parent
sys.path.insert(0, str(DATA.parents[1]))

from gaussdet.io.gaussians import SH_C0, GaussianModel, read_ply, write_ply  # noqa: E402
from gaussdet.io.gsplat_npz import load_gsplat_test_npz  # noqa: E402


def sources() -> dict[str, Path]:
    donut = read_ply(DATA / "donut_3dgs" / "fused.ply")
    donut = donut.subset(np.arange(0, len(donut), 10))
    donut.normals = None
    write_ply(HERE / "donut_sub.ply", donut, with_normals=False)

    g, _ = load_gsplat_test_npz(DATA / "gsplat_garden" / "test_garden.npz", seed=0)
    rng = np.random.default_rng(0)
    g = g.subset(np.sort(rng.choice(len(g), 1500, replace=False)))
    sh = np.zeros((len(g), 16, 3), np.float32)
    sh[:, 0] = g.sh[:, 0]
    sh[:, 1:] = rng.normal(0.0, 0.15, (len(g), 15, 3))
    g = GaussianModel(g.means, g.log_scales, g.quats, g.opacity_logits, sh)
    write_ply(HERE / "garden_sub.ply", g, with_normals=False)
    return {"donut": HERE / "donut_sub.ply", "garden": HERE / "garden_sub.ply"}


def st(tool: list[str], *args: str) -> str:
    out = subprocess.run([*tool, "-q", "-w", *args], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"splat-transform {' '.join(args)} failed:\n{out.stderr}")
    return out.stdout


# -- .ksplat encoder (mkkellogg/GaussianSplats3D SplatBuffer layout) ------------------------
def write_ksplat(path: Path, g: GaussianModel, level: int, sh_degree: int, bucket: int = 256,
                 block: float = 5.0) -> None:
    """One section; level 1/2: positions as u16 around per-bucket centres, f16 scale and
    rotation, RGBA bytes; SH f16 (level 1) or u8 over [-1.5, 1.5] (level 2)."""
    n, rng_q = len(g), 32767
    k = [0, 9, 24][sh_degree]
    per = 6 + 6 + 8 + 4 + k * (2 if level == 1 else 1)
    full, rem = divmod(n, bucket)
    partial = 1 if rem else 0
    nb = full + partial
    centres = np.zeros((nb, 3), np.float32)
    for b in range(nb):
        pts = g.means[b * bucket:(b + 1) * bucket]
        centres[b] = (pts.min(0) + pts.max(0)) / 2
    step = block / 2.0 / rng_q
    rec = bytearray()
    rgb = np.clip((0.5 + SH_C0 * g.sh[:, 0]) * 255, 0, 255).round().astype(np.uint8)
    alpha = np.clip(g.opacities * 255, 0, 255).round().astype(np.uint8)
    q = g.quats
    for i in range(n):
        c = centres[i // bucket]
        u = np.clip(np.round((g.means[i] - c) / step) + rng_q, 0, 65535).astype(np.uint16)
        rec += u.tobytes() + g.scales[i].astype(np.float16).tobytes() + q[i].astype(np.float16).tobytes()
        rec += bytes([*rgb[i], alpha[i]])
        if k:
            # band 1: R x3, G x3, B x3; band 2: R x5, G x5, B x5
            vals = np.concatenate([g.sh[i, 1:4].T.ravel(), g.sh[i, 4:9].T.ravel()][:sh_degree])
            if level == 1:
                rec += vals.astype(np.float16).tobytes()
            else:
                rec += np.clip(np.round((vals + 1.5) / 3.0 * 255), 0, 255).astype(np.uint8).tobytes()
    assert len(rec) == per * n
    head = bytearray(4096)
    struct.pack_into("<BB", head, 0, 0, 1)
    struct.pack_into("<IIII", head, 4, 1, 1, n, n)
    struct.pack_into("<H", head, 20, level)
    struct.pack_into("<fff", head, 24, *g.means.mean(0))
    struct.pack_into("<ff", head, 36, -1.5, 1.5)
    sec = bytearray(1024)
    struct.pack_into("<IIII", sec, 0, n, n, bucket, nb)
    struct.pack_into("<f", sec, 16, block)
    struct.pack_into("<H", sec, 20, 12)
    struct.pack_into("<I", sec, 24, rng_q)
    struct.pack_into("<II", sec, 32, full, partial)
    struct.pack_into("<H", sec, 40, sh_degree)
    data = np.array([rem] * partial, "<u4").tobytes() + centres.astype("<f4").tobytes() + bytes(rec)
    path.write_bytes(bytes(head) + bytes(sec) + data)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--splat-transform", default=shutil.which("splat-transform") or "splat-transform")
    tool = [ap.parse_args().splat_transform]
    ver = subprocess.run([*tool, "--version"], capture_output=True, text=True)
    version = (ver.stdout + ver.stderr).strip().splitlines()[0]
    src = sources()
    made: dict[str, dict] = {}
    for name, ply in src.items():
        outs = [f"{name}.compressed.ply", f"{name}.spz", f"{name}.v3.spz", f"{name}.sog", f"{name}_sog/meta.json"]
        if name == "donut":
            outs.append(f"{name}.splat")
        for out in outs:
            dest = HERE / out
            dest.parent.mkdir(exist_ok=True)
            extra = ["--spz-version", "3"] if out.endswith(".v3.spz") else []
            extra += ["-g", "cpu"] if ("sog" in out) else []
            st(tool, *extra, str(ply), str(dest))
            made[out] = {"source": ply.name}
    g = read_ply(src["garden"])
    write_ksplat(HERE / "garden.l1.ksplat", g, level=1, sh_degree=2)
    write_ksplat(HERE / "garden.l2.ksplat", g, level=2, sh_degree=1)
    made["garden.l1.ksplat"] = {"source": "garden_sub.ply", "writer": "make_fixtures.write_ksplat"}
    made["garden.l2.ksplat"] = {"source": "garden_sub.ply", "writer": "make_fixtures.write_ksplat"}
    tmp = HERE / "_decoded.ply"
    for out in made:
        # splat-transform's own decode, repacked losslessly (same names, float32) and
        # compressed: the quantised values deflate well and keep the repo small.
        st(tool, str(HERE / out), str(tmp))
        v = PlyData.read(str(tmp))["vertex"].data
        ref = HERE / (out.replace("/", "__") + ".st.npz")
        np.savez_compressed(ref, **{k: np.asarray(v[k]) for k in v.dtype.names})
        made[out]["reference"] = ref.name
        made[out]["bytes"] = (HERE / out).stat().st_size
    tmp.unlink()
    (HERE / "fixtures.json").write_text(json.dumps({"splat_transform": version, "files": made}, indent=1) + "\n")
    print(json.dumps({"splat_transform": version, "files": len(made)}))


if __name__ == "__main__":
    main()
