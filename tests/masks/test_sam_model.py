"""SAM through the real segment-anything model path (second CI stage: needs torchvision).

A tiny SAM is built from segment-anything's own configuration code (a one-block, 32-d
image encoder; the real prompt encoder and mask decoder) with random weights shaped so
that its masks pass LaGa's filters: the IoU head predicts 0.9 (threshold 0.7) and the
mask logits are scaled up so masks barely move between the +-1 stability thresholds
(stability ~1, threshold 0.85). ``gaussdet masks --source sam`` then runs SamPredictor's
point grid (4x4 here), the filters, the per-level NMS and ``masks_update`` on real masks.
Random weights give large masks (half the image or more) whose boxes nearly coincide, so
box NMS keeps one per level and view: distinct local masks need trained weights.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from gaussdet.cli import main
from gaussdet.io.scene import load_scene
from gaussdet.masks import load_masks
from gaussdet.masks import sam as sam_source
from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene

pytestmark = pytest.mark.models


def tiny_sam():
    from segment_anything.build_sam import _build_sam

    torch.manual_seed(0)
    sam = _build_sam(encoder_embed_dim=32, encoder_depth=1, encoder_num_heads=2, encoder_global_attn_indexes=[0])
    dec = sam.mask_decoder
    with torch.no_grad():
        last = dec.iou_prediction_head.layers[-1]
        last.weight.zero_()
        last.bias.fill_(0.9)  # predicted IoU 0.9 for every mask
        for mlp in dec.output_hypernetworks_mlps:
            mlp.layers[-1].weight.mul_(400.0)  # large logits: stable masks
        # a stronger positional encoding of the point prompts: masks depend on where the point is
        sam.prompt_encoder.pe_layer.positional_encoding_gaussian_matrix.mul_(8.0)
    return sam.eval()


def test_sam_masks_through_the_cli(tmp_path, monkeypatch):
    pytest.importorskip("torchvision", reason="segment-anything imports torchvision (the models stage installs it)")
    sa = pytest.importorskip("segment_anything", reason="pip install 'gaussdet[sam]'")
    scene = tmp_path / "scene"
    write_scene(make_scene("tiny", seed=5), scene, progress=False)
    cams_file = scene / "cameras.json"  # four views are enough to run every step
    cams_file.write_text(json.dumps(json.loads(cams_file.read_text())[:4]))
    ckpt = tmp_path / "tiny_sam.pth"
    torch.save(tiny_sam().state_dict(), ckpt)

    def build(checkpoint=None):
        sam = tiny_sam()
        sam.load_state_dict(torch.load(checkpoint))
        return sam

    monkeypatch.setitem(sa.sam_model_registry, "vit_b", build)
    # A 4x4 point grid instead of LaGa's 32x32: SAM's decoder repeats the image embedding for
    # every prompt, which on a CPU costs seconds per 64 points; every other step is the real one.
    monkeypatch.setitem(sam_source.SETTINGS, "points_per_side", 4)
    out = tmp_path / "masks"
    assert main(["masks", str(scene), "--source", "sam", "--checkpoint", str(ckpt), "--model-type", "vit_b",
                 "--out", str(out), "--device", "cpu"]) == 0
    cams = load_scene(scene).cameras
    ms = load_masks(out, cams, max_side=None)  # every file valid: [4, H, W] local ids
    counts = {lv: [int(ms.maps[c.name][i].max()) + 1 for c in cams] for i, lv in enumerate(("default", "s", "m", "l"))}
    # masks passed the filters at every level, in every view
    assert all(min(v) >= 1 for v in counts.values()), counts
    # resumable: a second run keeps the files
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*_s.npy")}
    assert main(["masks", str(scene), "--source", "sam", "--checkpoint", str(ckpt), "--model-type", "vit_b",
                 "--out", str(out)]) == 0
    assert before == {p.name: p.stat().st_mtime_ns for p in out.glob("*_s.npy")}
    assert np.load(next(out.glob("*_s.npy"))).shape[0] == 4


def test_numpy_post_processing_equals_segment_anything():
    """The numpy twins used without SAM give what segment-anything's own tools give."""
    pytest.importorskip("torchvision", reason="segment-anything imports torchvision (the models stage installs it)")
    amg = pytest.importorskip("segment_anything.utils.amg", reason="pip install 'gaussdet[sam]'")
    from gaussdet.masks.sam import mask_boxes, stability_score

    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, (12, 40, 50)).astype(np.float32)
    logits[3] = -10  # an empty mask
    ours = stability_score(logits)
    theirs = amg.calculate_stability_score(torch.from_numpy(logits), 0.0, 1.0).numpy()
    np.testing.assert_allclose(ours[~np.isnan(theirs)], theirs[~np.isnan(theirs)], atol=1e-6)
    assert np.isnan(theirs[3]) and ours[3] == 0  # an empty mask: 0/0 there, 0 here; both fail the 0.85 filter
    m = logits > 0
    np.testing.assert_array_equal(mask_boxes(m), amg.batched_mask_to_box(torch.from_numpy(m)).numpy())
    grid = amg.build_point_grid(4)
    g = (np.arange(4) + 0.5) / 4
    np.testing.assert_allclose(grid, np.stack(np.meshgrid(g, g), -1).reshape(-1, 2))


