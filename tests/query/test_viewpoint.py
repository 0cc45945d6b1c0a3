"""A view-dependent sentence's votes carried from the near views to the view asked, by rank."""

import numpy as np

from gaussdet.io.cameras import Camera
from gaussdet.query.referring import viewer_axis
from gaussdet.query.viewpoint import group_centres, transfer_votes, view_order


def _votes(rows):
    """[1, G, 2] votes of one near view: (background, sentence) per group."""
    return np.asarray(rows, np.float64)[None]


def test_the_near_views_leftmost_becomes_the_output_views_leftmost():
    # groups 0, 1, 2 are the category's; 3 is something else. The near view sees them left to
    # right as 0, 1, 2 and names 0; the output view sees them as 2, 1, 0 (from the other side).
    votes = _votes([[1, 9], [8, 0], [6, 1], [3, 3]])
    near = [(np.array([0, 1, 2]), np.array([10.0, 50.0, 90.0]))]
    out = (np.array([0, 1, 2]), np.array([95.0, 40.0, 5.0]))
    new = transfer_votes(votes, near, out)
    assert np.array_equal(new[0, 2], [1, 9])  # the output view's leftmost takes the referent's row
    assert np.array_equal(new[0, 1], [8, 0])
    assert np.array_equal(new[0, 0], [6, 1])
    assert np.array_equal(new[0, 3], votes[0, 3])  # not a candidate: untouched


def test_a_rightmost_referent_is_counted_from_the_right():
    # three candidates near, two out: the rank from the right carries (the rightmost stays rightmost)
    votes = _votes([[5, 0], [5, 0], [0, 7]])
    near = [(np.array([0, 1, 2]), np.array([1.0, 2.0, 3.0]))]
    out = (np.array([0, 2]), np.array([9.0, 1.0]))
    new = transfer_votes(votes, near, out)
    assert np.array_equal(new[0, 0], [0, 7])  # rightmost in the output view
    assert np.array_equal(new[0, 2], [5, 0])  # takes the near view's second from the right
    assert np.array_equal(new[0, 1], [5, 0])  # candidate not in the output view: background only


def test_views_that_name_no_referent_or_too_few_candidates_are_left_alone():
    votes = np.concatenate([_votes([[5, 4], [5, 3]]), _votes([[1, 9], [9, 0]])])
    near = [(np.array([0, 1]), np.array([1.0, 2.0])),  # best share 4/9 < 0.5: names nothing
            (np.array([0]), np.array([1.0]))]  # one candidate: no rank
    out = (np.array([0, 1]), np.array([2.0, 1.0]))
    assert np.array_equal(transfer_votes(votes, near, out), votes)
    one = (np.array([1]), np.array([0.0]))
    full = [(np.array([0, 1]), np.array([1.0, 2.0]))] * 2
    assert np.array_equal(transfer_votes(votes, full, one), votes)  # the output view sees one: nothing to rank


def test_moved_votes_keep_each_groups_mass_and_the_input_is_not_changed():
    rng = np.random.default_rng(0)
    votes = rng.random((3, 6, 2)) * np.array([1.0, 0.1])
    votes[:, 4, 1] = 5.0  # group 4 named in every near view
    before = votes.copy()
    near = [(np.array([1, 2, 4]), rng.random(3)) for _ in range(3)]
    out = (np.array([1, 2, 4, 5]), rng.random(4))
    new = transfer_votes(votes, near, out)
    assert np.array_equal(votes, before)
    untouched = [0, 3]
    assert np.array_equal(new[:, untouched], votes[:, untouched])
    # the rows moved are the near view's rows, so the sentence's total over candidates is kept
    assert np.allclose(new[:, [1, 2, 4, 5], 1].sum(1), votes[:, [1, 2, 4], 1].sum(1))


def test_group_centres_and_the_view_orders():
    means = np.array([[0.0, 0, 5], [2, 0, 5], [-1, 0, 5], [9, 9, 9]])
    c = group_centres(means, np.array([0, 0, 1, -1]), 3)
    assert np.allclose(c, [[1, 0, 5], [-1, 0, 5], [0, 0, 0]])
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    cam = Camera("c", np.eye(4), K, 100, 100)
    assert np.allclose(view_order(cam, c[:2], "x"), [70.0, 30.0])
    assert np.allclose(view_order(cam, np.array([[0.0, 0, 2], [1, 1, 7]]), "depth"), [2.0, 7.0])


def test_which_order_a_sentence_ranks_by():
    assert viewer_axis("the leftmost mug") == "x" and viewer_axis("the cup on the Right") == "x"
    assert viewer_axis("the nearest chair") == "depth" and viewer_axis("the box in front") == "depth"
    assert viewer_axis("the red mug") is None
    assert viewer_axis("the leftmost of the nearest cups") is None  # both: no single order to carry


def test_a_budget_run_answers_leftmost_and_rightmost_in_views_the_detector_never_saw(tmp_path):
    """The small synthetic scene with its true instances as groups and 6 of 24 views for the
    (simulated) detector: each evaluation frame's "leftmost"/"rightmost" sentences, answered
    from the near model views, name the frame's own referent with the votes carried by rank,
    and mostly the wrong one without (the near views stand too far round the table)."""
    import json

    from gaussdet import DetectorConfig, MaskConfig, Pipeline, RunConfig, open_scene
    from gaussdet.eval.ablations import run_variants
    from gaussdet.eval.ref_lerf import evaluate_ref_lerf
    from gaussdet.grouping.build import GroupingConfig
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    sd = tmp_path / "scene"
    write_scene(make_scene("small", 0), sd, progress=False)
    gt = json.loads((sd / "gt" / "scene.json").read_text())
    sents = list(dict.fromkeys(e["sentence"] for e in gt["referring"] if e["kind"].startswith("viewpoint")))
    assert len(sents) >= 2
    inst = np.load(sd / "gt" / "gaussians.npz")["instance_ids"]
    np.save(tmp_path / "groups.npy", np.where(inst >= 0, inst, inst.max() + 1).astype(np.int32))
    cfg = RunConfig(labels=gt["object_categories"], queries=gt["object_categories"], referring=sents,
                    masks=MaskConfig(source="simulated"), detector=DetectorConfig(name="simulated"), model_views=6,
                    grouping=GroupingConfig(given=str(tmp_path / "groups.npy")))
    p = Pipeline(open_scene(sd), cfg, tmp_path / "out", progress=False, log=lambda *a: None)
    p.run(write_outputs=False)
    assert not set(gt["eval_frames"]) <= {c.name for c in p.model_scene.cameras}
    # the output view's candidates come from the same filters as a model view's
    cam = p.model_scene.cameras[2]
    for lv, vis in p.output_visibility(cam).items():
        assert np.array_equal(vis, p.vasd_stats()[lv].visibility[2])
    iou = {}
    for var in ("transfer", "gaussdet"):  # the defaults: no transfer
        run_variants(p, gt["eval_frames"], tmp_path / "ev", None, None, (var,))
        r = evaluate_ref_lerf(tmp_path / "ev" / var / "masks", sd / "gt" / "ref_lerf", frames=gt["eval_frames"])
        iou[var] = np.mean([i["iou"] for i in r["items"] if i["sentence"] in sents])
    assert iou["transfer"] > 0.9 and iou["gaussdet"] < 0.5, iou
