"""The SAM decoder's compiled passes against the torch operations they replace."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gaussdet.masks._decoder_kernels import norm_keyed, token_major_to_image


@pytest.mark.parametrize("threads", [1, 2])
def test_norm_keyed_is_layer_norm_plus_the_encoding(threads):
    """In place: x becomes LayerNorm(x) (torch's: biased variance, eps in the root), keyed
    x + pos, and each row's mean and 1/std are kept; rows far from zero mean included."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1500, 256, generator=g) * 3 + torch.linspace(-50, 50, 1500)[:, None]
    pos, w, b = torch.randn(1500, 256, generator=g), torch.rand(256, generator=g) + 0.5, torch.randn(256, generator=g)
    want = F.layer_norm(x, (256,), w, b, 1e-6)
    got, keyed = x.clone(), torch.empty_like(x)
    mean, rstd = torch.empty(1500), torch.empty(1500)
    norm_keyed(got.numpy(), w.numpy(), b.numpy(), 1e-6, pos.numpy(), keyed.numpy(), mean.numpy(), rstd.numpy(),
               threads)
    torch.testing.assert_close(got, want, atol=2e-5, rtol=0)
    torch.testing.assert_close(keyed, want + pos, atol=2e-5, rtol=0)
    torch.testing.assert_close(mean, x.mean(1), atol=1e-4, rtol=1e-6)
    torch.testing.assert_close(rstd, (x.var(1, unbiased=False) + 1e-6).rsqrt(), atol=0, rtol=1e-5)


@pytest.mark.parametrize("extent", [(3, 4), (4, 4), (4, 2)])
def test_token_major_to_image_is_the_permutation(extent):
    """Pixel (i, j), sub-pixels (a, b), (a', b'), masks last -> image rows 4i + 2a + a',
    columns 4j + 2b + b'; what lies beyond the extent is not touched."""
    th, tw = extent
    out = torch.randn(2, th * tw * 16, 3, generator=torch.Generator().manual_seed(1))
    want = out.view(2, th, tw, 2, 2, 2, 2, 3).permute(0, 7, 1, 3, 5, 2, 4, 6).reshape(2, 3, 4 * th, 4 * tw)
    full = torch.full((2, 3, 16, 16), 7.0)
    token_major_to_image(out.numpy(), th, tw, full.numpy())
    assert torch.equal(full[:, :, : 4 * th, : 4 * tw], want)
    assert (full[:, :, 4 * th :] == 7).all() and (full[:, :, :, 4 * tw :] == 7).all()
    assert np.isfinite(full.numpy()).all()
