import numpy as np
import pytest
import torch

from gaussdet.errors import ConfigError
from gaussdet.io.cameras import Camera, intrinsics, look_at
from gaussdet.io.detections import Detections, ImageDetections
from gaussdet.io.gaussians import GaussianModel
from gaussdet.render import isolated_group_weights, scene_tensors
from gaussdet.render.view import camera_tensors
from gaussdet.vasd import VASDConfig, compute_view_stats, vasd_from_stats
from gaussdet.vasd.vasd import aggregate


def two_blobs(n=80, seed=0):
    """Group 0: a blob at x=-0.5; group 1: a blob at x=+0.5, a little behind."""
    rng = np.random.default_rng(seed)
    a = rng.normal([-0.5, 0, 0], 0.08, (n, 3))
    b = rng.normal([0.5, 0, 0.3], 0.08, (n, 3))
    means = np.concatenate([a, b])
    m = GaussianModel.from_activated(means, np.full((2 * n, 3), 0.05), np.tile([1, 0, 0, 0], (2 * n, 1)),
                                     np.full(2 * n, 0.9), rgb=np.full((2 * n, 3), 0.5))
    return m, np.repeat([0, 1], n)


def cams(k=5):
    return [Camera(f"v{i}", look_at([np.sin(a) * 3, -3 * np.cos(a), 0.5], [0, 0, 0]), intrinsics(40, 40, 32, 24), 64, 48)
            for i, a in enumerate(np.linspace(-0.4, 0.4, k))]


def detections_left_right(cameras, left_label=0, right_label=1):
    out = Detections(["mug", "bowl"])
    for c in cameras:
        out.images[c.name] = ImageDetections(np.array([[0, 0, 32, 48], [32, 0, 64, 48]], np.float32),
                                             np.array([left_label, right_label]), np.ones(2, np.float32), 64, 48)
    return out


def test_stats_follow_the_definitions():
    m, gids = two_blobs()
    st = scene_tensors(m)
    cs = cams(3)
    vs = compute_view_stats(st, cs, gids, "0", VASDConfig(), progress=False)
    vm, K = camera_tensors(cs[1])
    iso = isolated_group_weights(st.means, st.quats, st.scales, st.opacities, torch.as_tensor(gids), vm, K, 64, 48)
    m2 = iso.means2d.numpy()
    inside = (m2[:, 0] >= 0) & (m2[:, 0] < 64) & (m2[:, 1] >= 0) & (m2[:, 1] < 48)
    valid = (iso.max_weight.numpy() > 0.2) & inside & (m.opacities > 0.1)
    np.testing.assert_array_equal(vs.gid[1], np.nonzero(valid)[0])
    np.testing.assert_array_equal(vs.px[1], np.floor(m2[valid, 0]).astype(int))
    np.testing.assert_allclose(vs.visibility[1], [valid[gids == g].mean() for g in (0, 1)])


def test_vasd_votes_sbr_and_topk():
    m, gids = two_blobs()
    cs = cams(5)
    vs = compute_view_stats(scene_tensors(m), cs, gids, "0", progress=False)
    det = detections_left_right(cs)
    v = vasd_from_stats(vs, det)
    assert v.ensemble.shape == (2, 3)
    assert v.ensemble[0].argmax() == 1 and v.ensemble[1].argmax() == 2  # left blob -> mug, right -> bowl
    np.testing.assert_allclose(v.ensemble.sum(1), 1.0)
    # Background votes: only the left box -> the right group votes background.
    bg = Detections(["mug", "bowl"], {c.name: ImageDetections(np.array([[0, 0, 32, 48]], np.float32), np.array([0]),
                                                              np.ones(1, np.float32), 64, 48) for c in cs})
    v2 = vasd_from_stats(vs, bg)
    assert v2.ensemble[1, 0] > 0.9
    v3 = vasd_from_stats(vs, bg, VASDConfig(sbr=False))
    assert v3.ensemble[1].sum() == 0.0  # nothing but background: an empty distribution without SBR


def test_label_nms_votes_for_the_higher_scoring_of_two_labels_on_one_object():
    m, gids = two_blobs()
    cs = cams(5)
    vs = compute_view_stats(scene_tensors(m), cs, gids, "0", progress=False)
    # the left blob boxed as a mug (0.9) and, a little smaller, as a bowl (0.3): the bowl is painted on top
    det = Detections(["mug", "bowl"], {c.name: ImageDetections(np.array([[0, 0, 32, 48], [1, 1, 32, 48]], np.float32),
                                                               np.array([0, 1]), np.array([0.9, 0.3]), 64, 48)
                                       for c in cs})
    assert vasd_from_stats(vs, det).ensemble[0].argmax() == 2
    assert vasd_from_stats(vs, det, VASDConfig(label_nms=0.5)).ensemble[0].argmax() == 1
    assert VASDConfig(label_nms=0.5).paper().label_nms is None  # the paper paints every box
    with pytest.raises(ConfigError, match="label_nms"):
        VASDConfig(label_nms=0.0)


