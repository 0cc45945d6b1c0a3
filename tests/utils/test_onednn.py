import pytest
import torch
import torch.nn.functional as F

from gaussdet.utils import onednn

needs_onednn = pytest.mark.skipif(not onednn.available(), reason="this torch build has no oneDNN linear")


@needs_onednn
@pytest.mark.parametrize("gelu", [False, True])
def test_onednn_linear_equals_f_linear(gelu):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 50, 64, generator=g)
    w = torch.randn(96, 64, generator=g) / 8
    b = torch.randn(96, generator=g)
    want = F.linear(x.double(), w.double(), b.double())
    want = F.gelu(want) if gelu else want
    got = onednn.linear(x, w, b, act=torch.nn.GELU() if gelu else None, onednn=True)
    assert got.shape == (3, 50, 96) and got.dtype == torch.float32
    assert (got.double() - want).abs().max() < 1e-5 * want.abs().max()
    # a transposed weight (the decoder passes image tokens this way) and no bias
    wt = torch.randn(64, 96, generator=g).T
    assert torch.allclose(onednn.linear(x, wt, onednn=True), F.linear(x, wt), atol=1e-4)


def test_linear_falls_back_where_onednn_does_not_apply():
    x = torch.randn(4, 8, requires_grad=True)
    w = torch.randn(5, 8)
    assert not onednn._applies(x, w, None)  # autograd: F.linear's backward
    y = onednn.linear(x, w)
    y.sum().backward()
    assert x.grad is not None
    assert not onednn._applies(x.detach().double(), w.double(), None)
    assert not onednn._applies(x.detach().T, w[:, :4], None)  # an input strided along K
    if onednn.available():
        with onednn.use("onednn"):
            assert onednn._applies(x.detach(), w, None)
            with onednn.use("mkl"):
                assert not onednn._applies(x.detach(), w, None)
            assert onednn.backend() == "onednn"
    assert torch.allclose(onednn.linear(x.detach().double(), w.double()), F.linear(x.detach().double(), w.double()))


def test_backend_follows_the_cpu_unless_forced():
    wide = torch.backends.cpu.get_cpu_capability() == "AVX512"
    assert onednn.preferred() == (onednn.available() and wide)
    assert onednn.backend() == ("onednn" if onednn.preferred() else "mkl")
    x, w = torch.randn(4, 8), torch.randn(5, 8)
    assert onednn._applies(x, w, None) == onednn.preferred()
    with onednn.use("mkl"):
        assert onednn.backend() == "mkl" and not onednn._applies(x, w, None)
    with pytest.raises(ValueError, match="backend must be one of"):
        with onednn.use("blas"):
            pass