def _shaped_sam():
    """A tiny encoder before the real-size decoder, random weights shaped so that masks are
    stable and follow the prompt; predicted IoUs stay random (about -0.3 to 0.35)."""
    from segment_anything.build_sam import _build_sam

    torch.manual_seed(0)
    sam = _build_sam(encoder_embed_dim=32, encoder_depth=1, encoder_num_heads=2, encoder_global_attn_indexes=[0])
    with torch.no_grad():
        for mlp in sam.mask_decoder.output_hypernetworks_mlps:
            mlp.layers[-1].weight.mul_(400.0)
        sam.prompt_encoder.pe_layer.positional_encoding_gaussian_matrix.mul_(30.0)
    return sam.eval()


@pytest.mark.parametrize("kernels", [True, False], ids=["cpu-kernels", "torch"])
def test_fast_decoder_equals_segment_anything_decoder(kernels, monkeypatch):
    """grid_masks reorders MaskDecoder's arithmetic; logits and IoUs agree to rounding, on the
    CPU kernel path (the LayerNorms in place, the first convolution folded) and on torch's
    (the path of other devices). 10 prompts in batches of 4: the last batch is partial."""
    pytest.importorskip("torchvision", reason="segment-anything imports torchvision (the models stage installs it)")
    pytest.importorskip("segment_anything", reason="pip install 'gaussdet[sam]'")
    from gaussdet.masks import sam_decoder
    from gaussdet.masks.sam_decoder import grid_masks, read_extent, reference_logits

    monkeypatch.setattr(sam_decoder, "CPU_KERNELS", kernels)
    calls, norm_keyed = [], sam_decoder._decoder_kernels.norm_keyed
    monkeypatch.setattr(sam_decoder._decoder_kernels, "norm_keyed", lambda *a: calls.append(1) or norm_keyed(*a))

    sam = _shaped_sam()
    feats = torch.randn(1, 256, 64, 64, generator=torch.Generator().manual_seed(1))
    coords = torch.rand(10, 2, generator=torch.Generator().manual_seed(2)) * 1024
    ref, ref_iou = reference_logits(sam, feats, coords)
    index, logits, iou = (torch.cat(x) for x in zip(*grid_masks(sam, feats, coords, batch=4)))
    assert index.tolist() == list(range(30))  # every mask, in grid order
    torch.testing.assert_close(logits, ref.flatten(0, 1), atol=1e-4 * ref.abs().max().item(), rtol=0)
    torch.testing.assert_close(iou, ref_iou.flatten(), atol=1e-5, rtol=0)
    # the IoU filter: only masks at or above it come out, and nothing is lost below it; the
    # threshold lies midway between two predictions, so rounding (1e-7) cannot move a mask
    # across it (torch.median returns one of the values: that mask sat on the threshold)
    v = ref_iou.flatten().sort().values
    thr = float(v[14] + v[15]) / 2
    assert float(v[15] - v[14]) > 1e-4
    index, _, iou = (torch.cat(x) for x in zip(*grid_masks(sam, feats, coords, min_iou=thr)))
    assert index.tolist() == (ref_iou.flatten() >= thr).nonzero()[:, 0].tolist() and (iou >= thr).all()
    # a non-square image: the tokens postprocess_masks reads (rows here, columns there) are
    # upscaled, the same logits; nothing beyond is computed (0)
    for size, extent in (((756, 1024), (48, 64)), ((1024, 600), (64, 38))):
        assert read_extent(sam, size) == extent
        _, cropped, _ = (torch.cat(x) for x in zip(*grid_masks(sam, feats, coords, input_size=size)))
        h, w = 4 * extent[0], 4 * extent[1]
        torch.testing.assert_close(cropped[..., :h, :w], logits[..., :h, :w], atol=1e-4 * ref.abs().max().item(),
                                   rtol=0)
        assert not cropped[..., h:, :].any() and not cropped[..., w:].any()
    # batches decoded side by side, one torch thread each: the same numbers, in order, and
    # the caller's thread count back afterwards
    threads = torch.get_num_threads()
    one, two = ([torch.cat(x) for x in zip(*grid_masks(sam, feats, coords, min_iou=thr, streams=s))] for s in (1, 2))
    assert all(torch.equal(a, b) for a, b in zip(one, two)) and torch.get_num_threads() == threads
    assert bool(calls) == kernels  # the path under test is the one that ran