def test_aggregate_topk_ranks_views_by_visibility_and_clamps():
    votes = np.zeros((3, 1, 3))
    votes[0, 0] = [0, 1, 0]  # view 0: class a
    votes[1, 0] = [0, 0, 5]  # view 1: class b, most visible
    votes[2, 0] = [1, 0, 0]
    vis = np.array([[0.5], [0.9], [0.1]])
    out = aggregate(votes, vis, (1, 2, 120))
    np.testing.assert_allclose(out[0, 0], [0, 0, 1])  # top-1 = view 1
    np.testing.assert_allclose(out[1, 0], [0, 1 / 6, 5 / 6])  # top-2 = views 1 and 0
    np.testing.assert_allclose(out[2, 0], [1 / 7, 1 / 7, 5 / 7])  # K > |V| clamps to all views


def test_isolated_significance_ignores_occluders_occlusion_aware_does_not():
    m, gids = two_blobs()
    # put group 1 exactly behind group 0 for the centre camera
    m.means[gids == 1] = m.means[gids == 0] + [0, 0, 0.0]
    m.means[gids == 1, 1] += 1.0  # behind along the view direction (camera looks along +y)
    cs = [Camera("c", look_at([-0.5, -3, 0], [-0.5, 0, 0]), intrinsics(60, 60, 32, 24), 64, 48)]
    st = scene_tensors(m)
    iso = compute_view_stats(st, cs, gids, "0", VASDConfig().paper(), progress=False)
    occ = compute_view_stats(st, cs, gids, "0", VASDConfig(occlusion_aware=True), progress=False)
    alone = compute_view_stats(scene_tensors(m.subset(gids == 1)), cs, np.zeros(80, int), "0", VASDConfig().paper(),
                               progress=False)
    assert iso.visibility[0, 1] == pytest.approx(alone.visibility[0, 0])  # as if rendered alone
    assert iso.visibility[0, 1] > 0.1 and occ.visibility[0, 1] < iso.visibility[0, 1] / 2


