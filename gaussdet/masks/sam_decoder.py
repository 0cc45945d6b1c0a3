"""SAM's mask decoder for a whole point grid on one image, at a fraction of its cost.

``segment-anything``'s ``MaskDecoder`` copies the image embedding once per prompt and
runs every projection on the copy: for LaGa's 32x32 grid that is 1024 copies of a
[4096, 256] tensor through eight 256x128 projections and the upscaling convolutions,
about 1.7 GMAC a prompt, memory-bound on a CPU (126 ms a prompt on 2 cores). The same
arithmetic is done here in another order, exactly (no approximation, the same weights):

- what does not depend on the prompt is computed once: the first layer's keys and
  values from the image, the query projection of image + positional encoding;
- an attention over the 7 prompt tokens is contracted through its small side: with
  ``W`` a projection, ``softmax(q (k W)^T) (v W)`` is ``(softmax(...) v) W`` and
  ``q W_q (k W_k)^T`` is ``q (W_q^T W_k k^T)``, so a [4096, 256] tensor meets a
  [256, 56] matrix instead of a [256, 128] projection and back;
- masks are upscaled only for prompts with a mask whose predicted IoU can pass the
  generator's first filter (the filters of :func:`~gaussdet.masks.sam.levels_from_multimask`
  drop every other mask whatever its pixels), and only over the image tokens whose
  low-res logits ``postprocess_masks`` reads (given the image's size: the padding below or
  beside a non-square image, a quarter of a LeRF frame's tokens, is cropped away unread;
  the upscaling is per token, so the rest is the same);
- the last attention runs for the IoU token and the three multimask tokens alone (the
  other three tokens' outputs are never read);
- the products that meet the image tokens go through :func:`gaussdet.utils.onednn.linear`
  (oneDNN's float32 matmul on CPUs with AVX-512, about twice MKL's on AMD's; MKL on the
  others), the image tokens passed as the weight, so that neither side is copied or transposed;
- on a CPU, batches of prompts are decoded side by side, one torch thread each: a single
  batch's many small products and passes over the tokens keep two threads waiting on each
  other. The numbers are those of one stream (tested);
- on a CPU (``CPU_KERNELS``), the image tokens live in buffers reused batch after batch,
  each LayerNorm after an image-to-token attention runs in place and writes the tokens +
  positional encoding beside them (:mod:`gaussdet.masks._decoder_kernels`), and the
  upscaling's first convolution is folded through both LayerNorms down to the image
  (:class:`_Conv1Fold`: the image's product once an image, then a 116-wide product a
  prompt instead of a 256-wide one). Other devices take the torch path above (tested
  against the same reference).

The result equals ``MaskDecoder(..., multimask_output=True)`` up to float rounding
(checked against it in ``tests/masks/test_sam_model.py`` and ``benchmarks/sam.py``).
"""

from __future__ import annotations

import collections
import concurrent.futures
import itertools
import math
import queue

import torch
import torch.nn.functional as F

from gaussdet.masks import _decoder_kernels
from gaussdet.utils.onednn import activate_, linear

# False: on a CPU too, the decoder takes the torch path of other devices (fresh image-token
# tensors, torch's LayerNorm and permutation, the first convolution unfolded) instead of the
# buffers, :mod:`gaussdet.masks._decoder_kernels` and :class:`_Conv1Fold`
CPU_KERNELS = True


