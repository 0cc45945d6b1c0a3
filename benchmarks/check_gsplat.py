"""GPU check (run where a CUDA device and gsplat 1.5.3 are available): the gsplat backend
against the torch backend on the garden fixture, both at alpha_max 0.999.

Prints one JSON object: max |diff| and the fraction of pixels differing by > 1e-3 for
RGB and alpha (gsplat's own bar: rtol = atol = 1e-4, with rare threshold flips from
fast-math exp), and the max difference of per-Gaussian max / accumulated weights.

    pip install gsplat==1.5.3 packaging && python benchmarks/check_gsplat.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import FIXTURES, emit, machine  # noqa: E402
from gaussdet.io.gsplat_npz import load_gsplat_test_npz  # noqa: E402
from gaussdet.render import rasterize  # noqa: E402
from gaussdet.render.view import camera_tensors, scene_tensors  # noqa: E402


def main() -> None:
    if not torch.cuda.is_available():
        emit({"benchmark": "check-gsplat", "skipped": "no CUDA device"})
        return
    g, cams = load_gsplat_test_npz(FIXTURES / "gsplat_garden" / "test_garden.npz")
    st = scene_tensors(g)
    res = {"benchmark": "check-gsplat", "machine": machine(), "device": torch.cuda.get_device_name(0), "views": []}
    for cam in cams:
        vm, K = camera_tensors(cam)
        col = torch.as_tensor(g.rgb_dc)
        a = rasterize(st.means, st.quats, st.scales, st.opacities, col, vm, K, cam.width, cam.height,
                      alpha_max=0.999, backend="torch", tile_size=16)
        cu = [t.cuda() for t in (st.means, st.quats, st.scales, st.opacities, col, vm, K)]
        b = rasterize(*cu, cam.width, cam.height, backend="gsplat")
        d_rgb = (a.colors - b.colors.cpu()).abs()
        d_a = (a.alphas - b.alphas.cpu()).abs()
        res["views"].append({
            "rgb_max_abs": float(d_rgb.max()), "rgb_frac_gt_1e-3": float((d_rgb > 1e-3).float().mean()),
            "alpha_max_abs": float(d_a.max()), "alpha_frac_gt_1e-3": float((d_a > 1e-3).float().mean()),
            "max_weight_max_abs": float((a.max_weight - b.max_weight.cpu()).abs().max()),
            "sum_weight_rel": float(((a.sum_weight - b.sum_weight.cpu()).abs().sum() / a.sum_weight.sum())),
            "radii_equal_frac": float((a.radii == b.radii.cpu().int()).all(1).float().mean()),
        })
    emit(res)


if __name__ == "__main__":
    main()
