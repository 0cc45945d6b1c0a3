import pytest

from gaussdet.query.referring import head_category

LABELS = ["apple", "book", "rubber duck", "duck", "rubik's cube", "glass", "box"]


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
])
def test_head_category(sentence, head):
    assert head_category(sentence, LABELS) == head
