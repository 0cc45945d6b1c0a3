import json

import numpy as np
import pytest

from gaussdet.errors import GaussDetError
from gaussdet.eval import evaluate_lerf_ovs
from gaussdet.io.detections import read_coco, write_coco
from gaussdet.synth.check import detection_precision_recall, write_gt_predictions
from gaussdet.synth.scene import make_scene
from gaussdet.synth.sources import DetectorNoise, simulated_detections, simulated_masks, simulated_referring
from gaussdet.synth.write import write_scene


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_src")
    write_scene(make_scene("tiny", seed=2), out, progress=False)
    return out


def test_gt_render_scores_above_095_against_own_labels(scene_dir, tmp_path):
    pred = write_gt_predictions(scene_dir, tmp_path / "pred")
    assert evaluate_lerf_ovs(pred, scene_dir / "gt" / "lerf_ovs")["miou"] > 0.95


def test_simulated_detector_noise_knobs_and_coco_round_trip(scene_dir, tmp_path):
    cats = json.loads((scene_dir / "gt" / "scene.json").read_text())["object_categories"]
    clean = simulated_detections(scene_dir, cats, DetectorNoise(0.0, 0.0, 0.0, 0.0, 0.0), seed=0)
    pr = detection_precision_recall(scene_dir, clean)
    assert pr["precision"] == 1.0 and pr["recall"] == 1.0
    noisy = simulated_detections(scene_dir, cats, seed=0)
    pr = detection_precision_recall(scene_dir, noisy)
    assert 0.5 < pr["precision"] < 1.0 and 0.5 < pr["recall"] < 1.0  # visibly imperfect
    assert noisy.info["simulated"] is True
    write_coco(tmp_path / "d.json", noisy)
    back = read_coco(tmp_path / "d.json")
    assert back.prompts == cats and back.info["simulated"] is True
    for k, d in noisy.images.items():
        np.testing.assert_allclose(back.images[k].boxes, d.boxes, atol=2e-3)
        np.testing.assert_array_equal(back.images[k].labels, d.labels)
    again = simulated_detections(scene_dir, cats, seed=0)
    assert all(np.array_equal(again.images[k].boxes, d.boxes) for k, d in noisy.images.items())


def test_simulated_referring(scene_dir):
    gt = json.loads((scene_dir / "gt" / "scene.json").read_text())
    sents = sorted({e["sentence"] for e in gt["referring"]})
    perfect = simulated_referring(scene_dir, sents, p_correct=1.0, p_distractor=0.0, jitter=0.0)
    assert sum(len(d) for d in perfect.images.values()) > 0
    with pytest.raises(GaussDetError, match="only knows this scene's generated expressions"):
        simulated_referring(scene_dir, ["the purple elephant"])


def test_simulated_masks_layout(scene_dir, tmp_path):
    simulated_masks(scene_dir, tmp_path / "m", progress=False)
    files = sorted((tmp_path / "m").glob("*_s.npy"))
    assert len(files) == 12
    a = np.load(files[0])
    assert a.shape == (4, 96, 128) and a.dtype == np.float32 and a.min() == -1
    ranges = [np.unique(a[i][a[i] >= 0]) for i in range(4)]
    for lo, hi in zip(ranges[:-1], ranges[1:]):  # global ids: layer k follows layer k-1
        assert lo.max() < hi.min()
    assert len(ranges[1]) >= len(ranges[2]) >= len(ranges[3])  # s finer than m finer than l