def test_fast_generator_keeps_the_same_masks():
    """The automatic-mask generator through grid_masks keeps the masks segment-anything's
    own predictor path keeps: the same count per level and each mask IoU >= 0.99, with
    thresholds lowered so that over 100 masks survive (half are cut by the IoU filter)."""
    pytest.importorskip("torchvision", reason="segment-anything imports torchvision (the models stage installs it)")
    pytest.importorskip("segment_anything", reason="pip install 'gaussdet[sam]'")
    sam = _shaped_sam()
    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)  # not square: the crop is used
    st = dict(sam_source.SETTINGS, points_per_side=12, pred_iou_thresh=0.0, box_nms_thresh=1.0, min_mask_region_area=20)
    up = dict(sam_source.UPDATE, iou_thr=0.95, score_thr=-1.0, inner_thr=0.0)
    fast, shape = sam_source.grid_segmenter(sam, st, up)(img)
    ref, _ = sam_source.grid_segmenter(sam, st, up, reference=True)(img)
    assert shape == (120, 160)
    assert [len(x) for x in fast] == [len(x) for x in ref] and len(fast[0]) >= 100, [len(x) for x in fast]
    ious = [(a & b).sum() / (a | b).sum() for la, lb in zip(fast, ref) for a, b in zip(la, lb)]
    assert min(ious) >= 0.99


def _patch_sam_in_worker():
    """Runs in every Ray worker (worker_process_setup_hook): the tiny SAM and the small grid."""
    import segment_anything

    from gaussdet.masks import sam as source

    def build(checkpoint=None):
        sam = tiny_sam()
        sam.load_state_dict(torch.load(checkpoint))
        return sam

    segment_anything.sam_model_registry["vit_b"] = build
    source.SETTINGS["points_per_side"] = 4