@torch.no_grad()
def grid_masks(model, features: torch.Tensor, coords: torch.Tensor, min_iou: float | None = None,
               batch: int = 4, input_size: tuple[int, int] | None = None, streams: int | None = None):
    """Decode point prompts on one image; yield the masks worth post-processing.

    model: a ``segment_anything`` ``Sam``.
    features: [1, 256, 64, 64] the image embedding (``SamPredictor.features``).
    coords: [P, 2] point prompts in the model's input frame (``ResizeLongestSide``).
    min_iou: keep the masks whose predicted IoU is at least this (None: all).
    input_size: (h, w) of the resized image inside the model's padded input
    (``SamPredictor.input_size``): the logits that ``postprocess_masks`` does not read
    (past :func:`read_extent`) are not computed and come out 0. None: all are computed.
    streams: batches decoded at once on a CPU, each on one thread of its own (None: torch's
    thread count; on another device, 1).
    Yields (index [M] into the P*3 multimask outputs (prompt*3 + k), low-res logits
    [M, 256, 256], predicted IoU [M]) per batch of prompts with any mask kept, in order.
    """
    dec, pe_enc = model.mask_decoder, model.prompt_encoder
    image = (features + pe_enc.no_mask_embed.weight.reshape(1, -1, 1, 1))[0].flatten(1).T.contiguous()  # [4096, 256]
    pos = pe_enc.get_dense_pe()[0].flatten(1).T.contiguous()  # [4096, 256]
    layers = dec.transformer.layers
    first = _Shared(layers[0], image, pos)
    out_tokens = torch.cat([dec.iou_token.weight, dec.mask_tokens.weight], 0)  # [5, 256]
    side = math.isqrt(image.shape[0])
    extent = (side, side) if input_size is None else read_extent(model, input_size)
    read = torch.tensor([0, 2, 3, 4])  # the IoU token and the multimask outputs' tokens
    kernels = CPU_KERNELS and image.device.type == "cpu" and image.dtype == torch.float32
    spare = queue.SimpleQueue()  # image-token buffers, one set a batch in flight, reused
    fold = _Conv1Fold(dec.output_upscaling, layers, image, extent) if kernels and len(layers) == 2 else None

    @torch.no_grad()  # grad mode is per thread
    def decode(start):
        pts = coords[start : start + batch, None, :]
        labels = torch.ones(pts.shape[:2], dtype=torch.int64, device=pts.device)
        sparse, _ = pe_enc(points=(pts, labels), boxes=None, masks=None)
        tokens = torch.cat([out_tokens.expand(len(pts), -1, -1), sparse], 1)  # [B, 7, 256]
        ws = _take(spare, batch, image) if kernels else None
        try:
            return _decode(tokens, start, ws and ws.first(len(pts)))
        finally:
            if ws is not None:
                spare.put(ws)

    def _decode(tokens, start, ws):
        queries, keys, keyed = _first_layer(layers[0], first, tokens, image, pos, ws)
        for layer in layers[1:]:
            queries, keys, keyed = _layer(layer, queries, keys, keyed, tokens, pos, ws)
        t = dec.transformer
        queries, tokens = queries[:, read], tokens[:, read]  # a token's output depends on it alone from here
        queries = t.norm_final_attn(queries + _token_to_image(t.final_attn_token_to_image, queries + tokens, keys,
                                                                 keyed))
        iou = dec.iou_prediction_head(queries[:, 0])[:, 1:]  # [B, 3]: the multimask outputs
        keep = torch.ones_like(iou, dtype=torch.bool) if min_iou is None else iou >= min_iou
        rows = keep.any(1).nonzero()[:, 0]
        if len(rows) == 0:
            return None
        mlps = dec.output_hypernetworks_mlps  # mask k reads output token k + 1, here at k
        hyper = torch.stack([mlps[k](queries[rows, k]) for k in (1, 2, 3)], 1)  # [b, 3, 32]
        logits = _upscale(dec.output_upscaling, keys, rows, hyper, extent, fold and (lambda r: fold(ws, r)), kernels)
        sel = keep[rows]
        index = (start + rows[:, None]) * 3 + torch.arange(3, device=rows.device)
        return index[sel], logits[sel], iou[rows][sel]

    if streams is None:
        streams = torch.get_num_threads() if image.device.type == "cpu" else 1
    starts = range(0, len(coords), batch)
    for out in map(decode, starts) if streams <= 1 else _in_streams(decode, starts, streams):
        if out is not None:
            yield out


