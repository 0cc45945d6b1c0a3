"""SAM's ViT image encoder with its attention through ``scaled_dot_product_attention``.

``segment-anything``'s ``Attention`` writes the whole attention matrix, adds the two
decomposed relative-position terms to it in two more passes and softmaxes it in a
fourth: for a global block of ViT-B that is 12 heads x 4096 x 4096 floats (805 MB) a
pass, memory-bound on a CPU. Here the relative-position terms are summed once into the
attention's additive mask and ``torch.nn.functional.scaled_dot_product_attention``
does the rest in one fused kernel. The arithmetic is the same up to float rounding
(``softmax(s q k^T + R) v`` with ``R[q, (kh, kw)] = rel_h[q, kh] + rel_w[q, kw]``);
``tests/masks/test_sam_model.py`` checks the embedding against the module's own
``forward``. The linear layers (qkv, projection, MLP with its GELU in place) go through
:func:`gaussdet.utils.onednn.linear` (oneDNN on CPUs with AVX-512, about twice MKL's speed
on AMD's; MKL on the others); everything else (patch embedding, windows, norms, neck) is the module's.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from gaussdet.utils.onednn import linear


@torch.no_grad()
def image_embedding(encoder, x: torch.Tensor) -> torch.Tensor:
    """``ImageEncoderViT.forward`` with fused attention.

    encoder: a ``segment_anything`` ``ImageEncoderViT``.
    x: [B, 3, 1024, 1024] the preprocessed image (``Sam.preprocess``).
    Returns [B, 256, 64, 64], what ``encoder(x)`` returns.
    """
    from segment_anything.modeling.image_encoder import window_partition, window_unpartition

    x = encoder.patch_embed(x)
    if encoder.pos_embed is not None:
        x = x + encoder.pos_embed
    buffers = {}  # the relative-position masks by shape (a global block's: 805 MB for ViT-B), one each
    for blk in encoder.blocks:
        shortcut = x
        x = blk.norm1(x)
        if blk.window_size > 0:
            h, w = x.shape[1], x.shape[2]
            x, pad = window_partition(x, blk.window_size)
        x = _attention(blk.attn, x, buffers)
        if blk.window_size > 0:
            x = window_unpartition(x, blk.window_size, pad, (h, w))
        x = shortcut.add_(x)  # the block's input is not read again
        x = x + _mlp(blk.mlp, blk.norm2(x))
    return encoder.neck(x.permute(0, 3, 1, 2))


def set_image(predictor, image: np.ndarray) -> None:
    """``SamPredictor.set_image`` (RGB uint8 [H, W, 3]) through :func:`image_embedding`."""
    model = predictor.model
    if model.image_format != "RGB":
        image = image[..., ::-1]
    t = torch.as_tensor(predictor.transform.apply_image(image), device=predictor.device)
    t = t.permute(2, 0, 1).contiguous()[None]
    predictor.reset_image()
    predictor.original_size = image.shape[:2]
    predictor.input_size = tuple(t.shape[-2:])
    predictor.features = image_embedding(model.image_encoder, model.preprocess(t))
    predictor.is_image_set = True


def _attention(attn, x: torch.Tensor, buffers: dict) -> torch.Tensor:
    """segment-anything's ``Attention.forward``: x [B, H, W, C] -> [B, H, W, C]. buffers:
    reused for the masks by shape (fresh memory of that size costs page faults on a CPU)."""
    from segment_anything.modeling.image_encoder import get_rel_pos

    b, h, w, _ = x.shape
    n = attn.num_heads
    qkv = linear(x, attn.qkv.weight, attn.qkv.bias)
    q, k, v = qkv.reshape(b, h * w, 3, n, -1).permute(2, 0, 3, 1, 4).unbind(0)  # [B, n, HW, d]
    mask = None
    if attn.use_rel_pos:
        rq = q.reshape(b * n, h, w, -1)
        rel_h = torch.einsum("bhwc,hkc->bhwk", rq, get_rel_pos(h, h, attn.rel_pos_h))
        rel_w = torch.einsum("bhwc,wkc->bhwk", rq, get_rel_pos(w, w, attn.rel_pos_w))
        # written in order: the einsums' outputs are not contiguous, and a broadcast sum keeps
        # their layout, so reshaping it would copy the whole mask once more
        shape = (b * n, h, w, h, w)
        mask = buffers.get(shape)
        if mask is None:
            mask = buffers[shape] = q.new_empty(shape)
        torch.add(rel_h[..., :, None], rel_w[..., None, :], out=mask)
        mask = mask.view(b, n, h * w, h * w)  # [B, n, (qh, qw), (kh, kw)]
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=attn.scale)
    return linear(out.transpose(1, 2).reshape(b, h, w, -1), attn.proj.weight, attn.proj.bias)


def _mlp(mlp, x: torch.Tensor) -> torch.Tensor:
    """segment-anything's ``MLPBlock``: lin2(act(lin1(x))), the exact GELU in place on lin1's product."""
    return linear(linear(x, mlp.lin1.weight, mlp.lin1.bias, act=mlp.act), mlp.lin2.weight, mlp.lin2.bias)