def test_sam_masks_on_a_ray_pool_equal_one_process(tmp_path, monkeypatch):
    """`gaussdet masks --source sam --ray`: each actor loads SAM once; the files are the
    ones a single process writes."""
    pytest.importorskip("torchvision", reason="segment-anything imports torchvision (the models stage installs it)")
    pytest.importorskip("segment_anything", reason="pip install 'gaussdet[sam]'")
    ray = pytest.importorskip("ray", reason="pip install 'gaussdet[ray]'")
    scene = tmp_path / "scene"
    write_scene(make_scene("tiny", seed=5), scene, progress=False)
    cams_file = scene / "cameras.json"
    cams_file.write_text(json.dumps(json.loads(cams_file.read_text())[:4]))
    ckpt = tmp_path / "tiny_sam.pth"
    torch.save(tiny_sam().state_dict(), ckpt)
    _patch_sam_in_worker()  # here too, for the one-process reference
    args = ["masks", str(scene), "--source", "sam", "--checkpoint", str(ckpt), "--model-type", "vit_b", "--device",
            "cpu"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    root = str(Path(__file__).resolve().parents[2])  # the workers import this module's hook
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"worker_process_setup_hook": _patch_sam_in_worker,
                          "env_vars": {"PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}})
    try:
        assert main([*args, "--out", str(tmp_path / "ray"), "--ray", "local", "--workers", "2"]) == 0
    finally:
        ray.shutdown()
    one = sorted((tmp_path / "one").glob("*_s.npy"))
    assert len(one) == 4
    for p in one:
        np.testing.assert_array_equal(np.load(p), np.load(tmp_path / "ray" / p.name))


def test_fast_encoder_equals_segment_anything_encoder():
    """image_embedding (fused attention, relative positions as its mask) gives what
    ImageEncoderViT.forward gives: a windowed and a global block, relative positions
    random (they start at zero), a non-square image padded as SamPredictor pads it."""
    pytest.importorskip("torchvision", reason="segment-anything imports torchvision (the models stage installs it)")
    pytest.importorskip("segment_anything", reason="pip install 'gaussdet[sam]'")
    from segment_anything import SamPredictor
    from segment_anything.build_sam import _build_sam

    from gaussdet.masks.sam_encoder import image_embedding, set_image

    torch.manual_seed(0)
    sam = _build_sam(encoder_embed_dim=32, encoder_depth=2, encoder_num_heads=2, encoder_global_attn_indexes=[1]).eval()
    with torch.no_grad():
        for blk in sam.image_encoder.blocks:
            blk.attn.rel_pos_h.normal_(0, 1.0)
            blk.attn.rel_pos_w.normal_(0, 1.0)
    assert sam.image_encoder.blocks[0].window_size > 0 and sam.image_encoder.blocks[1].window_size == 0
    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    ref, ours = SamPredictor(sam), SamPredictor(sam)
    ref.set_image(img)
    set_image(ours, img)
    assert (ours.original_size, ours.input_size) == (ref.original_size, ref.input_size) and ours.is_image_set
    scale = ref.features.abs().max().item()
    torch.testing.assert_close(ours.features, ref.features, atol=1e-5 * scale, rtol=0)
    x = torch.randn(1, 3, 1024, 1024, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(image_embedding(sam.image_encoder, x), sam.image_encoder(x), atol=1e-5 * scale,
                                   rtol=0)


@pytest.mark.parametrize("size", [(728, 986), (986, 728), (120, 160), (1024, 1024)])
def test_one_mask_upscaler_equals_postprocess_masks(size):
    """The per-mask upscaling reads only the low-res rows and columns the crop keeps, and
    gives Sam.postprocess_masks's numbers exactly."""
    pytest.importorskip("torchvision", reason="segment-anything imports torchvision (the models stage installs it)")
    pytest.importorskip("segment_anything", reason="pip install 'gaussdet[sam]'")
    from segment_anything.utils.transforms import ResizeLongestSide

    from gaussdet.masks.sam import _upscaler

    sam = _shaped_sam()
    input_size = ResizeLongestSide(1024).get_preprocess_shape(*size, 1024)
    low = torch.randn(3, 256, 256, generator=torch.Generator().manual_seed(3)) * 20
    ref = sam.postprocess_masks(low[:, None], input_size, size)[:, 0]
    up = _upscaler(sam.image_encoder.img_size, input_size, size)
    assert torch.equal(torch.stack([up(x) for x in low]), ref)
