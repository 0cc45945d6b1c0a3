"""Referring expressions for synthetic scenes, generated so each names exactly one object.

Kinds: attribute ("the red mug"), stacking ("the apple on top of the blue book",
"the book under the apple"), viewpoint ("the leftmost bottle", from the frame's
camera), size ("the large bowl") and plain category when it is unique in the scene.
"""

from __future__ import annotations

import numpy as np

VISIBLE_PIXELS = 150


def _name(o) -> str:
    return o.category


def referring_expressions(scene, masks: dict[str, np.ndarray], frames: list[str]) -> list[dict]:
    objs = scene.objects
    by_cat: dict[str, list] = {}
    for o in objs:
        by_cat.setdefault(o.category, []).append(o)
    on_top = {o.support: o for o in objs if o.support is not None}
    out = []
    for f in frames:
        m = masks[f]
        cam = next(c for c in scene.cameras if c.name == f)
        visible = [o for o in objs if (m == o.instance).sum() >= VISIBLE_PIXELS]
        for o in visible:
            same = by_cat[o.category]
            sents = []
            if len(same) == 1:
                sents.append(("category", f"the {o.category}"))
            if sum(p.color == o.color for p in same) == 1 and o.color != "multi":
                sents.append(("attribute", f"the {o.color} {o.category}"))
            if len(same) > 1 and sum(p.size == o.size for p in same) == 1:
                sents.append(("size", f"the {o.size} {o.category}" if o.size == "large" else f"the smaller {o.category}"))
            if o.support is not None:
                s = objs[o.support]
                ref = f"{s.color} {s.category}" if s.color != "multi" else s.category
                sents.append(("stacking", f"the {o.category} on top of the {ref}"))
            if o.instance in on_top:
                t = on_top[o.instance]
                sents.append(("stacking", f"the {o.category} under the {t.category}"))
            vis_same = [p for p in visible if p.category == o.category]
            if len(vis_same) >= 2:
                xs = {p.instance: _project_x(cam, p.position) for p in vis_same}
                order = sorted(xs, key=xs.get)
                if order[0] == o.instance:
                    sents.append(("viewpoint-left", f"the leftmost {o.category}"))
                elif order[-1] == o.instance:
                    sents.append(("viewpoint-right", f"the rightmost {o.category}"))
            for kind, s in sents:
                out.append({"frame": f, "instance": o.instance, "category": o.category, "sentence": s, "kind": kind})
    return out


def referent(entry: dict, scene_objects: list[dict], visible: dict[int, int], cam) -> int | None:
    """The instance a sentence names in a given view: fixed for most kinds; for
    viewpoint sentences, the leftmost/rightmost visible object of the category there."""
    kind = entry["kind"]
    if not kind.startswith("viewpoint"):
        return entry["instance"]
    cands = [o for o in scene_objects if o["category"] == entry["category"] and visible.get(o["instance"], 0) >= 40]
    if not cands:
        return None
    xs = sorted(cands, key=lambda o: _project_x(cam, np.asarray(o["position"])))
    return (xs[0] if kind.endswith("left") else xs[-1])["instance"]


def _project_x(cam, p) -> float:
    pc = cam.viewmat[:3, :3] @ p + cam.viewmat[:3, 3]
    return float(cam.K[0, 0] * pc[0] / pc[2] + cam.K[0, 2])