class _Workspace:
    """A batch's image tokens on the CPU kernel path, in buffers reused batch after batch
    (fresh tensors of this size cost more in page faults than the passes that fill them):
    keys and keyed (keys + positional encoding) [B, 4096, 256]; and, per layer, what
    :class:`_Conv1Fold` reads: the LayerNorm's mean and 1/std [B, 4096] of each token, the
    image-to-token attention's weights (B of [4096, n*T]) and values [B, n*T, 256]."""

    def __init__(self, batch, image, layers=2):
        self.keys, self.keyed = (image.new_empty(batch, *image.shape) for _ in range(2))
        self.mean, self.rstd = (image.new_empty(layers, batch, image.shape[0]) for _ in range(2))
        self.attn = [None] * layers

    def first(self, b):
        """This workspace for a batch of b <= batch prompts."""
        out = object.__new__(_Workspace)
        out.keys, out.keyed, out.mean, out.rstd = self.keys[:b], self.keyed[:b], self.mean[:, :b], self.rstd[:, :b]
        out.attn = self.attn
        return out


def _take(spare, batch, image):
    """A spare :class:`_Workspace` for a batch in flight, or a new one."""
    try:
        return spare.get_nowait()
    except queue.Empty:
        return _Workspace(batch, image)


def _in_streams(fn, items, streams: int):
    """fn over items on ``streams`` threads of one torch thread each, yielded in order, up to
    two items a thread ahead (a batch in flight holds tens of MB). A batch's many
    small products and passes over [4096, 256] tokens keep two torch threads waiting on each
    other; two batches side by side, one thread each, do not."""
    n = torch.get_num_threads()
    pool = concurrent.futures.ThreadPoolExecutor(streams, initializer=torch.set_num_threads, initargs=(1,),
                                                 thread_name_prefix="gaussdet-sam-decoder")
    items = iter(items)
    try:
        ahead = collections.deque(pool.submit(fn, x) for x in itertools.islice(items, 2 * streams))
        while ahead:
            out = ahead.popleft().result()
            for x in itertools.islice(items, 1):
                ahead.append(pool.submit(fn, x))
            yield out
    finally:
        pool.shutdown(cancel_futures=True)
        torch.set_num_threads(n)  # a worker's setting is the default of threads made later


class _Shared:
    """The first layer's prompt-independent projections of the image tokens."""

    def __init__(self, layer, image, pos):
        t2i = layer.cross_attn_token_to_image
        n = t2i.num_heads  # laid out per head once, not at every product
        self.k_t = _heads(t2i.k_proj(image + pos), n).transpose(-1, -2).contiguous()  # [n, d, 4096]
        self.v = _heads(t2i.v_proj(image), n).contiguous()  # [n, 4096, d]
        self.q_i2t = image + pos  # queries of the image-to-token attention, projected per prompt below


def _heads(x, n):  # [..., N, C] -> [..., n, N, C/n]
    return x.unflatten(-1, (n, -1)).transpose(-3, -2)


def _attend(attn, q, k, v):
    """segment-anything's ``Attention`` on small inputs (the prompt tokens)."""
    n = attn.num_heads
    q, k, v = _heads(attn.q_proj(q), n), _heads(attn.k_proj(k), n), _heads(attn.v_proj(v), n)
    w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), -1)
    return attn.out_proj((w @ v).transpose(-3, -2).flatten(-2))


def _token_to_image(attn, q, keys, keyed):
    """Tokens [B, T, 256] attending to per-prompt image tokens keys [B, 4096, 256]
    (keyed: keys + positional encoding), contracted through the tokens: the image
    tokens are never projected."""
    n = attn.num_heads
    qh = _heads(attn.q_proj(q), n)  # [B, n, T, d]
    wk = attn.k_proj.weight.view(n, -1, attn.embedding_dim)  # [n, d, 256]
    qk = (qh @ wk).flatten(1, 2)  # [B, n*T, 256]
    bias = (qh * attn.k_proj.bias.view(n, 1, -1)).sum(-1).flatten(1)  # [B, n*T]
    scale = math.sqrt(qh.shape[-1])
    mixed = []
    for b in range(len(qk)):  # the image tokens are the products' weights: [4096, 256] read as it lies
        w = torch.softmax((linear(qk[b], keyed[b]) + bias[b, :, None]) / scale, -1)  # [n*T, 4096]
        mixed.append(linear(w, keys[b].T))  # [n*T, 256]
    mixed = torch.stack(mixed).unflatten(1, (n, -1))  # [B, n, T, 256]
    wv = attn.v_proj.weight.view(n, -1, attn.embedding_dim)  # [n, d, 256]
    out = mixed @ wv.transpose(1, 2) + attn.v_proj.bias.view(n, 1, -1)  # rows of w sum to 1
    return attn.out_proj(out.transpose(1, 2).flatten(2))


