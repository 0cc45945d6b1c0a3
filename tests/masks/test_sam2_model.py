"""SAM 2 through transformers (second CI stage: SAM 2's image processor needs torchvision).

A tiny Sam2Model is built from its configuration (a five-block 8-d Hiera on 128 px;
the real prompt encoder and mask decoder) with random weights shaped as the SAM tests
shape theirs: the IoU head predicts 0.9 and the mask logits are scaled up (stable masks).
"""

import json

import numpy as np
import pytest
import torch

from gaussdet.cli import main
from gaussdet.io.scene import open_scene
from gaussdet.masks import load_masks
from gaussdet.masks import sam as sam_source
from gaussdet.masks.sam2 import _point_grid, sam2_segmenter
from tests.helpers import tiny_synth_scene

pytestmark = pytest.mark.models


def tiny_sam2():
    transformers = pytest.importorskip("transformers")
    pytest.importorskip("torchvision", reason="SAM 2's image processor needs torchvision (the models stage has it)")
    cfg = transformers.Sam2Config(
        vision_config=dict(backbone_config=dict(
            model_type="sam2_hiera_det_model", image_size=[128, 128], hidden_size=8, num_attention_heads=1,
            blocks_per_stage=[1, 1, 2, 1], embed_dim_per_stage=[8, 16, 32, 64],
            num_attention_heads_per_stage=[1, 1, 1, 1], window_size_per_stage=[4, 4, 2, 2],
            global_attention_blocks=[3], window_positional_embedding_background_size=[2, 2]),
            backbone_channel_list=[64, 32, 16, 8], backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]],
            fpn_hidden_size=32),
        prompt_encoder_config=dict(hidden_size=32, image_size=128, patch_size=16),
        mask_decoder_config=dict(hidden_size=32, mlp_dim=32, num_attention_heads=2, iou_head_hidden_dim=32))
    torch.manual_seed(0)
    model = transformers.Sam2Model(cfg).eval()
    with torch.no_grad():
        head = model.mask_decoder.iou_prediction_head.proj_out
        head.weight.zero_()
        head.bias.fill_(2.2)  # through SAM 2's sigmoid: predicted IoU 0.9 for every mask (LaGa's threshold: 0.7)
        for mlp in model.mask_decoder.output_hypernetworks_mlps:
            mlp.proj_out.weight.mul_(1e6)  # large logits (random ones are ~1e-4): stable masks
        model.shared_image_embedding.positional_embedding.mul_(8.0)  # masks depend on where the point is
    proc = transformers.Sam2Processor(image_processor=transformers.Sam2ImageProcessor(
        size={"height": 128, "width": 128}, mask_size={"height": 32, "width": 32}))
    return model, proc


def saved(model, proc, path):
    """``model`` and ``proc`` saved to ``path`` by save_pretrained (what --checkpoint reads)."""
    model.save_pretrained(path)
    proc.save_pretrained(path)
    return path


def test_point_grid_is_sams():
    amg = pytest.importorskip("segment_anything.utils.amg", reason="pip install 'gaussdet[sam]'")
    np.testing.assert_allclose(_point_grid(5), amg.build_point_grid(5))


def test_sam2_generator_keeps_what_the_model_predicts_at_each_grid_point():
    """With every filter open, each level holds one mask a grid point, and each is the
    mask transformers' own path (processor with the image and the point, Sam2Model on the
    pixels, post_process_masks) gives for that point and level: points, embeddings and
    upscaling are wired as SAM 2's processor means them."""
    model, proc = tiny_sam2()
    img = np.random.default_rng(0).integers(0, 255, (60, 90, 3), dtype=np.uint8)  # not square
    st = dict(sam_source.SETTINGS, points_per_side=3, pred_iou_thresh=-10.0, stability_score_thresh=-1.0,
              box_nms_thresh=1.0, min_mask_region_area=0)
    up = dict(sam_source.UPDATE, iou_thr=1.0, score_thr=-10.0, inner_thr=0.0)
    layers, shape = sam2_segmenter(model_obj=model, processor=proc, settings=st, update=up)(img)
    assert shape == (60, 90) and [len(x) for x in layers] == [27, 9, 9, 9]
    points = _point_grid(3) * np.array([90, 60])
    for k in range(3):
        want = []
        for p in points:
            inputs = proc(images=img, input_points=[[[p.tolist()]]], return_tensors="pt")
            with torch.no_grad():
                out = model(**inputs, multimask_output=True)
            want.append(proc.post_process_masks(out.pred_masks, inputs["original_sizes"])[0][0, k].numpy())
        assert len({m.tobytes() for m in want}) > 1  # the point decides the mask (the check is not vacuous)
        for m in layers[k + 1]:
            best = max((m & w).sum() / max((m | w).sum(), 1) for w in want)
            assert best >= 0.99


