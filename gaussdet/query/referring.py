"""What a referring expression says beyond its detector prompt.

``head_category``: the label it is about.
"the apple on top of the rubik's cube" -> "apple": of the labels the sentence names (as
whole words, a plural "s" allowed), the one it names first; the longest where two start
at the same word ("rubber duck" before "duck"). None when it names no label: the
expression is then answered without a prior, zero-shot as ever.

``view_dependent``: whether it names a direction relative to the viewer ("the leftmost
mug", "the cup on the right", "the box in front"): such a sentence picks different
objects from different viewpoints, so a view's answer comes from the views around it.
"""

from __future__ import annotations

import re


def head_category(sentence: str, labels) -> str | None:
    text = sentence.lower()
    best = None
    for lab in labels:
        m = re.search(r"(?<![\w'])" + re.escape(lab.lower()) + r"(?:s|es)?(?![\w'])", text)
        if m is not None:
            key = (m.start(), -len(lab))
            if best is None or key < best[0]:
                best = (key, lab)
    return best[1] if best else None


_VIEWER_WORDS = re.compile(r"\b(left|right|leftmost|rightmost|front|behind|nearest|closest|farthest|furthest)\b",
                           re.IGNORECASE)


def view_dependent(sentence: str) -> bool:
    return _VIEWER_WORDS.search(sentence) is not None
