"""Float32 matrix products on a CPU: through oneDNN where the CPU has AVX-512, else MKL.

For float32 ``torch.matmul`` and ``F.linear`` call MKL's sgemm, which on AMD CPUs takes
its AVX2 path: about 130 GFLOPS on two EPYC cores with AVX-512, against 220-300 for
oneDNN's float32 matmul on the same products. On a CPU without AVX-512 both take AVX2 and
MKL is the faster on SAM's largest products: on an AVX2 EPYC (family 25, model 1) its MLP
products ran at 150-185 GFLOPS through MKL against 125-145 through oneDNN (alternating,
hand-timed), and ViT-H's image encoder took 38.5 s against 43.8 (``benchmarks/results/sam.json``
at e5728f2; ViT-B's, 10.4 against 9.3, within that run's noise). So :func:`linear` takes oneDNN
only where torch's CPU capability is AVX-512 (:func:`preferred`); ``benchmarks/sam.py`` times the
SAM stage through both and names the CPU. Both are IEEE float32 products, errors ~1e-7
relative; only the blocking, so the order of the sums, differs (one machine always takes
the same path: its outputs repeat). Anything else (a GPU, another dtype, autograd) goes
through ``F.linear``.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
import torch.nn.functional as F

_OK = None
_WIDE = None
_FORCED: str | None = None  # "mkl" or "onednn" inside :func:`use`; None: :func:`preferred`
BACKENDS = ("mkl", "onednn")


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, act=None,
           onednn: bool | None = None) -> torch.Tensor:
    """``act(F.linear(x, weight, bias))`` (act: an activation module or None); on oneDNN's
    path the exact GELU runs in place on the product.

    x: [..., K]; weight: [N, K] (any strides); bias: [N] or None. Returns [..., N].
    onednn: force the path (None: oneDNN where it applies and :func:`preferred` or :func:`use`
    picks it).
    """
    take = _applies(x, weight, bias) if onednn is None else onednn
    if not take:
        y = F.linear(x, weight, bias)
        return y if act is None else act(y)
    y = torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")
    if act is None:
        return y
    # torch's GELU in place rather than oneDNN's fused GELU post-op: the same values, and on
    # an AVX2 EPYC SAM's MLP product [4096, 768] x [768, 3072] took 195 ms with the post-op
    # against 145 without it, plus a few ms for the GELU (hand-timed)
    return activate_(act, y)


def activate_(act, x: torch.Tensor) -> torch.Tensor:
    """``act(x)``, in place for the exact GELU SAM uses (any other activation: ``act(x)``)."""
    return torch.ops.aten.gelu_(x) if exact_gelu(act) else act(x)


def exact_gelu(act) -> bool:
    """``act`` is the erf GELU (``nn.GELU()``, SAM's activation)."""
    return isinstance(act, torch.nn.GELU) and act.approximate == "none"


def available() -> bool:
    """oneDNN's linear is in this torch build."""
    global _OK
    if _OK is None:
        _OK = bool(torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise"))
    return _OK


def preferred() -> bool:
    """oneDNN is this CPU's faster float32 product: it is in this build and torch's CPU
    capability is AVX-512 (where MKL takes AVX2 on AMD CPUs)."""
    global _WIDE
    if _WIDE is None:
        _WIDE = available() and torch.backends.cpu.get_cpu_capability() == "AVX512"
    return _WIDE


def backend() -> str:
    """The backend :func:`linear` takes for a float32 product on the CPU here: "mkl" or "onednn"."""
    if _FORCED is not None:
        return _FORCED if available() else "mkl"
    return "onednn" if preferred() else "mkl"


@contextmanager
def use(name: str):
    """Every product :func:`linear` makes inside the block through ``name`` ("mkl": ``F.linear``;
    "onednn", where the build has it): ``benchmarks/sam.py`` times both."""
    global _FORCED
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, not {name!r}")
    before, _FORCED = _FORCED, name
    try:
        yield
    finally:
        _FORCED = before


def _applies(x, weight, bias) -> bool:
    if backend() != "onednn" or x.device.type != "cpu" or x.dtype != torch.float32 or weight.dtype != torch.float32:
        return False
    grads = (x.requires_grad, weight.requires_grad, bias is not None and bias.requires_grad)
    if torch.is_grad_enabled() and any(grads):
        return False
    return x.dim() >= 2 and x.stride(-1) == 1
