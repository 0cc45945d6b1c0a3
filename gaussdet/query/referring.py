"""What a referring expression says beyond its detector prompt.

``head_category``: the label it is about.
"the apple on top of the rubik's cube" -> "apple": of the labels the sentence names (as
whole words, a plural "s" allowed), the one it names first; the longest where two start
at the same word ("rubber duck" before "duck"). A label followed directly by another
modifies it, as English compounds end in their head: "the orange bowl" is a bowl,
"the glass bottle" a bottle. None when it names no label: the expression is then
answered without a prior, zero-shot as ever.

``view_dependent``: whether it names a direction relative to the viewer ("the leftmost
mug", "the cup on the right", "the box in front"): such a sentence picks different
objects from different viewpoints, so a view's answer comes from the views around it.
``viewer_axis``: which order across the view such a sentence ranks by: ``"x"`` for left and
right, ``"depth"`` for front, behind, nearest and farthest (None when it names neither, or
both); :mod:`gaussdet.query.viewpoint` carries a near view's answer by that rank.
"""

from __future__ import annotations

import re


def head_category(sentence: str, labels) -> str | None:
    text = sentence.lower()
    spans = []  # (start, -end, label) of every whole-word mention
    for lab in labels:
        for m in re.finditer(r"(?<![\w'])" + re.escape(lab.lower()) + r"(?:s|es)?(?![\w'])", text):
            spans.append((m.start(), -m.end(), lab))
    if not spans:
        return None
    spans.sort()  # by start, the longest first where two start together
    head, end = spans[0][2], -spans[0][1]
    for start, neg_end, lab in spans[1:]:
        if start < end:
            continue  # inside the current mention ("duck" in "rubber duck")
        if text[end:start].strip():
            break  # a word between: the noun phrase ended
        head, end = lab, -neg_end  # directly followed by another label: that one is the head
    return head


_X_WORDS = ("left", "right", "leftmost", "rightmost")
_DEPTH_WORDS = ("front", "behind", "nearest", "closest", "farthest", "furthest")


def _words(words) -> re.Pattern:
    return re.compile(r"\b(" + "|".join(words) + r")\b", re.IGNORECASE)


_VIEWER_WORDS, _X, _DEPTH = _words(_X_WORDS + _DEPTH_WORDS), _words(_X_WORDS), _words(_DEPTH_WORDS)


def view_dependent(sentence: str) -> bool:
    return _VIEWER_WORDS.search(sentence) is not None


def viewer_axis(sentence: str) -> str | None:
    x, depth = _X.search(sentence) is not None, _DEPTH.search(sentence) is not None
    if x == depth:
        return None
    return "x" if x else "depth"
