"""--refine-masks sam2 / sam3 through transformers (second CI stage: their processors need
torchvision): tiny random models saved to folders and loaded by the real loading code."""

import numpy as np
import pytest
import torch

from gaussdet.cli import main
from gaussdet.detect.refine import make_refiner
from gaussdet.io.detections import read_coco
from gaussdet.io.rle import decode
from tests.helpers import tiny_synth_scene
from tests.masks.test_sam2_model import saved, tiny_sam2

pytestmark = pytest.mark.models


def _boxes_and_image():
    img = np.random.default_rng(1).integers(0, 255, (60, 90, 3), dtype=np.uint8)
    return img, np.array([[5.0, 4.0, 40.0, 30.0], [50.0, 20.0, 88.0, 58.0]])


def test_sam2_refiner_from_a_folder_is_sam2_prompted_with_the_box(tmp_path):
    model, proc = tiny_sam2()
    ref = make_refiner("sam2", model=str(saved(model, proc, tmp_path / "sam2")))
    img, boxes = _boxes_and_image()
    masks = [decode(m, 60, 90) for m in ref.masks(img, boxes)]
    assert len(masks) == 2 and all(m.shape == (60, 90) for m in masks)
    assert not (masks[0] == masks[1]).all()  # the box decides the mask
    for b, m in zip(boxes, masks):  # transformers' own path, one box at a time
        inputs = proc(images=img, input_boxes=[[b.tolist()]], return_tensors="pt")
        with torch.no_grad():
            out = model(**inputs, multimask_output=False)
        want = proc.post_process_masks(out.pred_masks, inputs["original_sizes"])[0][0, 0].numpy()
        assert (m == want).mean() >= 0.999


def test_a_run_refines_with_sam2(tmp_path):
    """#40: `gaussdet run --refine-masks sam2 --refine-model FOLDER`: the sentences' boxes
    (the simulated referring detector's) become SAM 2 masks in the usual OUT layout."""
    path = saved(*tiny_sam2(), tmp_path / "sam2")
    sc, gt, ids = tiny_synth_scene(tmp_path, seed=3)
    out = tmp_path / "out"
    assert main(["run", str(sc), "--out", str(out), "--labels", ";".join(gt["object_categories"]),
                 "--referring", gt["referring"][0]["sentence"], "--groups", str(ids), "--detector", "simulated",
                 "--refine-masks", "sam2", "--refine-model", str(path), "--model-views", "3",
                 "--output-views", gt["eval_frames"][0]]) == 0
    refined = read_coco(out / "detections" / "referring_refined.json")
    assert refined.info["refined_masks"]["refiner"] == "sam2"
    assert all(m is not None for d in refined.images.values() for m in (d.masks or []))
    assert (out / "scores").is_dir() and (out / "masks" / gt["eval_frames"][0]).is_dir()


def tiny_sam3_tracker():
    """SAM 3's tracker with every part shrunk (the ViT of tests/detect/tiny_models.tiny_sam3)."""
    transformers = pytest.importorskip("transformers")
    pytest.importorskip("torchvision", reason="SAM 3's image processor needs torchvision (the models stage has it)")
    torch.manual_seed(0)
    cfg = transformers.Sam3TrackerConfig(
        vision_config=dict(backbone_config=dict(model_type="sam3_vit_model", hidden_size=32, num_hidden_layers=2,
                                                image_size=112, patch_size=14, window_size=4, global_attn_indexes=[1],
                                                pretrain_image_size=56, num_attention_heads=2, intermediate_size=37),
                           fpn_hidden_size=32, backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]]),
        prompt_encoder_config=dict(hidden_size=32, image_size=112, patch_size=14),
        mask_decoder_config=dict(hidden_size=32, mlp_dim=32, num_attention_heads=2, iou_head_hidden_dim=32))
    model = transformers.Sam3TrackerModel(cfg).eval()
    proc = transformers.Sam3TrackerProcessor(image_processor=transformers.Sam2ImageProcessor(
        size={"height": 112, "width": 112}, mask_size={"height": 32, "width": 32}))
    return model, proc


def test_sam3_tracker_refiner_from_a_folder(tmp_path):
    model, proc = tiny_sam3_tracker()
    ref = make_refiner("sam3", model=str(saved(model, proc, tmp_path / "sam3")))
    img, boxes = _boxes_and_image()
    masks = ref.masks(img, boxes)
    assert len(masks) == 2 and all(m["size"] == [60, 90] for m in masks)
    b = boxes[0]
    inputs = proc(images=img, input_boxes=[[b.tolist()]], return_tensors="pt")
    with torch.no_grad():
        out = model(**inputs, multimask_output=False)
    want = proc.post_process_masks(out.pred_masks, inputs["original_sizes"])[0][0, 0].numpy()
    assert (decode(masks[0], 60, 90) == want).mean() >= 0.999
