"""View-dependent sentences carried from the views the detector saw to the view asked.

"The leftmost mug" names a different mug from every side. :meth:`Pipeline.view_answer`
answers it in an output view from the detections of the model views nearest it; when
those stand far off (a budget of few model views, a novel view), their leftmost mug is
not the output view's. The detections say which *rank* the sentence names, not only
which group: in each near view the referent is the candidate it voted for, and its place
among the candidates ordered left to right (or right to left, whichever is nearer an
end; near to far for "front", "nearest", "behind": ``referring.viewer_axis``) is what
carries to another view. Candidates are the groups of the sentence's head category (the
referring prior's gate) that a view sees, each placed where its Gaussians of that
category stand (the pipeline's ``_category_centres``). The words choose only the axis;
the rank is learnt from where the detector put its box. Beyond the paper.
"""

from __future__ import annotations

import numpy as np


def transfer_votes(votes: np.ndarray, near: list[tuple[np.ndarray, np.ndarray]],
                   out: tuple[np.ndarray, np.ndarray], min_share: float = 0.5) -> np.ndarray:
    """Each near view's sentence votes moved onto the output view's candidate of the same rank.

    Args:
        votes: [M, G, 1 + C] significance-weighted label counts of M near views (column
            0 background, 1 the sentence).
        near: per near view, (candidate groups [P] it sees, their order key [P]: image x or
            depth, :func:`view_order`).
        out: (candidate groups [Q] the output view sees, their order key [Q]).
        min_share: a near view names a referent only where its top candidate's votes are
            at least this share for the sentence; other views are left as they are.
    Returns:
        [M, G, 1 + C]: a copy; in each view that names a referent at rank r from one end,
        the candidates' rows are replaced: the output view's candidate at rank i from that
        end takes the near view's row of its candidate at rank i, every other candidate
        (of either view) only background votes of its own mass. Non-candidates unchanged.
    """
    new = votes.copy()
    oc, ox = out
    if len(oc) < 2:
        return new
    out_order = oc[np.argsort(ox, kind="stable")]
    for m, (cands, xs) in enumerate(near):
        if len(cands) < 2:
            continue
        row = votes[m, cands]  # [P, 1 + C]
        tot = row.sum(1)
        share = np.divide(row[:, 1], tot, out=np.zeros_like(tot), where=tot > 0)
        top = int(np.argmax(share))
        if share[top] < min_share:
            continue
        order = cands[np.argsort(xs, kind="stable")]
        rank = int(np.nonzero(order == cands[top])[0][0])
        from_left = rank <= len(order) - 1 - rank
        src, dst = (order, out_order) if from_left else (order[::-1], out_order[::-1])
        touched = np.union1d(cands, oc)
        new[m, touched, 0] = votes[m, touched].sum(1)  # background only, each its own mass
        new[m, touched, 1:] = 0.0
        k = min(len(src), len(dst))
        new[m, dst[:k]] = votes[m, src[:k]]  # from the unchanged input
    return new


def view_order(cam, points: np.ndarray, axis: str) -> np.ndarray:
    """[P] the key ``points`` [P, 3] are ranked by in ``cam``: image x (``"x"``, pinhole) or
    distance along the viewing direction (``"depth"``)."""
    if axis == "depth":
        return points @ cam.viewmat[2, :3] + cam.viewmat[2, 3]
    uv, _ = cam.project(points)
    return uv[:, 0]


def group_centres(means: np.ndarray, group_ids: np.ndarray, G: int) -> np.ndarray:
    """[G, 3] mean position of each group's Gaussians (zeros for an empty group)."""
    ok = group_ids >= 0
    cnt = np.maximum(np.bincount(group_ids[ok], minlength=G), 1)[:, None]
    return np.stack([np.bincount(group_ids[ok], weights=means[ok, d], minlength=G) for d in range(3)], 1) / cnt
