import numpy as np

from gaussdet.masks.langsplat import write_mask_file
from gaussdet.masks.sam import (dedupe_levels, first_filters, levels_from_multimask, mask_boxes, masks_update,
                                stability_score)


def square(h, w, y0, y1, x0, x1):
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_masks_update_overlap_and_containment():
    a = square(40, 40, 0, 20, 0, 20)
    a2 = square(40, 40, 0, 20, 0, 19)  # IoU 0.95 with a
    inner = square(40, 40, 2, 8, 2, 8)  # contained in a
    other = square(40, 40, 25, 35, 25, 35)
    masks = np.stack([a, a2, inner, other])
    keep = masks_update(masks, np.array([0.9, 0.8, 0.85, 0.75]))
    assert keep.tolist() == [0, 3]  # a2 overlaps a (lower score); inner is contained in a
    # everything below the score threshold: the top 3 are kept
    assert len(masks_update(masks, np.array([0.1, 0.2, 0.3, 0.4]))) == 3


def test_multimask_levels_and_layout(tmp_path):
    h = w = 40
    s = [square(h, w, 5, 15, 5, 15), square(h, w, 22, 34, 22, 34)]  # >= 100 px each
    m = [square(h, w, 5, 20, 5, 20), square(h, w, 20, 35, 20, 35)]
    l = [square(h, w, 0, 40, 0, 40), square(h, w, 0, 40, 0, 40)]
    masks = np.stack([np.stack([s[i], m[i], l[i]]) for i in range(2)])  # [P=2, 3, H, W]
    logits = np.where(masks, 5.0, -5.0)
    assert (stability_score(logits) == 1).all()
    layers = levels_from_multimask(masks, np.full((2, 3), 0.9), logits)
    assert [len(x) for x in layers] == [5, 2, 2, 1]  # the two whole-image masks are one after NMS
    write_mask_file(tmp_path / "f_s.npy", layers, (h, w))
    a = np.load(tmp_path / "f_s.npy")
    assert a.shape == (4, h, w) and a[1].max() < a[2][a[2] >= 0].min() and a[3].max() == 9  # ids 0-4, 5-6, 7-8, 9


def test_masks_held_elsewhere_dedupe_as_masks_at_hand():
    """The generator keeps a passing mask's low-res logits and its box, and makes the
    bitmap only for masks that survive box NMS: the layers are the ones the bitmaps give,
    and only survivors are asked for."""
    rng = np.random.default_rng(0)
    h = w = 48
    kept, held, asked = [], [], []
    for level in range(3):
        corners = [(*sorted(rng.integers(0, h, 2) + [0, 12]), *sorted(rng.integers(0, w, 2) + [0, 12]))
                   for _ in range(30)]
        masks = np.stack([square(h, w, *c) for c in corners])
        iou, stab = rng.uniform(0.7, 1.0, 30).astype(np.float32), rng.uniform(0.85, 1.0, 30).astype(np.float32)
        ok = first_filters(None, iou, stab, area=masks.reshape(30, -1).sum(1))
        assert (ok == first_filters(masks, iou, stab)).all()
        masks, iou, stab = masks[ok], iou[ok], stab[ok]
        kept.append((masks, iou, stab))

        def take(keep, masks=masks):
            asked.extend(keep.tolist())
            return masks[keep]

        held.append((take, iou, stab, mask_boxes(masks)))
    ref, ours = dedupe_levels(kept), dedupe_levels(held)
    assert [len(x) for x in ours] == [len(x) for x in ref] and sum(len(x) for x in ref[1:]) >= 10
    assert all((a == b).all() for la, lb in zip(ours, ref) for a, b in zip(la, lb))
    assert len(asked) < sum(len(k[1]) for k in kept)  # NMS dropped some before any bitmap was made


def test_sam_import_error_names_what_is_missing():
    from gaussdet.masks.sam import sam_import_error

    e = ModuleNotFoundError("No module named 'torchvision'", name="torchvision")
    assert "needs torchvision" in sam_import_error(e) and "install matrix" in sam_import_error(e)
    e = ModuleNotFoundError("No module named 'segment_anything'", name="segment_anything")
    assert "pip install 'gaussdet[sam]'" in sam_import_error(e)


def _masks_update_loop(masks, scores, iou_thr=0.8, score_thr=0.7, inner_thr=0.5):
    """The pair-by-pair formulation (LaGa / LangSplat), kept as the reference."""
    n = len(masks)
    order = np.argsort(-scores, kind="stable")
    flat = masks[order].reshape(n, -1).astype(np.float32)
    area = flat.sum(1)
    inter = flat @ flat.T
    iou = inter / np.maximum(area[:, None] + area[None, :] - inter, 1)
    ratio = inter / np.maximum(area[:, None], 1)
    keep = np.ones(n, bool)
    for i in range(n):
        for j in range(i):
            if iou[i, j] > iou_thr or (ratio[i, j] >= 0.85 and ratio[j, i] < inner_thr) or \
                    (ratio[j, i] >= 0.85 and ratio[i, j] < inner_thr):
                keep[i] = False
    keep &= scores[order] >= score_thr
    if not keep.any():
        keep[: min(3, n)] = True
    return np.sort(order[keep])


def test_vectorised_masks_update_equals_the_pairwise_loop():
    rng = np.random.default_rng(0)
    for trial in range(20):
        n = int(rng.integers(1, 40))
        masks = np.zeros((n, 32, 32), bool)
        for i in range(n):  # rectangles of many sizes: overlaps, containments, duplicates
            y0, x0 = rng.integers(0, 28, 2)
            masks[i, y0 : y0 + rng.integers(2, 32), x0 : x0 + rng.integers(2, 32)] = True
        if n > 3:
            masks[1] = masks[0]
        scores = rng.uniform(0.5, 1.0, n)
        np.testing.assert_array_equal(masks_update(masks, scores), _masks_update_loop(masks, scores))
