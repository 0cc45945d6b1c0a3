import pytest

from gaussdet.query.referring import head_category

LABELS = ["apple", "book", "rubber duck", "duck", "rubik's cube", "glass", "box", "orange", "bowl", "bottle"]


@pytest.mark.parametrize("sentence,head", [
    ("the apple on top of the book", "apple"),
    ("the book under the apple", "book"),
    ("the yellow rubber duck", "rubber duck"),  # the longer label where two start together
    ("the duck next to the rubik's cube", "duck"),
    ("The Apples", "apple"),  # case and a plural
    ("the glasses on the left", "glass"),
    ("the boxes", "box"),
    ("a mug near the window", None),  # no label named: no prior, zero-shot as ever
    ("the pineapple", None),  # whole words only
    ("the orange bowl", "bowl"),  # a label before another modifies it: the last is the head
    ("the glass bottle next to the apple", "bottle"),
    ("the orange orange", "orange"),
    ("the orange next to the bowl", "orange"),  # a word between: the first noun phrase's
    ("the apple on the orange box", "apple"),
    ("the orange rubber duck", "rubber duck"),
])
def test_head_category(sentence, head):
    assert head_category(sentence, LABELS) == head
