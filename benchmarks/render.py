"""Rasterizer speed and memory on the gsplat garden fixture (648x420, 111,785 Gaussians).

Prints one JSON object: seconds per view (best of ``--repeat``) for RGB, RGB + 16
feature channels, and isolated-groups mode with 50 and 500 random groups; the same
RGB and 16-channel views rendered by a plain tile-vectorised torch compositor kept
here as the baseline (a Python loop over 16x16 tiles, dense [256, k] alpha per tile),
with the ratios; and the peak memory of one view measured in a fresh process.

    python benchmarks/render.py [--repeat 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time

import torch

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from benchmarks._common import FIXTURES, emit, machine  # noqa: E402
from gaussdet.io.gsplat_npz import load_gsplat_test_npz  # noqa: E402
from gaussdet.render import isolated_group_weights, rasterize  # noqa: E402
from gaussdet.render._project import RasterSettings, View, project, sh_to_color  # noqa: E402
from gaussdet.render.view import camera_tensors, scene_tensors  # noqa: E402


def baseline_render(st, colors, vm, K, W, H, alpha_max=0.99, tile=16):
    """Plain tile-vectorised compositor: per-tile dense alpha, exclusive cumprod, T mask."""
    p = project(View(st.means, st.quats, st.scales, st.opacities, vm, K, W, H, RasterSettings()))
    tw, th = (W + tile - 1) // tile, (H + tile - 1) // tile
    r = p.radii.float()
    x0 = torch.floor((p.means2d[:, 0] - r[:, 0]) / tile).clamp(0, tw).long()
    x1 = torch.ceil((p.means2d[:, 0] + r[:, 0]) / tile).clamp(0, tw).long()
    y0 = torch.floor((p.means2d[:, 1] - r[:, 1]) / tile).clamp(0, th).long()
    y1 = torch.ceil((p.means2d[:, 1] + r[:, 1]) / tile).clamp(0, th).long()
    vis = (p.radii > 0).all(1)
    cnt = torch.where(vis, (x1 - x0) * (y1 - y0), torch.zeros_like(x0))
    order = torch.argsort(p.depths, stable=True)
    order = order[cnt[order] > 0]
    rep = cnt[order]
    gid = torch.repeat_interleave(order, rep)
    local = torch.arange(int(rep.sum())) - torch.repeat_interleave(torch.cumsum(rep, 0) - rep, rep)
    nx = (x1 - x0)[gid]
    tid = (y0[gid] + local // nx) * tw + x0[gid] + local % nx
    srt = torch.argsort(tid, stable=True)
    tid, gid = tid[srt], gid[srt]
    bounds = torch.searchsorted(tid, torch.arange(tw * th + 1))
    D = colors.shape[1]
    img = torch.zeros(th * tile, tw * tile, D)
    Timg = torch.ones(th * tile, tw * tile)
    wsum = torch.zeros(len(st))
    wmax = torch.zeros(len(st))
    yy, xx = torch.meshgrid(torch.arange(tile), torch.arange(tile), indexing="ij")
    for t in range(tw * th):
        s, e = int(bounds[t]), int(bounds[t + 1])
        if s == e:
            continue
        g = gid[s:e]
        ty, tx = divmod(t, tw)
        px = (tx * tile + xx).reshape(-1, 1) + 0.5
        py = (ty * tile + yy).reshape(-1, 1) + 0.5
        dx, dy = px - p.means2d[g, 0], py - p.means2d[g, 1]
        cn = p.conics[g]
        sig = 0.5 * (cn[:, 0] * dx * dx + cn[:, 2] * dy * dy) + cn[:, 1] * dx * dy
        al = (p.opacities[g] * torch.exp(-sig)).clamp(max=alpha_max)
        al = torch.where((sig >= 0) & (al >= 1 / 255), al, torch.zeros_like(al))
        Tin = torch.cumprod(1 - al, 1)
        Tex = torch.cat([torch.ones_like(Tin[:, :1]), Tin[:, :-1]], 1)
        w = torch.where(Tin > 1e-4, al * Tex, torch.zeros_like(al))
        img[ty * tile:(ty + 1) * tile, tx * tile:(tx + 1) * tile] = (w @ colors[g]).reshape(tile, tile, D)
        Timg[ty * tile:(ty + 1) * tile, tx * tile:(tx + 1) * tile] = (1 - w.sum(1)).reshape(tile, tile)
        wsum.index_add_(0, g, w.sum(0))
        wmax.scatter_reduce_(0, g, w.amax(0), reduce="amax")
    return img[:H, :W], Timg[:H, :W], wsum, wmax


def best_of(fn, repeat):
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def memory_probe() -> None:
    """Run in a child process: peak resident memory of the whole process (scene loaded,
    one RGB+16 view and one 500-group isolated view rendered), an upper bound."""
    g, cams = load_gsplat_test_npz(FIXTURES / "gsplat_garden" / "test_garden.npz")
    st = scene_tensors(g)
    vm, K = camera_tensors(cams[0])
    feats = torch.randn(len(st), 16)
    rasterize(st.means, st.quats, st.scales, st.opacities, feats, vm, K, 648, 420)
    isolated_group_weights(st.means, st.quats, st.scales, st.opacities, torch.randint(0, 500, (len(st),)), vm, K, 648, 420)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(peak / 1024.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--memory-probe", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.memory_probe:
        memory_probe()
        return
    g, cams = load_gsplat_test_npz(FIXTURES / "gsplat_garden" / "test_garden.npz")
    st = scene_tensors(g)
    gen = torch.Generator().manual_seed(0)
    feats16 = torch.randn(len(st), 16, generator=gen)
    groups = {G: torch.randint(0, G, (len(st),), generator=gen) for G in (50, 500)}
    res = {k: [] for k in ("rgb", "rgb_feat16", "iso50", "iso500", "base_rgb", "base_rgb_feat16")}
    agree = []
    for cam in cams:
        vm, K = camera_tensors(cam)
        W, H = cam.width, cam.height
        campos = torch.linalg.inv(vm)[:3, 3]

        def rgb():
            c = sh_to_color(st.sh, st.means, campos)
            return rasterize(st.means, st.quats, st.scales, st.opacities, c, vm, K, W, H)

        def rgbf():
            c = torch.cat([sh_to_color(st.sh, st.means, campos), feats16], 1)
            return rasterize(st.means, st.quats, st.scales, st.opacities, c, vm, K, W, H)

        def base(with_feats):
            def f():
                c = sh_to_color(st.sh, st.means, campos)
                if with_feats:
                    c = torch.cat([c, feats16], 1)
                return baseline_render(st, c, vm, K, W, H)
            return f

        t, out = best_of(rgb, args.repeat)
        res["rgb"].append(t)
        res["rgb_feat16"].append(best_of(rgbf, args.repeat)[0])
        for G in (50, 500):
            res[f"iso{G}"].append(best_of(lambda: isolated_group_weights(
                st.means, st.quats, st.scales, st.opacities, groups[G], vm, K, W, H), args.repeat)[0])
        tb, bout = best_of(base(False), args.repeat)
        res["base_rgb"].append(tb)
        res["base_rgb_feat16"].append(best_of(base(True), args.repeat)[0])
        agree.append(float((out.colors - bout[0]).abs().max()))
    mean = {k: sum(v) / len(v) for k, v in res.items()}
    mem = subprocess.run([sys.executable, __file__, "--memory-probe", "--threads", str(args.threads)],
                         capture_output=True, text=True, check=True)
    peak_mb = float(mem.stdout.strip().splitlines()[-1])
    emit({
        "benchmark": "render",
        "scene": "gsplat garden fixture, 111,785 Gaussians, 3 views at 648x420",
        "machine": machine(),
        "seconds_per_view": {k: round(v, 4) for k, v in mean.items()},
        "speedup_vs_baseline": {
            "rgb": round(mean["base_rgb"] / mean["rgb"], 2),
            "rgb_feat16": round(mean["base_rgb_feat16"] / mean["rgb_feat16"], 2),
        },
        "isolated_over_plain_rgb": {"50_groups": round(mean["iso50"] / mean["rgb"], 2),
                                    "500_groups": round(mean["iso500"] / mean["rgb"], 2)},
        "isolated_500_over_50": round(mean["iso500"] / mean["iso50"], 2),
        "baseline_max_abs_diff_rgb": max(agree),
        "peak_process_memory_mb_one_view": round(peak_mb, 1),
        "targets": {"rgb_s_per_view": 1.0, "speedup_vs_baseline": 3.0, "isolated_over_plain": 2.0,
                    "iso500_over_iso50": 1.2, "peak_memory_mb": 2048},
    })


if __name__ == "__main__":
    main()
