
import numpy as np

from gaussdet.query import NeighborIndex, QueryConfig, score_query
from gaussdet.query.score import bilateral_filter, group_score, largest_objects


def test_group_score_norms():
    d = np.array([[0.5, 0.3, 0.2], [0.0, 0.0, 0.0], [0.1, 0.45, 0.45]])
    np.testing.assert_allclose(group_score(d, 1, "sum"), [0.3, 0, 0.45])
    np.testing.assert_allclose(group_score(d, 1, "max"), [0.6, 0, 1.0])


def test_score_pipeline_threshold_minmax_and_levels():
    levels = {"s": np.array([0, 0, 1, 1, -1]), "m": np.array([0, 0, 0, 1, -1])}
    dists = {"s": np.array([[0.0, 1.0], [0.4, 0.6]]), "m": np.array([[0.0, 1.0], [1.0, 0.0]])}
    r = score_query("q", levels, dists, 1, None, QueryConfig(score_norm="sum", bilateral=False))
    # mean over levels: [1, 1, 0.8, 0.3, 0] -> 0.3 < 0.5 is zeroed -> min-max over all (min 0): unchanged
    np.testing.assert_allclose(r.scores, [1, 1, 0.8, 0, 0], atol=1e-6)
    np.testing.assert_array_equal(r.selected, [True, True, True, False, False])
    # no group supports it: an empty answer that says why, not an error
    e = score_query("q", levels, {k: np.array([[1.0, 0.0], [0.7, 0.3]]) for k in levels}, 1, None, QueryConfig())
    assert e.empty and not e.scores.any() and e.reason == "nothing in this scene supports it; best group 0.43 < 0.95"
    assert r.reason is None and not r.empty
    # presence is some group's, at some level: an object that is its own group at level s but
    # part of a larger one at m averages 0.7 and is still here
    part = {"s": np.array([1.0, 0.0]), "m": np.array([0.4, 0.6])}
    here = score_query("q", levels, {k: np.stack([1 - v, v], 1) for k, v in part.items()}, 1, None, QueryConfig())
    assert here.best == 1.0 and not here.empty and here.scores.max() < 1.0 + 1e-6


def test_bilateral_filter_matches_dense_formula():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3))
    idx = NeighborIndex.build(x, 16)
    s = np.zeros(300)
    s[:40] = rng.uniform(0.5, 1, 40)
    out = bilateral_filter(s, idx, 0.4, 0.5)
    d2 = ((x[:, None] - x[idx.idx]) ** 2).sum(-1)
    w = np.exp(-d2 / (2 * 0.4**2) - (s[idx.idx] - s[:, None]) ** 2 / (2 * 0.5**2))
    ref = (w * s[idx.idx]).sum(1) / w.sum(1)
    np.testing.assert_allclose(out, ref, atol=1e-6)
    assert idx.idx[:, 0].tolist() == list(range(300))  # each row starts with the point itself


def test_largest_objects_keeps_the_parts_with_most_score():
    """#38: three blobs far apart (two selected groups of one sentence and a third); a
    sentence naming one object keeps the blob with the largest score sum, "two" keeps two."""
    rng = np.random.default_rng(1)
    blobs = [rng.normal(c, 0.05, size=(n, 3)) for c, n in (((0, 0, 0), 80), ((3, 0, 0), 60), ((0, 3, 0), 50))]
    x = np.concatenate(blobs)
    idx = NeighborIndex.build(x, 16)
    part = np.repeat([0, 1, 2], [80, 60, 50])
    s = np.select([part == 0, part == 1], [0.6, 1.0], 0.9)  # blob 1: fewer Gaussians, the most score
    sel = np.ones(len(x), bool)
    np.testing.assert_array_equal(largest_objects(sel, s, idx, 1), part == 1)
    np.testing.assert_array_equal(largest_objects(sel, s, idx, 2), part != 2)
    np.testing.assert_array_equal(largest_objects(sel, s, idx, 3), sel)
    # one object's Gaussians stay together; nothing selected stays nothing
    assert largest_objects(part == 0, s, idx, 1).sum() == 80
    assert not largest_objects(np.zeros(len(x), bool), s, idx, 1).any()
    # through score_query: two groups, far apart, both pass the threshold
    levels = {"s": part.astype(np.int64)}
    dists = {"s": np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]])}
    cfg = QueryConfig(bilateral=False)
    both = score_query("q", levels, dists, 1, idx, cfg)
    one = score_query("q", levels, dists, 1, idx, cfg, objects=1)
    assert both.selected.sum() == 140 and one.selected.sum() == 80  # equal scores: the larger part