def _tokens_side(attn, tokens_k, tokens_v):
    """The prompt tokens' side of an image-to-token attention, contracted: image queries x
    meet ``x @ qk^T + bias`` ([B, n*T, 256], [B, n*T]: each head's query projection against
    its keys, unscaled) and the weights meet vo [B, n*T, 256] (each head's values through
    the output projection, its bias riding on them: a head's weights over the tokens sum
    to 1). Returns qk, bias, vo and the head size d."""
    n = attn.num_heads
    kh = _heads(attn.k_proj(tokens_k), n)  # [B, n, T, d]
    vh = _heads(attn.v_proj(tokens_v), n)
    d = kh.shape[-1]
    wq = attn.q_proj.weight.view(n, d, -1)  # [n, d, 256]
    qk = (kh @ wq).flatten(1, 2)  # [B, n*T, 256]
    bias = (kh * attn.q_proj.bias.view(n, 1, d)).sum(-1).flatten(1)  # [B, n*T]
    wo = attn.out_proj.weight.view(-1, n, d).permute(1, 2, 0)  # [n, d, 256]
    vo = (vh @ wo).flatten(1, 2) + attn.out_proj.bias / n  # [B, n*T, 256]
    return qk, bias, vo, d


def _image_to_token(attn, image_q, tokens_k, tokens_v, residual):
    """Image tokens image_q [B or 1, 4096, 256] attending to prompt tokens [B, T, 256],
    contracted through the tokens: the image side meets [256, n*T] and [n*T, 256] only.
    Returns residual [B or 1, 4096, 256] + the attention, in one product (into residual
    itself when it holds B prompts' tokens)."""
    n, B = attn.num_heads, tokens_k.shape[0]
    qk, bias, vo, d = _tokens_side(attn, tokens_k, tokens_v)
    if image_q.shape[0] == 1:  # shared image tokens: one product for all prompts, no expanded copy
        scores = linear(qk.flatten(0, 1), image_q[0]).view(B, -1, image_q.shape[1])
    else:
        scores = torch.stack([linear(qk[b], image_q[b]) for b in range(B)])  # [B, n*T, 4096]
    scores = (scores + bias[..., None]).div_(math.sqrt(d))
    w = _softmax_tokens(scores.view(B, n, -1, scores.shape[-1]))  # over the T tokens of each head
    w = w.flatten(1, 2).transpose(1, 2)
    if residual.shape[0] == B:  # the prompts' own image tokens, not read again: added to in place
        return residual.baddbmm_(w, vo)
    return torch.baddbmm(residual.expand(B, -1, -1), w, vo)


def _image_to_token_norm(attn, norm, image_q, tokens_k, tokens_v, residual, pos, ws, layer):
    """:func:`_image_to_token` then ``norm`` on a CPU, into the :class:`_Workspace` ws:
    keys = norm(residual + the attention), keyed = keys + pos (residual [B or 1, 4096, 256],
    ws's keys itself when it holds B prompts'); the LayerNorm's statistics and the
    attention's weights and values kept as ``layer``'s. The scores come out token-major
    ([4096, n*T], scaled and with their bias, from one product), the attention is one
    product into keys, and :func:`~gaussdet.masks._decoder_kernels.norm_keyed` normalises
    keys in place."""
    n, B = attn.num_heads, tokens_k.shape[0]
    qk, bias, vo, d = _tokens_side(attn, tokens_k, tokens_v)
    qk, bias = qk.div_(math.sqrt(d)), bias.div_(math.sqrt(d))  # the scale inside the product
    keys, keyed = ws.keys, ws.keyed
    g, beta = norm.weight.detach().numpy(), norm.bias.detach().numpy()
    threads = torch.get_num_threads()
    k = qk.shape[1]
    if image_q.shape[0] == 1:  # shared image tokens: one product for all prompts
        shared = _softmax_heads(linear(image_q[0], qk.flatten(0, 1), bias.flatten()), n * B)  # [4096, B*n*T]
    weights = []
    for b in range(B):
        if image_q.shape[0] == 1:
            w = shared[:, b * k : (b + 1) * k]
        else:
            w = _softmax_heads(linear(image_q[b], qk[b], bias[b]), n)  # [4096, n*T]
        if residual.shape[0] == B:  # the prompt's own tokens: added to in place
            keys[b].addmm_(w, vo[b])
        else:
            torch.addmm(residual[0], w, vo[b], out=keys[b])
        _decoder_kernels.norm_keyed(keys[b].numpy(), g, beta, norm.eps, pos.numpy(), keyed[b].numpy(),
                                    ws.mean[layer, b].numpy(), ws.rstd[layer, b].numpy(), threads)
        weights.append(w)
    ws.attn[layer] = (weights, vo)
    return keys, keyed


