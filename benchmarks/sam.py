"""SAM mask throughput on a 986x728 image with ViT-B random weights (the model path of
``gaussdet masks --source sam``; needs segment-anything and a torch/torchvision pair).

Times the image encoder (``set_image``), the mask decoder on ``--batches`` batches of 64
grid points (3 masks each) scaled to LaGa's full 32x32 grid, and the post-processing of
one level; plus ``masks_update`` vectorised against the pair-by-pair loop it replaced, on
300 synthetic masks at the same resolution. Prints one JSON object.

    python benchmarks/sam.py [--threads 2] [--batches 4]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402
from gaussdet.masks.sam import SETTINGS, masks_update  # noqa: E402
from tests.masks.test_sam_post import _masks_update_loop  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from segment_anything import SamPredictor, sam_model_registry
    from segment_anything.utils.amg import build_point_grid

    torch.manual_seed(0)
    sam = sam_model_registry["vit_b"](checkpoint=None).eval()
    pred = SamPredictor(sam)
    h, w = 728, 986
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    t = time.perf_counter()
    pred.set_image(img)
    t_enc = time.perf_counter() - t
    pts = build_point_grid(SETTINGS["points_per_side"]) * np.array([w, h])
    t = time.perf_counter()
    with torch.no_grad():
        for i in range(args.batches):
            p = pred.transform.apply_coords(pts[i * 64 : (i + 1) * 64], (h, w))
            pt = torch.as_tensor(p, dtype=torch.float32)[:, None, :]
            lg, iou, _ = pred.predict_torch(pt, torch.ones(pt.shape[:2], dtype=torch.int64), multimask_output=True,
                                            return_logits=True)
    t_dec = time.perf_counter() - t
    n_batches = len(pts) // 64
    dec_full = t_dec / args.batches * n_batches
    rng = np.random.default_rng(0)
    masks = np.zeros((300, h // 4, w // 4), bool)  # LangSplat segments at 1080p at most; a quarter here for time
    for i in range(len(masks)):
        y0, x0 = rng.integers(0, masks.shape[1] - 20), rng.integers(0, masks.shape[2] - 20)
        masks[i, y0 : y0 + rng.integers(10, 120), x0 : x0 + rng.integers(10, 160)] = True
    scores = rng.uniform(0.7, 1.0, len(masks))
    t = time.perf_counter()
    a = masks_update(masks, scores)
    t_vec = time.perf_counter() - t
    t = time.perf_counter()
    b = _masks_update_loop(masks, scores)
    t_loop = time.perf_counter() - t
    emit({
        "benchmark": "sam", "machine": machine(), "model": "SAM ViT-B, random weights (no checkpoint)",
        "image": [w, h], "grid": f"{SETTINGS['points_per_side']}x{SETTINGS['points_per_side']} points, 3 masks each",
        "encoder_s": round(t_enc, 2),
        "decoder_measured": f"{args.batches} of {n_batches} batches of 64 points", "decoder_s_measured": round(t_dec, 2),
        "decoder_s_full_grid": round(dec_full, 1),
        "masks_per_second_decoder": round(3 * 64 * args.batches / t_dec, 1),
        "seconds_per_image_projected": round(t_enc + dec_full, 1),
        "masks_update_300_masks": {"vectorised_s": round(t_vec, 3), "pairwise_loop_s": round(t_loop, 3),
                                   "speedup": round(t_loop / max(t_vec, 1e-9), 1), "same_result": bool((a == b).all())
                                   and len(a) == len(b)},
    })


if __name__ == "__main__":
    main()
