"""The GPU check, one short script for a machine with a CUDA device (and gsplat 1.5.3 for
plain renders). Its CPU half runs anywhere; the CUDA half reports "skipped" without CUDA.

1. garden fixture, every view: plain RGB render, gsplat (CUDA, alpha_max 0.999) against
   the torch reference on the CPU (within 1/255), and the isolated-groups weights (VASD's
   significance, min_weight 0.2) of the torch backend on CUDA against the numba kernel on
   the CPU (within 1e-3 above the threshold, the same valid Gaussians).
2. end to end: ``gaussdet run --device cpu`` and ``--device cuda`` on a synthetic scene
   (simulated detector and masks, same seed): per query, IoU of the selected Gaussians
   (>= 0.99 required) and the seconds of each run.
3. LeRF scale: the garden densified to 1,006,065 Gaussians, one 986x728 view: seconds of a
   plain render and of the isolated pass on CUDA (and on the CPU, numba, for the ratio).

    pip install gsplat==1.5.3 packaging && python benchmarks/check_gsplat.py [--preset small]

Prints one JSON object; exit status 1 when a CUDA check fails its bound.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import FIXTURES, emit, machine  # noqa: E402
from benchmarks.kernel import scene as kernel_scene  # noqa: E402
from gaussdet.io.gsplat_npz import load_gsplat_test_npz  # noqa: E402
from gaussdet.render import isolated_group_weights, rasterize  # noqa: E402
from gaussdet.render.view import camera_tensors, scene_tensors  # noqa: E402
from gaussdet.synth.scene import make_scene  # noqa: E402
from gaussdet.synth.write import write_scene  # noqa: E402

CUDA = torch.cuda.is_available()


def _cu(*ts):
    return [t.cuda() for t in ts]


def garden() -> dict:
    g, cams = load_gsplat_test_npz(FIXTURES / "gsplat_garden" / "test_garden.npz")
    st = scene_tensors(g)
    groups = torch.as_tensor(np.random.default_rng(0).integers(0, 200, len(st)))
    out = []
    for cam in cams:
        vm, K = camera_tensors(cam)
        col = torch.as_tensor(g.rgb_dc)
        a = rasterize(st.means, st.quats, st.scales, st.opacities, col, vm, K, cam.width, cam.height,
                      alpha_max=0.999, backend="torch")
        ia = isolated_group_weights(st.means, st.quats, st.scales, st.opacities, groups, vm, K, cam.width, cam.height,
                                    min_weight=0.2, backend="numba")
        v = {"view": cam.name}
        if CUDA:
            cu = _cu(st.means, st.quats, st.scales, st.opacities, col, vm, K)
            try:
                b = rasterize(*cu, cam.width, cam.height, backend="gsplat")
                d = (a.colors - b.colors.cpu()).abs()
                v.update(rgb_max_abs=float(d.max()), rgb_frac_gt_1_255=float((d > 1 / 255).float().mean()),
                         alpha_max_abs=float((a.alphas - b.alphas.cpu()).abs().max()))
            except Exception as e:  # gsplat missing or failing: say so, check the rest
                v["gsplat"] = f"{type(e).__name__}: {e}"
            ib = isolated_group_weights(cu[0], cu[1], cu[2], cu[3], groups.cuda(), cu[5], cu[6], cam.width, cam.height,
                                        min_weight=0.2, backend="torch")
            wb = ib.max_weight.cpu().double()
            wa = ia.max_weight.double()
            above = (wa > 0.2) | (wb > 0.2)
            v.update(isolated_max_abs_above_0_2=float((wa - wb).abs()[above].max()),
                     isolated_same_valid=bool(((wa > 0.2) == (wb > 0.2)).all()))
        else:
            v["cuda"] = "skipped: no CUDA device"
            v["cpu_isolated_valid_gaussians"] = int((ia.max_weight > 0.2).sum())
        out.append(v)
    return {"views": out}


def end_to_end(preset: str) -> dict:
    root = Path(tempfile.mkdtemp(prefix="gaussdet-gpu-check-"))
    write_scene(make_scene(preset, 0), root / "scene", progress=False)
    gt = json.loads((root / "scene" / "gt" / "scene.json").read_text())
    labels = ";".join(gt["object_categories"])
    sents = ";".join(dict.fromkeys(e["sentence"] for e in gt["referring"][:6]))
    res = {"preset": preset}
    for dev in ("cpu", "cuda") if CUDA else ("cpu",):
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "gaussdet", "run", str(root / "scene"), "--out", str(root / dev),
                            "--mask-source", "simulated", "--detector", "simulated", "--labels", labels,
                            "--referring", sents, "--views", gt["eval_frames"][0], "--device", dev],
                           capture_output=True, text=True)
        res[f"{dev}_seconds"] = round(time.perf_counter() - t, 1)
        if r.returncode != 0:
            res[f"{dev}_error"] = r.stderr.strip().splitlines()[-1:]
    if not CUDA:
        res["cuda"] = "skipped: no CUDA device"
        return res
    ious = {}
    for f in sorted((root / "cpu" / "scores").glob("*.npy")):
        a = np.load(f) >= 0.5
        b = np.load(root / "cuda" / "scores" / f.name) >= 0.5
        ious[f.stem] = float((a & b).sum() / max((a | b).sum(), 1))
    res["selection_iou"] = ious
    res["min_iou"] = min(ious.values()) if ious else None
    return res


def lerf_scale() -> dict:
    st, cams, groups = kernel_scene("lerf")
    cam = cams[0]
    vm, K = camera_tensors(cam)
    col = torch.rand(len(st), 3, generator=torch.Generator().manual_seed(0))

    def timed(fn):
        fn()
        if CUDA:
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if CUDA:
            torch.cuda.synchronize()
        return round(time.perf_counter() - t, 4)

    res = {"gaussians": len(st), "size": [cam.width, cam.height],
           "cpu_numba_rgb_s": timed(lambda: rasterize(st.means, st.quats, st.scales, st.opacities, col, vm, K,
                                                      cam.width, cam.height)),
           "cpu_numba_isolated_s": timed(lambda: isolated_group_weights(st.means, st.quats, st.scales, st.opacities,
                                                                        groups, vm, K, cam.width, cam.height,
                                                                        min_weight=0.2))}
    if CUDA:
        cu = _cu(st.means, st.quats, st.scales, st.opacities, col, vm, K)
        gcu = groups.cuda()
        res["cuda_rgb_s"] = timed(lambda: rasterize(*cu, cam.width, cam.height))
        res["cuda_isolated_s"] = timed(lambda: isolated_group_weights(cu[0], cu[1], cu[2], cu[3], gcu, cu[5], cu[6],
                                                                      cam.width, cam.height, min_weight=0.2))
        res["projected_vasd_views_3_levels_200_views_s"] = round(600 * res["cuda_isolated_s"], 1)
    else:
        res["cuda"] = "skipped: no CUDA device"
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small")
    ap.add_argument("--parts", default="garden,end_to_end,lerf_scale")
    args = ap.parse_args()
    res = {"benchmark": "check-gpu", "machine": machine(),
           "device": torch.cuda.get_device_name(0) if CUDA else "no CUDA device (CPU half only)"}
    for part in args.parts.split(","):
        res[part] = {"garden": garden, "end_to_end": lambda: end_to_end(args.preset), "lerf_scale": lerf_scale}[part]()
    fails = []
    if CUDA:
        for v in res.get("garden", {}).get("views", []):
            if v.get("rgb_max_abs", 0) > 1 / 255 or v.get("isolated_max_abs_above_0_2", 0) > 1e-3 \
                    or not v.get("isolated_same_valid", True):
                fails.append(f"garden {v['view']}")
        if (res.get("end_to_end", {}).get("min_iou") or 1.0) < 0.99:
            fails.append("end-to-end selections")
    res["failed"] = fails
    emit(res)
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