def _softmax_heads(s, groups):
    """Softmax in place over each of ``groups`` equal runs of the last axis of s [N, groups*T]."""
    v = s.view(s.shape[0], groups, -1)
    v -= v.amax(-1, keepdim=True)
    v.exp_()
    v /= v.sum(-1, keepdim=True)
    return s


def _softmax_tokens(s):
    """Softmax over dim 2 of [B, n, T, 4096], in place: T is 7, and torch's softmax
    along a short inner axis is several times slower than these passes."""
    s -= s.amax(2, keepdim=True)
    s.exp_()
    return s.div_(s.sum(2, keepdim=True))


def _first_layer(layer, shared, tokens, image, pos, ws=None):
    """TwoWayAttentionBlock with skip_first_layer_pe, image tokens shared by all prompts.
    Returns queries [B, T, 256], keys [B, 4096, 256], keyed (keys + pos); into ws when given
    (the CPU kernel's buffers)."""
    queries = layer.norm1(_attend(layer.self_attn, tokens, tokens, tokens))
    t2i = layer.cross_attn_token_to_image
    n = t2i.num_heads
    qh = _heads(t2i.q_proj(queries + tokens), n)  # [B, n, T, d]
    b, _, T, d = qh.shape
    # the prompts' tokens side by side: the shared keys are not expanded
    qh = qh.transpose(0, 1).reshape(n, b * T, d) / math.sqrt(d)
    w = torch.softmax(qh @ shared.k_t, -1)  # [n, B*T, 4096]
    mixed = (w @ shared.v).view(n, b, T, d).permute(1, 2, 0, 3).flatten(-2)  # [B, T, n*d]
    queries = layer.norm2(queries + t2i.out_proj(mixed))
    queries = layer.norm3(queries + layer.mlp(queries))
    if ws is not None:
        return (queries, *_image_to_token_norm(layer.cross_attn_image_to_token, layer.norm4, shared.q_i2t[None],
                                               queries + tokens, queries, image[None], pos, ws, 0))
    keys = layer.norm4(_image_to_token(layer.cross_attn_image_to_token, shared.q_i2t[None], queries + tokens, queries,
                                       image[None]))
    return queries, keys, keys + pos


def _layer(layer, queries, keys, keyed, tokens, pos, ws=None):
    """TwoWayAttentionBlock (positional encodings on) with per-prompt image tokens keys
    (keyed: keys + pos, which both cross attentions read); as :func:`_first_layer`."""
    q = queries + tokens
    queries = layer.norm1(queries + _attend(layer.self_attn, q, q, queries))
    queries = layer.norm2(queries + _token_to_image(layer.cross_attn_token_to_image, queries + tokens, keys, keyed))
    queries = layer.norm3(queries + layer.mlp(queries))
    if ws is not None:  # keys and keyed are ws's: read a token at a time before it is written
        return (queries, *_image_to_token_norm(layer.cross_attn_image_to_token, layer.norm4, keyed, queries + tokens,
                                               queries, keys, pos, ws, 1))
    keys = layer.norm4(_image_to_token(layer.cross_attn_image_to_token, keyed, queries + tokens, queries, keys))
    return queries, keys, keys + pos


