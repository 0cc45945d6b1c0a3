"""The compiled full-resolution mask statistics against torch's two bilinear passes."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gaussdet.masks._upscale_kernels import composite_taps, mask_bitmaps, mask_stats
from gaussdet.masks.sam import mask_boxes


def _postprocess(low, input_size, size):
    """Sam.postprocess_masks: bilinear to 1024, crop to input_size, bilinear to size."""
    x = F.interpolate(low[:, None], (1024, 1024), mode="bilinear", align_corners=False)
    x = x[..., : input_size[0], : input_size[1]]
    return F.interpolate(x, size, mode="bilinear", align_corners=False)[:, 0]


def _input_size(h, w):  # ResizeLongestSide(1024).get_preprocess_shape
    s = 1024 / max(h, w)
    return int(h * s + 0.5), int(w * s + 0.5)


@pytest.mark.parametrize("size", [(728, 986), (986, 728), (120, 160), (1024, 1024), (1080, 1920), (97, 61)])
def test_stats_and_bitmaps_equal_the_upscaled_masks(size):
    """Counts at thr - 1, thr + 1 and thr, and boxes, as torch's upscaled logits give them,
    up to pixels within float rounding of a threshold; bitmaps agree with the counts exactly."""
    g = torch.Generator().manual_seed(0)
    low = torch.randn(5, 256, 256, generator=g) * 20
    low[3] = -30.0  # an empty mask: box [0, 0, 0, 0]
    low[4, 100:120, 40:45] = 50.0  # a small mask on a negative field
    low[4][low[4] < 50] = -50.0
    inp = _input_size(*size)
    full = _postprocess(low, inp, size).numpy()
    taps = [composite_taps(256, 1024, c, o) for c, o in zip(inp, size)]
    counts, boxes = mask_stats(low.numpy(), *taps, thr=0.0)
    want = np.stack([(full > 1).sum((1, 2)), (full > -1).sum((1, 2)), (full > 0).sum((1, 2))], 1)
    assert np.abs(counts - want).max() <= max(2, full[0].size // 100_000)  # float rounding at a threshold
    assert counts[3].tolist() == [0, 0, 0] and boxes[3].tolist() == [0, 0, 0, 0]
    assert counts[4, 2] > 0
    np.testing.assert_array_equal(boxes, mask_boxes(full > 0))
    bits = mask_bitmaps(low.numpy(), *taps, thr=0.0)
    assert bits.shape == (5, *size)
    np.testing.assert_array_equal(bits.sum((1, 2)), counts[:, 2])
    np.testing.assert_array_equal(mask_boxes(bits), boxes)
    assert (bits != (full > 0)).sum() <= max(2, full.size // 1_000_000)


def test_the_result_does_not_depend_on_the_threads():
    low = (torch.randn(7, 256, 256, generator=torch.Generator().manual_seed(1)) * 5).numpy()
    taps = [composite_taps(256, 1024, c, o) for c, o in zip((756, 1024), (728, 986))]
    one, two = mask_stats(low, *taps, thr=0.0, threads=1), mask_stats(low, *taps, thr=0.0, threads=2)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)


def test_composite_taps_are_the_two_passes():
    """Applying an axis's taps to a one-hot row gives the two interpolations' weights."""
    fx, wx = composite_taps(256, 1024, 1024, 986)
    eye = torch.eye(256)
    x = F.interpolate(eye[None, None], (256, 1024), mode="bilinear", align_corners=False)
    dense = F.interpolate(x, (256, 986), mode="bilinear", align_corners=False)[0, 0].T  # [986, 256]
    ours = np.zeros((986, 256), np.float32)
    for k in range(3):
        ours[np.arange(986), fx + k] += wx[:, k]
    np.testing.assert_allclose(ours, dense.numpy(), atol=1e-6)
    assert (fx + 2 < 256).all()


def test_one_bilinear_pass():
    """SAM 2's post_process_masks (256x256 straight to the image's size): the first pass of
    composite_taps(n, n, n, out) is the identity."""
    low = torch.randn(3, 256, 256, generator=torch.Generator().manual_seed(2)) * 20
    full = F.interpolate(low[:, None], (728, 986), mode="bilinear", align_corners=False)[:, 0].numpy()
    taps = [composite_taps(256, 256, 256, o) for o in (728, 986)]
    counts, boxes = mask_stats(low.numpy(), *taps, thr=0.0)
    want = np.stack([(full > 1).sum((1, 2)), (full > -1).sum((1, 2)), (full > 0).sum((1, 2))], 1)
    assert np.abs(counts - want).max() <= 2
    np.testing.assert_array_equal(boxes, mask_boxes(full > 0))
    assert (mask_bitmaps(low.numpy(), *taps, thr=0.0) != (full > 0)).sum() <= 2