def test_simulated_mask_detector_keeps_the_box_detectors_decisions(scene_dir, tmp_path):
    """Masks change the boxes (each is its mask's box), not what is detected; the masks
    cover their object and round-trip through a COCO file as RLE."""
    from gaussdet.synth.sources import MaskDetectorNoise, gt_instance_mask, load_gt, scene_cameras

    cats = list(load_gt(scene_dir)["object_categories"])
    boxes = simulated_detections(scene_dir, cats, seed=3)
    masks = simulated_detections(scene_dir, cats, seed=3, masks=MaskDetectorNoise())
    assert masks.info["detector"] == "simulated-masks" and masks.info["simulated"]
    n = 0
    for cam in scene_cameras(scene_dir):
        a, b = boxes.images[cam.name], masks.images[cam.name]
        assert len(a) == len(b) and (a.labels == b.labels).all() and np.allclose(a.scores, b.scores)
        assert b.masks is not None and len(b.masks) == len(b)
        inst = gt_instance_mask(scene_dir, cam)
        for i in range(len(b)):
            m = b.mask(i)
            ys, xs = np.nonzero(m)
            assert np.allclose(b.boxes[i], [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
            n += int((inst[m] >= 0).mean() > 0.5)
    assert n > 0.6 * sum(len(d) for d in masks.images.values())  # most masks lie on objects
    write_coco(tmp_path / "m.json", masks)
    back = read_coco(tmp_path / "m.json")
    cam = scene_cameras(scene_dir)[0].name
    assert back.images[cam].masks == masks.images[cam].masks and back.info["dropped_boxes"] == 0


def test_coco_masks_bad_ones_dropped_and_counted(tmp_path):
    from gaussdet.io.rle import encode

    m = np.zeros((4, 6), bool)
    m[1:3, 1:4] = True
    good = {"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 3, 2], "score": 0.9, "segmentation": encode(m)}
    poly = {**good, "id": 2, "segmentation": [[1, 1, 4, 1, 4, 3, 1, 3]]}
    bad = {**good, "id": 3, "segmentation": {"size": [9, 9], "counts": "0"}}
    d = {"images": [{"id": 1, "file_name": "a.png", "width": 6, "height": 4}], "categories": [{"id": 1, "name": "mug"}],
         "annotations": [good, poly, bad]}
    (tmp_path / "d.json").write_text(json.dumps(d))
    det = read_coco(tmp_path / "d.json")
    im = det.images["a"]
    assert len(im) == 2 and det.info["dropped_on_load"] == {"bad mask": 1}
    assert (im.mask(0) == m).all() and im.masks[1]["size"] == [4, 6]  # a polygon kept as RLE


def test_generalized_queries_are_absent_or_multi_and_seeded(scene_dir):
    from gaussdet.synth.generalized import generalized_queries
    from gaussdet.synth.sources import load_gt

    gt = load_gt(scene_dir)
    objs = gt["objects"]
    q = generalized_queries(objs, 2)
    assert q == gt["generalized"] == generalized_queries(objs, 2)  # written by synth, the same each time
    cats = {o["category"] for o in objs}
    for e in q:
        if e["kind"] == "absent-category":
            assert e["sentence"] not in cats and not e["instances"]
        elif e["kind"] == "absent-sentence":
            assert not e["instances"]
            colour, *rest = e["sentence"].split()[1:]
            cat = " ".join(rest)
            assert not any(o["category"] == cat and o["color"] == colour for o in objs)
        else:
            assert e["kind"] == "multi" and len(e["instances"]) >= 2
            assert len({objs[i]["category"] for i in e["instances"]}) == 1
    assert {e["kind"] for e in q} >= {"absent-category", "absent-sentence"}


def test_absent_prompts_get_false_boxes_mostly_on_lookalikes(scene_dir):
    from gaussdet.synth.sources import AbsentNoise, gt_instance_mask, scene_cameras, simulated_absent

    cams = scene_cameras(scene_dir)
    some = [0, 1]
    noise = AbsentNoise(category_boxes=2.0, lookalike=1.0, sentence=0.5)
    det = simulated_absent(scene_dir, ["pear", "the purple mug"], {"pear": some, "the purple mug": some},
                           {"pear": "category", "the purple mug": "sentence"}, noise, seed=1)
    n_cat = sum(int((d.labels == 0).sum()) for d in det.images.values())
    n_sent = sum(int((d.labels == 1).sum()) for d in det.images.values())
    assert n_cat > len(cams) and 0 < n_sent <= len(cams)  # ~2 an image; at most one a view, in a share of them
    for cam in cams:
        d, inst = det.images[cam.name], gt_instance_mask(scene_dir, cam)
        for b in d.boxes:  # every box on one of the similar objects (lookalike = 1)
            x0, y0, x1, y1 = b.astype(int)
            assert np.isin(inst[max(y0, 0):y1 + 1, max(x0, 0):x1 + 1], some).any()
    assert (np.concatenate([d.scores[d.labels == 0] for d in det.images.values()]) <= 0.45).all()  # low scores


def test_consistent_masks_cut_each_object_into_the_same_parts_in_every_view(scene_dir, tmp_path):
    import torch

    from gaussdet.io.gaussians import read_ply
    from gaussdet.io.scene import find_ply
    from gaussdet.render.view import render_label_map, scene_tensors
    from gaussdet.synth.sources import MaskNoise, _object_parts, scene_cameras

    g = read_ply(find_ply(scene_dir))
    ids = np.load(scene_dir / "gt" / "gaussians.npz")["instance_ids"]
    part = _object_parts(g.means, ids, seed=0)
    np.testing.assert_array_equal(part, _object_parts(g.means, ids, seed=0))  # fixed by the seed
    objects = np.unique(ids[ids >= 0])
    assert all(0 < (part[ids == o] == 1).mean() < 1 for o in objects)  # two parts each
    # each Gaussian's 3D part, rendered: label 2 * instance + part (structures last)
    pieces = torch.as_tensor(np.where(ids >= 0, 2 * ids + part, 2 * len(objects)))
    st, cams = scene_tensors(g), scene_cameras(scene_dir)
    best = {}
    for consistent in (True, False):
        out = tmp_path / str(consistent)
        simulated_masks(scene_dir, out, MaskNoise(consistent=consistent, drop=0.0, boundary=0), progress=False)
        ious = []
        for cam in cams:
            s_level = np.load(out / f"{cam.name}_s.npy")[1]
            rendered = render_label_map(st, cam, pieces, 2 * len(objects) + 1)[0].numpy()
            for lab in range(2 * len(objects)):
                region = rendered == lab
                if region.sum() < 30 or (rendered == lab ^ 1).sum() < 30:
                    continue
                under = s_level[region]
                m = s_level == np.bincount(under[under >= 0].astype(int)).argmax() if (under >= 0).any() else region & False
                ious.append((m & region).sum() / max((m | region).sum(), 1))
        best[consistent] = float(np.median(ious))
    # the s masks are the 3D parts seen from each view; a random line each view cuts across them
    assert best[True] > 0.95 and best[False] < 0.8


def test_simulated_masks_read_the_scenes_mask_noise_and_key_only_what_they_read(scene_dir, tmp_path):
    import shutil

    from gaussdet.sources import simulated_masks_key
    from gaussdet.store import Fingerprints
    from gaussdet.utils.atomic import write_json

    sd = tmp_path / "scene"
    shutil.copytree(scene_dir, sd)
    fp = Fingerprints(tmp_path / "fp.json")
    key = simulated_masks_key(sd, fp)
    p = sd / "gt" / "scene.json"
    gt = json.loads(p.read_text())
    write_json(p, {**gt, "detector_noise": {"miss_rate": 0.5}, "errors": {"misread": 0.9}})
    assert simulated_masks_key(sd, fp) == key  # the detectors' noise: the same masks
    write_json(p, {**gt, "mask_noise": {"consistent": True, "over_segment": 1.0}})
    assert simulated_masks_key(sd, fp) != key
    simulated_masks(sd, tmp_path / "m", progress=False, frames=["frame_00001"])
    assert json.loads((tmp_path / "m" / "simulated.json").read_text())["noise"]["over_segment"] == 1.0
    write_json(p, {**gt, "mask_noise": {"bogus": 1}})
    with pytest.raises(GaussDetError, match="mask_noise"):
        simulated_masks(sd, tmp_path / "m2", progress=False, frames=["frame_00001"])


def test_surface_cells_break_the_table_floor_and_walls_at_s_and_m_only(scene_dir, tmp_path):
    from gaussdet.synth.sources import MaskNoise

    counts, large = {}, {}
    for cell in (0.0, 0.25):
        out = tmp_path / str(cell)
        simulated_masks(scene_dir, out, MaskNoise(drop=0.0, surface_cell=cell), progress=False,
                        frames=["frame_00001", "frame_00005"])
        segs = [np.load(f) for f in sorted(out.glob("*_s.npy"))]
        counts[cell] = [[len(np.unique(a[i][a[i] >= 0])) for i in range(4)] for a in segs]
        large[cell] = [a[3] for a in segs]
    for whole, cut in zip(counts[0.0], counts[0.25]):
        assert cut[2] > whole[2] and cut[1] > whole[1]  # more pieces at m and s
    for a, b in zip(large[0.0], large[0.25]):  # l: each surface whole, as before
        assert len(np.unique(a)) == len(np.unique(b)) and ((a >= 0) == (b >= 0)).mean() > 0.99