def low_res_read(n: int, img_size: int, input_size: tuple[int, int]) -> tuple[int, int]:
    """(rows, columns) of the n x n low-res logits that ``Sam.postprocess_masks`` reads for
    an image resized to input_size (h, w) inside the img_size square: the crop to input_size
    at the model's input resolution, plus the bilinear's neighbour."""
    f = img_size // n  # input pixels a low-res pixel
    return tuple(min(n, -(-s // f) + 1) for s in input_size)


def read_extent(model, input_size: tuple[int, int]) -> tuple[int, int]:
    """(rows, columns) of the 64x64 image tokens whose low-res logits :func:`low_res_read` keeps."""
    n = 4  # low-res pixels a token, per axis (two stride-2 transposed convolutions)
    low = low_res_read(model.prompt_encoder.mask_input_size[0], model.image_encoder.img_size, input_size)
    return tuple(-(-m // n) for m in low)


class _Conv1Fold:
    """The upscaling's first convolution on the CPU kernel path, folded through both
    layers' LayerNorms down to the image: a prompt's tokens are the image's plus two
    rank-n*T updates, each normalised, so the convolution (one [256, 256] product a token)
    splits into the image's product, done once an image, and products with the updates'
    56-wide weights:

    ``conv1(keys2) = r1 r2 (S0 + P1 U1 - mu1 c1) + r2 (e1 + P2 U2 - mu2 c2) + e2``

    with ``S0 = image (W g1 g2)^T``, P the attention weights, U their values through the
    convolution, mu and r each LayerNorm's mean and 1/std per token, and c, e constant
    rows. A [n, 116] x [116, 256] product a prompt instead of [n, 256] x [256, 256]; the
    same arithmetic up to float rounding."""

    def __init__(self, up, layers, image, extent):
        conv1 = up[0]
        side = math.isqrt(image.shape[0])
        self.side, self.extent = side, extent
        w = conv1.weight.permute(0, 2, 3, 1).flatten(1).T  # [(a, b, 64), 256]
        n1, n2 = layers[0].norm4, layers[1].norm4
        self.wg = w * n2.weight  # W diag(g2)
        self.wgg = self.wg * n1.weight  # W diag(g1 g2)
        self.s0 = linear(_crop(image, extent, side), self.wgg)  # [n, 256]
        self.rows = torch.stack([self.wgg.sum(1), self.wg @ n1.bias, self.wg.sum(1),  # c1, e1, c2, e2
                                 w @ n2.bias + conv1.bias.repeat(4)])

    def __call__(self, ws, r):
        """For prompt r of the workspace ws: (lo, hi) -> conv1's output [hi - lo, 256] on
        the extent's tokens lo to hi."""
        (p1, v1), (p2, v2) = ws.attn[0], ws.attn[1]
        crop = lambda t: _crop(t, self.extent, self.side)  # noqa: E731
        m1, r1, m2, r2 = crop(ws.mean[0, r]), crop(ws.rstd[0, r]), crop(ws.mean[1, r]), crop(ws.rstd[1, r])
        s = r1 * r2
        left = torch.cat([crop(p1[r]) * s[:, None], crop(p2[r]) * r2[:, None],
                          torch.stack([-s * m1, r2, -r2 * m2, torch.ones_like(s)], 1)], 1)  # [n, 2*n*T + 4]
        right = torch.cat([v1[r] @ self.wgg.T, v2[r] @ self.wg.T, self.rows])  # [2*n*T + 4, 256]
        return lambda lo, hi: (self.s0[lo:hi] * s[lo:hi, None]).addmm_(left[lo:hi], right)


def _crop(t, extent, side):
    """The tokens of t [side*side, ...] inside extent (rows, columns), row-major: [n, ...]
    (a crop of whole rows is a view; of columns, a copy)."""
    th, tw = extent
    if tw == side:
        return t[: th * side]
    return t.view(side, side, *t.shape[1:])[:th, :tw].reshape(th * tw, *t.shape[1:])


def _upscale(up, keys, rows, hyper, extent, first=None, kernels=False, chunk=1024):
    """``output_upscaling`` then the hypernetwork product, kept token-major: a 2x2
    stride-2 transposed convolution is one matrix product per input pixel, so the
    [4096, 256] tokens never go through a convolution layout. One prompt at a time, its
    activations in place: on a CPU, fresh tensors of a batch's size cost more in page
    faults than the products themselves. Every step reads one token alone, so only the
    extent's tokens are upscaled (the logits beyond are 0), ``chunk`` tokens at a time (their
    activations, 16x as many pixels, stay in cache from one product to the next).
    keys: [B, 4096, 256]; rows: [b] the prompts to upscale; hyper: [b, 3, 32];
    extent: (rows, columns) of tokens; first: prompt index -> (lo, hi) -> the first
    convolution's output [hi - lo, 256] on the extent's tokens lo to hi (:class:`_Conv1Fold`),
    or None; kernels: the CPU path's (logits moved to the image layout by
    :func:`~gaussdet.masks._decoder_kernels.token_major_to_image`) -> logits [b, 3, 256, 256]."""
    conv1, norm, act1, conv2, act2 = up
    side = math.isqrt(keys.shape[1])
    th, tw = extent
    b, n = len(rows), th * tw
    w1 = conv1.weight.permute(0, 2, 3, 1).flatten(1).T.contiguous()  # [(a, b, 64), 256]
    w2 = conv2.weight.permute(0, 2, 3, 1).flatten(1).T.contiguous()  # [(a', b', 32), 64]
    b1, b2 = conv1.bias.repeat(4), conv2.bias.repeat(4)
    out = keys.new_empty(b, n * 16, 3)
    for i, r in enumerate(rows.tolist()):
        if first is None:
            k = _crop(keys[r], extent, side)
            conv = lambda lo, hi: linear(k[lo:hi], w1, b1)  # noqa: E731
        else:
            conv = first(r)
        for lo in range(0, n, chunk):
            hi = min(n, lo + chunk)
            x = conv(lo, hi).view(hi - lo, 4, -1)
            # LayerNorm2d: over the channels
            x = activate_(act1, F.layer_norm(x, x.shape[-1:], norm.weight, norm.bias, norm.eps))
            x = linear(x.view(-1, x.shape[-1]), w2, b2, act=act2)  # [(pixel, a, b), (a', b', 32)]
            # [(pixel, a, b, a', b'), 3]
            torch.mm(x.view(-1, hyper.shape[-1]), hyper[i].T, out=out[i, lo * 16 : hi * 16])
    if kernels:
        full = keys.new_empty(b, 3, 4 * side, 4 * side)
        full[:, :, 4 * th :] = 0
        full[:, :, :, 4 * tw :] = 0
        _decoder_kernels.token_major_to_image(out.numpy(), th, tw, full.numpy())
        return full
    lg = out.view(b, th, tw, 2, 2, 2, 2, 3).permute(0, 7, 1, 3, 5, 2, 4, 6)  # (mask, i, a, a', j, b, b')
    if (th, tw) == (side, side):
        return lg.reshape(b, 3, 4 * side, 4 * side)  # y = 4i+2a+a', x = 4j+2b+b'
    full = keys.new_zeros(b, 3, 4 * side, 4 * side)
    full[:, :, : 4 * th, : 4 * tw].unflatten(3, (tw, 2, 2)).unflatten(2, (th, 2, 2)).copy_(lg)  # no interim copy
    return full


def reference_logits(model, features: torch.Tensor, coords: torch.Tensor, batch: int = 64):
    """The same decoding through segment-anything's own ``MaskDecoder``: ([P, 3, 256, 256]
    logits, [P, 3] IoU); the reference :func:`grid_masks` is checked against."""
    dec, pe_enc = model.mask_decoder, model.prompt_encoder
    outs, ious = [], []
    with torch.no_grad():
        for start in range(0, len(coords), batch):
            pts = coords[start : start + batch, None, :]
            labels = torch.ones(pts.shape[:2], dtype=torch.int64, device=pts.device)
            sparse, dense = pe_enc(points=(pts, labels), boxes=None, masks=None)
            lg, iou = dec(image_embeddings=features, image_pe=pe_enc.get_dense_pe(), sparse_prompt_embeddings=sparse,
                          dense_prompt_embeddings=dense, multimask_output=True)
            outs.append(lg)  # [B, 3, 256, 256]
            ious.append(iou)
    return torch.cat(outs), torch.cat(ious)