@pytest.mark.parametrize("nms", [0.99, 1.0])
def test_sam2_generator_holds_low_resolution_masks_and_keeps_the_same_masks(nms):
    """The generator scores a mask only when its predicted IoU passes and holds only its
    low-resolution logits until box NMS: the same layers, bit for bit, as the processor's
    batch upscaling with every bitmap held (``reference``), with a stability filter that
    drops most masks and, at 0.99, box NMS that drops most of the rest."""
    model, proc = tiny_sam2()
    img = np.random.default_rng(1).integers(0, 255, (75, 101, 3), dtype=np.uint8)
    st = dict(sam_source.SETTINGS, points_per_side=6, pred_iou_thresh=0.5, stability_score_thresh=0.9,
              box_nms_thresh=nms, min_mask_region_area=0)
    up = dict(sam_source.UPDATE, iou_thr=1.0, score_thr=-10.0, inner_thr=0.0)
    fast, shape = sam2_segmenter(model_obj=model, processor=proc, settings=st, update=up)(img)
    ref, _ = sam2_segmenter(model_obj=model, processor=proc, settings=st, update=up, reference=True)(img)
    assert shape == (75, 101) and [len(x) for x in fast] == [len(x) for x in ref]
    assert all(np.array_equal(a, b) for la, lb in zip(fast, ref) for a, b in zip(la, lb))
    opened = dict(st, stability_score_thresh=-1.0, box_nms_thresh=1.0)
    everything, _ = sam2_segmenter(model_obj=model, processor=proc, settings=opened, update=up)(img)
    assert 3 <= len(fast[0]) < len(everything[0]) == 108  # kept and dropped masks: the check is not vacuous


def test_sam2_masks_through_a_run(tmp_path, monkeypatch):
    """#40: `gaussdet run SCENE --mask-source sam2 --checkpoint FOLDER` (a tiny SAM 2 saved
    by save_pretrained, loaded by the real loading code) writes a LangSplat mask file for
    every view, trains the instance features on them and writes the usual OUT layout.
    Grouping is k-means: random masks hold no instances for HDBSCAN to find."""
    path = saved(*tiny_sam2(), tmp_path / "sam2")
    sc, gt, _ = tiny_synth_scene(tmp_path, seed=3)
    out = tmp_path / "out"
    monkeypatch.setitem(sam_source.SETTINGS, "points_per_side", 4)  # a 4x4 grid: seconds, not minutes
    assert main(["run", str(sc), "--out", str(out), "--labels", ";".join(gt["object_categories"][:2]),
                 "--mask-source", "sam2", "--checkpoint", str(path), "--detector", "simulated",
                 "--iterations", "20", "--grouping", "kmeans", "--output-views", gt["eval_frames"][0]]) == 0
    cams = open_scene(sc).cameras
    masks = load_masks(out / "instance_masks", cams, max_side=None)
    assert sorted(p.name for p in (out / "instance_masks").glob("*_s.npy")) == sorted(f"{c.name}_s.npy" for c in cams)
    assert masks is not None and json.loads((out / "run.json").read_text())["masks"]["source"] == "sam2"
    assert (out / "scores").is_dir() and (out / "masks" / gt["eval_frames"][0]).is_dir()
