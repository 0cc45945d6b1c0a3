"""What the numba kernels cost to compile, and what a user waits for on first use.

Each measurement runs in a fresh process with an empty numba cache
(``NUMBA_CACHE_DIR`` = a new temporary folder, which numba's cache locator puts before
the package's own ``__pycache__``), so nothing compiled earlier is reused:

* ``kernels``: compile seconds of every kernel, from numba's own compile events
  (``numba:compile``; an inlined helper's time is inside its caller's), while one
  garden view is rendered, its isolated-groups pass and its pixel weights computed, and
  four SAM masks scored at full resolution (the mask kernels), and the SAM decoder's two
  kernels run once;
* ``fresh``: the first and second garden render (648x420, 111,785 Gaussians) of a
  process with an empty cache, and of a second process on the cache the first wrote
  (``warm``): the first render of a fresh install against its second is the target
  (at most 15 s more);
* ``notice``: whether the one-line compile notice was printed, fresh and warm.

    python benchmarks/compile.py [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
sys.path.insert(0, {root!r})
from numba.core import event
rec = event.RecordingListener()
event.register("numba:compile", rec)
import numpy as np
from gaussdet.io.gsplat_npz import load_gsplat_test_npz
from gaussdet.render import isolated_group_weights, pixel_weights, rasterize
from gaussdet.render._project import sh_to_color
from gaussdet.render.view import camera_tensors, scene_tensors
import torch
t_import = time.perf_counter() - t0
g, cams = load_gsplat_test_npz({npz!r}, seed=0)
st = scene_tensors(g)
cam = cams[0]
vm, K = camera_tensors(cam)
colors = sh_to_color(st.sh, st.means, vm)
out = {{"import_s": t_import}}
renders = []
for i in range(2):
    t = time.perf_counter()
    rasterize(st.means, st.quats, st.scales, st.opacities, colors, vm, K, cam.width, cam.height)
    renders.append(time.perf_counter() - t)
out["render_s"] = renders
if {full}:
    groups = torch.as_tensor((np.arange(len(g)) % 200).astype(np.int64))
    t = time.perf_counter()
    isolated_group_weights(st.means, st.quats, st.scales, st.opacities, groups, vm, K, cam.width, cam.height,
                           min_weight=0.2)
    out["isolated_first_s"] = time.perf_counter() - t
    small = cam.scaled(0.2)
    vs, Ks = camera_tensors(small)
    t = time.perf_counter()
    pixel_weights(st.means, st.quats, st.scales, st.opacities, vs, Ks, small.width, small.height, min_weight=1e-3)
    out["pixel_weights_first_s"] = time.perf_counter() - t
    from gaussdet.masks import _upscale_kernels as uk
    low = np.random.default_rng(0).normal(size=(4, 256, 256)).astype(np.float32)
    taps = uk.composite_taps(256, 1024, 1024, 300)
    t = time.perf_counter()
    uk.mask_stats(low, taps, taps, 0.0)
    uk.mask_bitmaps(low, taps, taps, 0.0)
    out["mask_kernels_first_s"] = time.perf_counter() - t
    from gaussdet.masks import _decoder_kernels as dk
    x, pos = (np.random.default_rng(1).normal(size=(64, 256)).astype(np.float32) for _ in range(2))
    keyed, mean, rstd = np.empty_like(x), np.empty(64, np.float32), np.empty(64, np.float32)
    up = np.zeros((1, 4 * 4 * 16, 3), np.float32)
    t = time.perf_counter()
    dk.norm_keyed(x, np.ones(256, np.float32), np.zeros(256, np.float32), 1e-6, pos, keyed, mean, rstd)
    dk.token_major_to_image(up, 4, 4, np.zeros((1, 3, 16, 16), np.float32))
    out["decoder_kernels_first_s"] = time.perf_counter() - t
starts = {{}}
comp = {{}}
for ts, ev in rec.buffer:
    name = ev.data["dispatcher"].py_func.__qualname__
    key = (name, str(ev.data["args"]))
    if ev.is_start:
        starts[key] = ts
    elif key in starts:
        comp.setdefault(name, []).append(ts - starts.pop(key))
out["compile_s"] = {{k: round(sum(v), 3) for k, v in comp.items()}}
out["signatures"] = {{k: len(v) for k, v in comp.items()}}
print("RESULT " + json.dumps(out))
"""


def child(cache: str, threads: int, full: bool, root: Path = ROOT) -> tuple[dict, str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, NUMBA_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads))
    code = CHILD.format(root=str(root), npz=str(ROOT / "tests" / "data" / "gsplat_garden" / "test_garden.npz"),
                        full=full)
    # The notice goes to the 'gaussdet' logger: with no handler configured Python's last-resort
    # handler prints it on stderr, which is what a library user sees.
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[7:]), p.stderr


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    res = {}
    with tempfile.TemporaryDirectory() as cache:
        fresh, err_fresh = child(cache, args.threads, full=False)
        warm, err_warm = child(cache, args.threads, full=False)
    with tempfile.TemporaryDirectory() as cache:
        kernels, _ = child(cache, args.threads, full=True)
    res["fresh"] = {"first_render_s": round(fresh["render_s"][0], 3), "second_render_s": round(fresh["render_s"][1], 3),
                    "first_minus_second_s": round(fresh["render_s"][0] - fresh["render_s"][1], 3),
                    "import_s": round(fresh["import_s"], 3)}
    res["warm"] = {"first_render_s": round(warm["render_s"][0], 3), "second_render_s": round(warm["render_s"][1], 3),
                   "first_minus_second_s": round(warm["render_s"][0] - warm["render_s"][1], 3)}
    res["target_first_minus_second_s"] = 15.0
    res["met"] = res["fresh"]["first_minus_second_s"] <= 15.0
    res["kernels"] = {"compile_s": kernels["compile_s"], "signatures": kernels["signatures"],
                      "total_compile_s": round(sum(kernels["compile_s"].values()), 3),
                      "isolated_first_s": round(kernels["isolated_first_s"], 3),
                      "pixel_weights_first_s": round(kernels["pixel_weights_first_s"], 3),
                      "mask_kernels_first_s": round(kernels["mask_kernels_first_s"], 3),
                      "decoder_kernels_first_s": round(kernels["decoder_kernels_first_s"], 3)}
    res["notice"] = {"fresh": [ln for ln in err_fresh.splitlines() if "compiling" in ln],
                     "warm": [ln for ln in err_warm.splitlines() if "compiling" in ln]}
    sys.path.insert(0, str(ROOT))
    from benchmarks._common import machine

    res["machine"] = machine()
    json.dump(res, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
