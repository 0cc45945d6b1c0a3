"""SAM automatic masks on a 986x728 image (a LeRF frame's size), random weights, this
machine: the generator of ``gaussdet masks --source sam`` against segment-anything's own
decoding path (``SamPredictor.predict_torch``, what the generator ran before), same run.

Random weights predict IoUs near 0, so with LaGa's thresholds nothing would pass and the
timing would be vacuous. The weights are therefore shaped as in the model-stage test
(large mask logits: stable masks) and the two score thresholds lowered so that every mask
passes the predicted-IoU filter (the fast path's worst case: every mask is upscaled and
scored at full resolution); the stability filter, box NMS and LaGa's overlap rules are
the real ones. Each path first segments the image once on a 2x2 grid, so that the timed
image is one of a scene's many (the first call of a process also builds oneDNN's kernels
and faults in its memory). ``kept_masks`` says how many survived, ``decoder_s`` times the
decoder alone, ``encoder_s`` the image encoder alone (``reference_encoder_s``:
segment-anything's own); ``backend`` names the float32 products' library the generator
takes on this CPU (:mod:`gaussdet.utils.onednn`: oneDNN with AVX-512, else MKL) and
``mkl_seconds_per_image`` / ``onednn_seconds_per_image`` is the same generator with every
product through the other one (``mkl_encoder_s`` / ``onednn_encoder_s``: the encoder alone
through it, alternating with ``encoder_s``);
``torch_upscale_seconds_per_image`` the same generator with every mask upscaled through
torch to be scored (``sam.CPU_KERNELS = False``, the path of other devices) instead of
counted by the compiled kernels of :mod:`gaussdet.masks._upscale_kernels`.
``torch_decoder_seconds_per_image`` the same generator with the decoder on its torch path
(``sam_decoder.CPU_KERNELS = False``, the path of other devices: no LayerNorm in place, no
folded convolution) instead of :mod:`gaussdet.masks._decoder_kernels`. This machine's speed changes
within minutes (other tenants), so the generator and its torch-decoder path alternate
``--repeats`` times and each reports its best (``repeats_s``: every time), and the encoder
and decoder alone are the best of as many; the other paths run once.
Random masks are large and alike, so box NMS keeps only a few of them: ``mask_check`` compares both paths
again on a 12x12 grid with NMS and the overlap rules lowered too, where hundreds survive;
``same_masks`` is true when, in both comparisons, both paths keep the same count per level
and every kept mask matches with IoU >= 0.99. Also times the image encoder alone, and ``masks_update``
vectorised against the pair-by-pair loop it replaced. ``gmac`` counts the image's multiply-adds
(:func:`products`); ``matmul_floor_s`` is what they take at this machine's float32 product speed
measured in the same run (``matmul_gflops``: :func:`product_gflops`, the faster of a reading
before and after the timings), ``matmul_fraction`` that floor over ``seconds_per_image``: how
near the products' speed the generator runs, a ratio that holds when the machine's speed does
not. Prints one JSON object.

SAM 2 (``--models sam2_tiny sam2_large``, any of tiny, small, base-plus, large): the generator
of ``gaussdet masks --source sam2`` (transformers' ``Sam2Model`` at the released size, random
weights shaped the same way, the same thresholds), seconds an image and its encoder alone,
against the same generator through transformers' batch ``post_process_masks`` with every
mask's bitmap held until box NMS (``reference``), and the same masks check.

    python benchmarks/sam.py [--threads 2] [--models vit_b vit_h sam2_tiny sam2_large] [--grid 32]
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path
from unittest import mock

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine, matmul_gflops  # noqa: E402
from gaussdet.masks import sam as sam_source  # noqa: E402
from gaussdet.masks import sam_decoder  # noqa: E402
from gaussdet.masks.sam import SETTINGS, UPDATE, grid_segmenter, masks_update  # noqa: E402
from gaussdet.masks.sam_decoder import grid_masks  # noqa: E402
from gaussdet.masks.sam_encoder import set_image  # noqa: E402
from gaussdet.utils import onednn  # noqa: E402
from tests.masks.test_sam_post import _masks_update_loop  # noqa: E402

# every mask through the IoU filter (random IoUs are near 0) and masks_update's score
# filter (stability x IoU); the stability filter, box NMS and the overlap rules as LaGa's
LOWERED = dict(SETTINGS, pred_iou_thresh=-10.0)
LOWERED_UPDATE = dict(UPDATE, score_thr=-10.0)
# the mask check: random masks are large and alike, so LaGa's box NMS keeps a handful; with
# NMS and the overlap rules lowered too, hundreds survive on a 12x12 grid
CHECK = dict(LOWERED, points_per_side=12, box_nms_thresh=1.0)
CHECK_UPDATE = dict(LOWERED_UPDATE, iou_thr=0.95, inner_thr=0.0)


def shaped(sam):
    """Random weights whose masks are stable and depend on where the prompt is."""
    with torch.no_grad():
        for mlp in sam.mask_decoder.output_hypernetworks_mlps:
            mlp.layers[-1].weight.mul_(400.0)
        sam.prompt_encoder.pe_layer.positional_encoding_gaussian_matrix.mul_(30.0)
    return sam.eval()


# SAM 2 / 2.1's Hiera image encoders (sam2.1_hiera_*.yaml of facebookresearch/sam2): embed dim,
# heads, blocks a stage, global-attention blocks, windows a stage, window background size
HIERA = {"tiny": (96, 1, [1, 2, 7, 2], [5, 7, 9], [8, 4, 14, 7], [7, 7]),
         "small": (96, 1, [1, 2, 11, 2], [7, 10, 13], [8, 4, 14, 7], [7, 7]),
         "base-plus": (112, 2, [2, 3, 16, 3], [12, 16, 20], [8, 4, 14, 7], [14, 14]),
         "large": (144, 2, [2, 6, 36, 4], [23, 33, 43], [8, 4, 16, 8], [7, 7])}


def sam2_model(size: str):
    """A randomly initialised transformers Sam2Model of a released size, its masks made
    stable as ``shaped`` does for SAM, and its processor (SAM 2's defaults: 1024 px)."""
    from transformers import Sam2Config, Sam2ImageProcessor, Sam2Model, Sam2Processor

    e, h, blocks, glob, windows, bkg = HIERA[size]
    cfg = Sam2Config(vision_config=dict(
        backbone_config=dict(model_type="sam2_hiera_det_model", hidden_size=e, num_attention_heads=h,
                             blocks_per_stage=blocks, embed_dim_per_stage=[e, 2 * e, 4 * e, 8 * e],
                             num_attention_heads_per_stage=[h, 2 * h, 4 * h, 8 * h], window_size_per_stage=windows,
                             global_attention_blocks=glob, window_positional_embedding_background_size=bkg),
        backbone_channel_list=[8 * e, 4 * e, 2 * e, e]))
    torch.manual_seed(0)
    model = Sam2Model(cfg).eval()
    with torch.no_grad():
        for mlp in model.mask_decoder.output_hypernetworks_mlps:
            mlp.proj_out.weight.mul_(1e6)  # random logits are ~1e-4
        model.shared_image_embedding.positional_embedding.mul_(30.0)
    return model, Sam2Processor(image_processor=Sam2ImageProcessor())


def time_sam2(size: str, grid: int, img: np.ndarray) -> dict:
    """Seconds an image of ``gaussdet masks --source sam2``'s generator against its
    ``reference`` path (transformers' batch upscaling, every bitmap held), same run; the
    encoder alone too, and the masks of both on the 12x12 check."""
    from gaussdet.masks.sam2 import sam2_segmenter

    model, proc = sam2_model(size)
    out = {}
    for label, ref in (("fast", False), ("reference", True)):
        sam2_segmenter(model_obj=model, processor=proc, settings=dict(LOWERED, points_per_side=2),
                       update=LOWERED_UPDATE, reference=ref)(img)  # warm-up: a 2x2 grid
        seg = sam2_segmenter(model_obj=model, processor=proc, settings=dict(LOWERED, points_per_side=grid),
                             update=LOWERED_UPDATE, reference=ref)
        t = time.perf_counter()
        layers, _ = seg(img)
        out[label] = (time.perf_counter() - t, layers)
    px = proc(images=img, return_tensors="pt")["pixel_values"]
    with torch.no_grad():
        t = time.perf_counter()
        model.get_image_embeddings(px)
        t_enc = time.perf_counter() - t
    ok, worst = same_masks(out["fast"][1], out["reference"][1])
    check = {ref: sam2_segmenter(model_obj=model, processor=proc, settings=CHECK, update=CHECK_UPDATE,
                                 reference=ref)(img)[0] for ref in (False, True)}
    check_ok, check_worst = same_masks(check[False], check[True])
    return {"seconds_per_image": round(out["fast"][0], 1), "reference_seconds_per_image": round(out["reference"][0], 1),
            "speedup": round(out["reference"][0] / out["fast"][0], 2),
            "encoder_s": round(t_enc, 1),
            "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 1),
            "kept_masks": {lv: len(x) for lv, x in zip(("default", "s", "m", "l"), out["fast"][1])},
            "same_masks": ok and check_ok, "worst_mask_iou": round(min(worst, check_worst), 5),
            "mask_check": {"grid": "12x12", "kept_masks": {lv: len(x) for lv, x in zip(("default", "s", "m", "l"),
                                                                                         check[False])},
                           "same_masks": check_ok, "worst_mask_iou": round(check_worst, 5)}}


def same_masks(a, b) -> tuple[bool, float]:
    if [len(x) for x in a] != [len(x) for x in b]:
        return False, 0.0
    ious = [(x & y).sum() / max((x | y).sum(), 1) for la, lb in zip(a, b) for x, y in zip(la, lb)]
    worst = float(min(ious)) if ious else 1.0
    return worst >= 0.99, worst


def products(sam, img: np.ndarray, grid: int) -> dict:
    """Multiply-adds an image (GMAC), counted by torch's ``FlopCounterMode``: the encoder's
    as segment-anything's own forward has them (the counter does not see inside the fused
    attention of :func:`~gaussdet.masks.sam_encoder.image_embedding`, the same products),
    the decoder's on its CPU path with every product through MKL, on one stream, for the
    grid's prompts from two counts (a part once an image, a part a prompt)."""
    from segment_anything import SamPredictor
    from segment_anything.utils.amg import build_point_grid
    from torch.utils.flop_counter import FlopCounterMode

    def count(fn) -> float:
        with torch.no_grad(), onednn.use("mkl"), FlopCounterMode(display=False) as fc:
            fn()
        return fc.get_total_flops() / 2e9

    pred = SamPredictor(sam)
    encoder = count(lambda: pred.set_image(img))
    pts = build_point_grid(grid) * np.array([img.shape[1], img.shape[0]])
    coords = torch.as_tensor(pred.transform.apply_coords(pts, img.shape[:2]), dtype=torch.float32)
    a, b = (count(lambda: list(grid_masks(sam, pred.features, coords[:n], input_size=pred.input_size, streams=1)))
            for n in (16, 32))
    decoder = a + (b - a) / 16 * (len(coords) - 16)
    return {"encoder": round(encoder, 1), "decoder": round(decoder, 1), "decoder_a_prompt": round((b - a) / 16, 4)}


def product_gflops() -> int:
    """The faster of MKL's (``machine()``'s reading) and oneDNN's 2048^2 float32 product, GFLOPS
    (on a CPU with AVX-512 oneDNN's is the faster; the generator's products take it there)."""
    with onednn.use("onednn"):  # MKL's again where the build has no oneDNN linear
        return round(max(matmul_gflops(), matmul_gflops(onednn.linear)))


def time_model(name: str, grid: int, img: np.ndarray, repeats: int = 3) -> dict:
    from segment_anything import SamPredictor, sam_model_registry
    from segment_anything.utils.amg import build_point_grid

    torch.manual_seed(0)
    sam = shaped(sam_model_registry[name](checkpoint=None)).requires_grad_(False)  # the counter needs it
    st = dict(LOWERED, points_per_side=grid)
    gmac = products(sam, img, grid)
    before = product_gflops()
    out, runs = {}, {}
    # the same generator with its products through the other library, with torch's per-mask upscaling, or
    # with the decoder's torch path; the generator and its torch-decoder path, the pair the
    # decoder's kernels are judged by, alternate ``repeats`` times (the best of each is
    # reported: this machine's speed changes within minutes), the rest run once
    other = "onednn" if onednn.backend() == "mkl" else "mkl"
    paths = {other: lambda: onednn.use(other),
             "torch_upscale": lambda: mock.patch.object(sam_source, "CPU_KERNELS", False),
             "torch_decoder": lambda: mock.patch.object(sam_decoder, "CPU_KERNELS", False)}
    order = [("fast", False), ("torch_decoder", False)] * repeats + [(other, False), ("torch_upscale", False),
                                                                       ("reference", True)]
    for label, ref in order:
        with paths.get(label, contextlib.nullcontext)():
            grid_segmenter(sam, dict(st, points_per_side=2), LOWERED_UPDATE, reference=ref)(img)  # warm-up
            seg = grid_segmenter(sam, st, LOWERED_UPDATE, reference=ref)
            t = time.perf_counter()
            layers, _ = seg(img)
        runs.setdefault(label, []).append(time.perf_counter() - t)
        out[label] = (min(runs[label]), layers)
    t = time.perf_counter()
    SamPredictor(sam).set_image(img)  # segment-anything's image encoder alone
    t_ref_enc = time.perf_counter() - t
    pred = SamPredictor(sam)
    t_enc, t_other, t_dec = [], [], []
    pts = build_point_grid(grid) * np.array([img.shape[1], img.shape[0]])
    for _ in range(repeats):
        with onednn.use(other):  # the encoder through the other library, alternating with its own
            t = time.perf_counter()
            set_image(pred, img)
            t_other.append(time.perf_counter() - t)
        t = time.perf_counter()
        set_image(pred, img)  # the fast path's
        t_enc.append(time.perf_counter() - t)
        coords = torch.as_tensor(pred.transform.apply_coords(pts, img.shape[:2]), dtype=torch.float32)
        t = time.perf_counter()
        for _ in grid_masks(sam, pred.features, coords, input_size=pred.input_size):  # the decoder alone, every mask
            pass
        t_dec.append(time.perf_counter() - t)
    t_enc, t_dec = min(t_enc), min(t_dec)
    ok, worst = same_masks(out["fast"][1], out["reference"][1])
    check = {ref: grid_segmenter(sam, CHECK, CHECK_UPDATE, reference=ref)(img)[0] for ref in (False, True)}
    check_ok, check_worst = same_masks(check[False], check[True])
    # what the image's products take at this machine's 2048^2 float32 product speed, the
    # faster of its readings before and after the timings (the floor is not flattered)
    gflops = max(before, product_gflops())
    floor = 2 * (gmac["encoder"] + gmac["decoder"]) / gflops
    return {"seconds_per_image": round(out["fast"][0], 1), "reference_seconds_per_image": round(out["reference"][0], 1),
            "speedup": round(out["reference"][0] / out["fast"][0], 2),
            "backend": onednn.backend(),
            f"{other}_seconds_per_image": round(out[other][0], 1),
            f"{other}_same_masks": same_masks(out["fast"][1], out[other][1])[0],
            "torch_upscale_seconds_per_image": round(out["torch_upscale"][0], 1),
            "torch_upscale_same_masks": same_masks(out["fast"][1], out["torch_upscale"][1])[0],
            "torch_decoder_seconds_per_image": round(out["torch_decoder"][0], 1),
            "torch_decoder_same_masks": same_masks(out["fast"][1], out["torch_decoder"][1])[0],
            "repeats_s": {k: [round(x, 1) for x in v] for k, v in runs.items() if len(v) > 1},
            "encoder_s": round(t_enc, 1),
            f"{other}_encoder_s": round(min(t_other), 1),
            "reference_encoder_s": round(t_ref_enc, 1),
            "decoder_s": round(t_dec, 1),
            "gmac": gmac, "matmul_gflops": gflops, "matmul_floor_s": round(floor, 1),
            "matmul_fraction": round(floor / out["fast"][0], 2),
            "kept_masks": {lv: len(x) for lv, x in zip(("default", "s", "m", "l"), out["fast"][1])},
            "same_masks": ok and check_ok, "worst_mask_iou": round(min(worst, check_worst), 5),
            "mask_check": {"grid": "12x12", "kept_masks": {lv: len(x) for lv, x in zip(("default", "s", "m", "l"),
                                                                                         check[False])},
                           "same_masks": check_ok, "worst_mask_iou": round(check_worst, 5)}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", nargs="+", default=["vit_b"],
                    choices=["vit_b", "vit_l", "vit_h", *(f"sam2_{s}" for s in HIERA)])
    ap.add_argument("--grid", type=int, default=SETTINGS["points_per_side"])
    ap.add_argument("--repeats", type=int, default=3,
                    help="SAM: how many times the generator and its torch-decoder path alternate")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    h, w = 728, 986
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    models = {name: time_sam2(name[5:], args.grid, img) if name.startswith("sam2_") else
              time_model(name, args.grid, img, args.repeats) for name in args.models}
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
        "benchmark": "sam", "machine": machine(), "weights": "random (no checkpoint), shaped as in the model-stage test",
        "image": [w, h], "grid": f"{args.grid}x{args.grid} points, 3 masks each",
        "thresholds": {"settings": {k: v for k, v in LOWERED.items() if k != "points_per_side"},
                       "update": LOWERED_UPDATE},
        "models": models, "same_masks": all(m["same_masks"] for m in models.values() if "same_masks" in m),
        "masks_update_300_masks": {"vectorised_s": round(t_vec, 3), "pairwise_loop_s": round(t_loop, 3),
                                   "speedup": round(t_loop / max(t_vec, 1e-9), 1), "same_result": bool((a == b).all())
                                   and len(a) == len(b)},
    })


if __name__ == "__main__":
    main()
