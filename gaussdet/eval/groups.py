"""Instance groups against ground-truth instances, without the evaluators.

A regression in grouping or in group repair shows here before it shows in any mIoU:

* **object-group purity**: for each group whose majority is an object, the share of its
  Gaussians from that object (median over those groups);
* **best-match IoU**: for each object, the largest IoU (as Gaussian sets) with any one
  group (mean over objects).
"""

from __future__ import annotations

import numpy as np


def group_quality(group_ids: np.ndarray, instance_ids: np.ndarray, objects: list[int] | None = None) -> dict:
    """Purity and best-match IoU of ``group_ids`` [N] (-1 = no group) against
    ``instance_ids`` [N] (-1 = not an object); ``objects``: the instances to score
    (default: every id >= 0 present). Returns groups, object_groups,
    median_object_group_purity (None when no group's majority is an object),
    mean_object_best_match_iou."""
    g = np.asarray(group_ids, np.int64).reshape(-1)
    inst = np.asarray(instance_ids, np.int64).reshape(-1)
    if g.shape != inst.shape:
        raise ValueError(f"group ids [{len(g)}] and instance ids [{len(inst)}] must cover the same Gaussians")
    objects = sorted(int(o) for o in np.unique(inst[inst >= 0])) if objects is None else list(objects)
    G = int(g.max()) + 1 if len(g) and g.max() >= 0 else 0
    sizes = np.bincount(g[g >= 0], minlength=G)
    pairs = g >= 0
    # contingency of (group, instance) over the grouped Gaussians; instance -1 kept as its own row
    key, counts = np.unique(np.stack([g[pairs], inst[pairs]], 1), axis=0, return_counts=True)
    purity = []
    for grp in range(G):
        rows = key[:, 0] == grp
        if rows.any():
            c, who = counts[rows], key[rows, 1]
            if who[c.argmax()] >= 0:
                purity.append(c.max() / c.sum())
    best = []
    for o in objects:
        m = int((inst == o).sum())
        rows = key[:, 1] == o
        if not rows.any() or m == 0:
            best.append(0.0)
            continue
        inter, grp = counts[rows], key[rows, 0]
        best.append(float((inter / (m + sizes[grp] - inter)).max()))
    return {"groups": G, "object_groups": len(purity),
            "median_object_group_purity": round(float(np.median(purity)), 3) if purity else None,  # no object group
            "mean_object_best_match_iou": round(float(np.mean(best)), 3) if best else 0.0}