def _dense_cloud(n=1500, seed=3):
    """Many overlapping Gaussians, so pixels saturate and the deep rows matter."""
    rng = np.random.default_rng(seed)
    means = rng.normal(0, 0.35, (n, 3))
    q = rng.normal(size=(n, 4))
    m = GaussianModel.from_activated(means, rng.uniform(0.02, 0.12, (n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True),
                                     rng.uniform(0.05, 0.99, n), rgb=rng.uniform(0, 1, (n, 3)))
    return m, rng


def test_occlusion_aware_significance_is_the_full_render_above_the_threshold():
    # Pixels stop once their transmittance falls to the threshold: the valid Gaussians and
    # their significances must be the plain render's, bit for bit.
    from gaussdet.render import rasterize
    m, rng = _dense_cloud()
    st = scene_tensors(m)
    cs = cams(3)
    vs = compute_view_stats(st, cs, rng.integers(0, 7, len(m.means)), "0", VASDConfig(), progress=False)
    for v, c in enumerate(cs):
        vm, K = camera_tensors(c)
        r = rasterize(st.means, st.quats, st.scales, st.opacities, None, vm, K, c.width, c.height)
        m2, sig = r.means2d.numpy(), r.max_weight.numpy()
        inside = (m2[:, 0] >= 0) & (m2[:, 0] < c.width) & (m2[:, 1] >= 0) & (m2[:, 1] < c.height)
        valid = (sig > 0.2) & inside & (m.opacities > 0.1) & (r.radii.numpy() > 0).all(1)
        assert 50 < valid.sum() < len(valid) / 2  # a test of something: many pass, many are hidden
        np.testing.assert_array_equal(vs.gid[v], np.nonzero(valid)[0])
        np.testing.assert_array_equal(vs.sig[v], sig[valid].astype(np.float32))


@pytest.mark.parametrize("occlusion_aware", [True, False])
def test_all_levels_at_once_equal_each_level_alone_and_share_a_render(monkeypatch, occlusion_aware):
    import gaussdet.vasd.stats as stats
    m, rng = _dense_cloud(600)
    st = scene_tensors(m)
    cs = cams(4)
    levels = {"s": rng.integers(-1, 9, len(m.means)), "m": rng.integers(0, 4, len(m.means))}
    cfg = VASDConfig(occlusion_aware=occlusion_aware)
    calls = []
    real = stats.isolated_group_weights
    monkeypatch.setattr(stats, "isolated_group_weights", lambda *a, **k: calls.append(1) or real(*a, **k))
    both = stats.compute_levels_view_stats(st, cs, levels, cfg, progress=False)
    assert len(calls) == len(cs) * (1 if occlusion_aware else len(levels))
    for lv, gids in levels.items():
        one = compute_view_stats(st, cs, gids, lv, cfg, progress=False)
        for a, b in zip(both[lv].gid + both[lv].sig + both[lv].px, one.gid + one.sig + one.px):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(both[lv].visibility, one.visibility)
        np.testing.assert_array_equal(both[lv].boxes, one.boxes)


def test_bbox_baseline_boxes_the_rendered_mask_not_the_strays():
    """#39: the "GaussDet + bbox" box of a group is its rendered mask's box; a few faint stray
    Gaussians of the group (three at the far right, opacity 0.35: valid votes, but under the
    mask's 0.5) stretch the footprint box over the image but enter no pixel of the rendered
    mask, so the baseline still matches the group to the detection on its blob."""
    from gaussdet.vasd.bbox import rendered_boxes
    from gaussdet.vasd.vasd import bbox_baseline

    m, gids = two_blobs()
    stray = GaussianModel.from_activated(np.array([[1.2, 0, -0.2], [1.3, 0, 0.1], [1.25, 0, -0.3]]),
                                         np.full((3, 3), 0.03), np.tile([1, 0, 0, 0], (3, 1)), np.full(3, 0.35),
                                         rgb=np.full((3, 3), 0.5))
    m = GaussianModel(*(np.concatenate([getattr(m, k), getattr(stray, k)]) for k in
                        ("means", "log_scales", "quats_raw", "opacity_logits", "sh")))
    gids = np.concatenate([gids, [0, 0, 0]])
    st, cs = scene_tensors(m), cams(3)
    vs = compute_view_stats(st, cs, gids, "0", VASDConfig(), progress=False)
    boxes = rendered_boxes(st, cs, gids)
    assert boxes.shape == (3, 2, 4)
    for v in range(3):
        assert boxes[v, 0, 2] <= 34 < vs.boxes[v, 0, 2]  # the mask ends at the blob; the footprint does not
        assert boxes[v, 1, 0] >= 30 and boxes[v, 1, 2] <= 64
    det = Detections(["mug", "bowl"])
    for c in cs:  # tight boxes on each blob
        det.images[c.name] = ImageDetections(boxes[int(c.name[1])].copy(), np.array([0, 1]),
                                             np.ones(2, np.float32), 64, 48)
    assert bbox_baseline(vs, det, boxes).ensemble[:, 1:].argmax(1).tolist() == [0, 1]
    empty = rendered_boxes(st, cs, np.full(len(gids), -1))
    assert empty.shape == (3, 0, 4)


def test_the_bbox_baseline_runs_from_rendered_masks_once_a_run(tmp_path, monkeypatch):
    """``gaussdet run --assign bbox`` on ground-truth groups selects the queried objects; the
    rendered-mask boxes are rendered once and kept in OUT, so a second variant on the same
    OUT (``bbox-overlap``) renders none."""
    from dataclasses import replace

    import gaussdet.pipeline.stages as stages
    from gaussdet.cli import main
    from gaussdet.pipeline import Pipeline
    from tests.helpers import tiny_synth_scene

    sc, gt, ids = tiny_synth_scene(tmp_path, seed=2)
    out = tmp_path / "out"
    labels = gt["object_categories"]
    assert main(["run", str(sc), "--out", str(out), "--groups", str(ids), "--mask-source", "simulated",
                 "--detector", "simulated", "--labels", ";".join(labels), "--assign", "bbox",
                 "--output-views", gt["eval_frames"][0]]) == 0
    assert sorted(p.name for p in (out / "vasd").glob("bbox_boxes_*.npz")) == ["bbox_boxes_0.npz"]
    inst = np.load(sc / "gt" / "gaussians.npz")["instance_ids"]
    pipe = Pipeline.open(out)
    obj = gt["objects"][0]
    sel = pipe.query(obj["category"]).gaussians
    assert sel[inst == obj["instance"]].mean() > 0.5
    calls = []
    real = stages.rendered_boxes
    monkeypatch.setattr(stages, "rendered_boxes", lambda *a, **k: calls.append(1))
    again = Pipeline(pipe.scene, replace(pipe.config, label_assignment="bbox-overlap"), out, progress=False,
                     record=False)  # a variant on the run, as eval.ablations answers it
    assert again.answer_queries(save_vasd=False)[obj["category"]].selected.any() and not calls
    # a damaged file is rendered again, not a crash
    (out / "vasd" / "bbox_boxes_0.npz").write_bytes(b"not an npz")
    monkeypatch.setattr(stages, "rendered_boxes", lambda *a, **k: calls.append(1) or real(*a, **k))
    third = Pipeline(pipe.scene, pipe.config, out, progress=False, record=False)
    r = third.answer_queries(save_vasd=False)[obj["category"]]
    assert r.selected[inst == obj["instance"]].mean() > 0.5 and calls == [1]
