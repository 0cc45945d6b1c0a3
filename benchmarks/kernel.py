"""The compiled CPU kernel (numba) against today's torch compositor, in the same run.

Two scenes:

* ``garden``: gsplat's garden fixture, 111,785 Gaussians, its 3 views at 648x420;
* ``lerf``: the same points densified to 1,006,065 Gaussians in the same extent (9 jittered
  copies at half scale), one garden camera scaled to 986x728 (a LeRF view).

Per backend: seconds per view (best of ``--repeat``, after one warm-up call; the two
backends run back to back in each repeat and the speed-up is the median of those paired
ratios, so a slow spell of a shared machine counts against both) of a plain RGB render, RGB + 16
feature channels (garden) and the isolated-groups significance pass VASD uses
(``min_weight`` 0.2) with ~200 spatial groups (k-means of the centres); peak process
memory of one view of each, measured in a fresh process per backend. Both backends are
checked against each other (max abs difference), so a speed-up is never bought with a
different image. Prints one JSON object.

    python benchmarks/kernel.py [--repeat 5] [--threads 2] [--parts garden,lerf]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time
import threading
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
import torch
from sklearn.cluster import KMeans

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import FIXTURES, emit, machine  # noqa: E402
from gaussdet.io.gsplat_npz import load_gsplat_test_npz  # noqa: E402
from gaussdet.render import isolated_group_weights, rasterize  # noqa: E402
from gaussdet.render._project import sh_to_color  # noqa: E402
from gaussdet.render.view import SceneTensors, camera_tensors, scene_tensors  # noqa: E402

BACKENDS = ("torch", "numba")
N_GROUPS = 203


def scene(part: str):
    g, cams = load_gsplat_test_npz(FIXTURES / "gsplat_garden" / "test_garden.npz", seed=0)
    st = scene_tensors(g)
    if part == "lerf":
        rng = np.random.default_rng(0)
        k = 9
        means = st.means.repeat(k, 1) + torch.as_tensor(rng.normal(0, 0.004, (len(st) * k, 3)), dtype=torch.float32)
        st = SceneTensors(means, st.quats.repeat(k, 1), st.scales.repeat(k, 1) * 0.5, st.opacities.repeat(k),
                          st.sh.repeat(k, 1, 1))
        c0 = cams[0]
        K = c0.K.copy()
        K[0] *= 986 / c0.width  # the garden camera stretched to a LeRF view (986x728)
        K[1] *= 728 / c0.height
        cams = [replace(c0, K=K, width=986, height=728)]
    sample = np.random.default_rng(0).choice(len(st), min(len(st), 20000), replace=False)
    km = KMeans(N_GROUPS, n_init=1, random_state=0).fit(st.means.numpy()[sample])
    groups = torch.as_tensor(km.predict(st.means.numpy()))
    return st, cams, groups


def views(st, cams, groups, part, repeat, backends=BACKENDS):
    """Both backends timed back to back, ``repeat`` times per view and measure (after one
    warm-up call each), so a slow spell of this shared machine hits both alike.
    Returns (best seconds per backend and measure, averaged over the views), (each
    repeat's torch / numba ratio, per measure), and the images of the last repeat."""
    feats16 = torch.randn(len(st), 16, generator=torch.Generator().manual_seed(0))
    measures = ["rgb", "iso"] + (["rgb_feat16"] if part == "garden" else [])
    best = {be: {m: [] for m in measures} for be in backends}
    ratios = {m: [] for m in measures}
    images = {be: {"rgb": [], "iso": []} for be in backends}
    for cam in cams:
        vm, K = camera_tensors(cam)
        W, H = cam.width, cam.height
        c = sh_to_color(st.sh, st.means, torch.linalg.inv(vm)[:3, 3])
        cf = torch.cat([c, feats16], 1)
        calls = {
            "rgb": lambda be: rasterize(st.means, st.quats, st.scales, st.opacities, c, vm, K, W, H, backend=be),
            "rgb_feat16": lambda be: rasterize(st.means, st.quats, st.scales, st.opacities, cf, vm, K, W, H,
                                               backend=be),
            "iso": lambda be: isolated_group_weights(st.means, st.quats, st.scales, st.opacities, groups, vm, K, W, H,
                                                     min_weight=0.2, backend=be),
        }
        for m in measures:
            out = {be: calls[m](be) for be in backends}  # warm: numba compiles (or loads its cache)
            times = {be: [] for be in backends}
            for _ in range(repeat):
                for be in backends:
                    t = time.perf_counter()
                    out[be] = calls[m](be)
                    times[be].append(time.perf_counter() - t)
                if len(backends) == 2:
                    ratios[m].append(times["torch"][-1] / times["numba"][-1])
            for be in backends:
                best[be][m].append(min(times[be]))
                if m in images[be]:
                    images[be][m].append(out[be].colors if m == "rgb" else out[be].max_weight)
    return ({be: {m: float(np.mean(v)) for m, v in d.items()} for be, d in best.items()}, ratios,
            images)


def float64_check(st, cam, groups) -> dict:
    """Both backends on the float64 scene (view 0): the kernel is exact. The float32 runs
    timed above differ more: torch computes the depths in float32, where Gaussians at
    nearly the same depth tie (then by index), while the kernel orders float64 depths."""
    vm, K = (x.double() for x in camera_tensors(cam))
    t = [x.double() for x in (st.means, st.quats, st.scales, st.opacities)]
    c = sh_to_color(st.sh.double(), t[0], torch.linalg.inv(vm)[:3, 3])
    r = {be: rasterize(*t, c, vm, K, cam.width, cam.height, backend=be) for be in BACKENDS}
    i = {be: isolated_group_weights(*t, groups, vm, K, cam.width, cam.height, min_weight=0.2, backend=be)
         for be in BACKENDS}
    above = (i["torch"].max_weight > 0.2) | (i["numba"].max_weight > 0.2)
    return {"rgb": float((r["torch"].colors - r["numba"].colors).abs().max()),
            "max_weight": float((r["torch"].max_weight - r["numba"].max_weight).abs().max()),
            "isolated_weights_above_0.2": float((i["torch"].max_weight - i["numba"].max_weight).abs()[above].max()),
            "same_gaussians_above_0.2": bool(((i["torch"].max_weight > 0.2) == (i["numba"].max_weight > 0.2)).all())}


def best_of(fn, repeat):
    fn()  # warm: numba compiles (or loads its cache) on the first call
    best, out = 1e9, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def memory_probe(part: str, backend: str) -> None:
    """In a fresh process: resident memory with the scene loaded, and its peak (sampled
    every 2 ms) while one RGB and one isolated view are rendered."""
    st, cams, groups = scene(part)
    base = _rss_mb()
    peak = [base]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_mb())
            time.sleep(0.002)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    views(st, cams[:1], groups, "lerf", 1, backends=(backend,))
    stop.set()
    th.join()
    print(f"{peak[0]} {base}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--parts", default="garden,lerf")
    ap.add_argument("--memory-probe", nargs=2, metavar=("PART", "BACKEND"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    numba.set_num_threads(args.threads)
    if args.memory_probe:
        memory_probe(*args.memory_probe)
        return
    report = {"benchmark": "kernel", "machine": {**machine(), "numba": numba.__version__,
                                                 "numba_threads": numba.get_num_threads()}}
    for part in args.parts.split(","):
        st, cams, groups = scene(part)
        res, ratios, imgs = views(st, cams, groups, part, args.repeat)
        mem = {}
        for be in BACKENDS:
            r = subprocess.run([sys.executable, __file__, "--memory-probe", part, be, "--threads", str(args.threads)],
                               capture_output=True, text=True, check=True)
            peak, base = (float(x) for x in r.stdout.split())
            mem[be] = {"peak_mb": round(peak, 1), "scene_loaded_mb": round(base, 1),
                       "one_view_mb": round(peak - base, 1)}
        exact = float64_check(st, cams[0], groups)
        rgb_diff = max(float((a - b).abs().max()) for a, b in zip(imgs["torch"]["rgb"], imgs["numba"]["rgb"]))
        # isolated pass with min_weight 0.2: weights above it are exact in both, below it bounded
        iso_diff = max(float((a - b).abs()[(a > 0.2) | (b > 0.2)].max()) for a, b in
                       zip(imgs["torch"]["iso"], imgs["numba"]["iso"]))
        same_valid = all(bool(((a > 0.2) == (b > 0.2)).all()) for a, b in zip(imgs["torch"]["iso"], imgs["numba"]["iso"]))
        report[part] = {
            "gaussians": len(st), "views": len(cams), "size": [cams[0].width, cams[0].height], "groups": N_GROUPS,
            "seconds_per_view": {be: {k: round(v, 4) for k, v in res[be].items()} for be in BACKENDS},
            "speedup_numba_over_torch": {k: round(float(np.median(v)), 2) for k, v in ratios.items()},
            "speedup_paired_runs": {k: [round(x, 2) for x in v] for k, v in ratios.items()},
            "speedup_best_over_best": {k: round(res["torch"][k] / res["numba"][k], 2) for k in res["numba"]},
            "isolated_over_plain_rgb": {be: round(res[be]["iso"] / res[be]["rgb"], 2) for be in BACKENDS},
            "max_abs_diff_numba_vs_torch": {"rgb": rgb_diff, "isolated_weights_above_0.2": iso_diff,
                                            "same_gaussians_above_0.2": same_valid},
            "max_abs_diff_numba_vs_torch_float64": exact,
            "peak_memory_one_view": mem,
        }
    report["targets"] = {"speedup_numba_over_torch": 5.0, "isolated_over_plain_rgb": 1.5,
                         "peak_memory_one_view_mb_at_1M": 3072}
    emit(report)


if __name__ == "__main__":
    main()
