import numpy as np
import pytest

from gaussdet.eval import group_quality


def _reference(ids, inst, objects):
    """The definition, one group and one object at a time."""
    G = int(ids.max()) + 1
    pur = []
    for g in range(G):
        u, c = np.unique(inst[ids == g], return_counts=True)
        if len(u) and u[c.argmax()] >= 0:
            pur.append(c.max() / c.sum())
    best = []
    sizes = np.bincount(ids[ids >= 0], minlength=G)
    for o in objects:
        m = inst == o
        gs, inter = np.unique(ids[m], return_counts=True)
        ok = gs >= 0
        best.append(float((inter[ok] / (m.sum() + sizes[gs[ok]] - inter[ok])).max()) if ok.any() else 0.0)
    return round(float(np.median(pur)), 3), round(float(np.mean(best)), 3)


def test_group_quality_matches_its_definition():
    rng = np.random.default_rng(0)
    inst = rng.integers(-1, 12, 5000)
    ids = np.where(rng.random(5000) < 0.8, inst + 1, rng.integers(-1, 20, 5000))  # mostly right, some noise
    q = group_quality(ids, inst)
    assert (q["median_object_group_purity"], q["mean_object_best_match_iou"]) == _reference(ids, inst, range(12))
    perfect = group_quality(np.where(inst >= 0, inst, 99), inst)
    assert perfect["median_object_group_purity"] == 1.0 and perfect["mean_object_best_match_iou"] == 1.0
    merged = group_quality(np.zeros_like(inst), inst)  # one group for everything
    assert merged["groups"] == 1 and merged["mean_object_best_match_iou"] < 0.15
    background = group_quality(np.zeros(3, np.int64), np.array([-1, -1, 4]))  # the one group is mostly background
    assert background["object_groups"] == 0 and background["median_object_group_purity"] is None
    with pytest.raises(ValueError, match="same Gaussians"):
        group_quality(ids[:10], inst)
