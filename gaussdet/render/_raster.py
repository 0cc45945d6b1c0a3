"""Tile compositing with gsplat's classic rules, vectorised for the CPU.

The work is organised in *rows*: a row is one screen tile and the depth-sorted list of
Gaussians whose box touches it. For a plain render a row is a tile; for the
isolated-groups mode a row is a (tile, group) pair, so each group composites with
transmittance from its own Gaussians only, all groups in one pass.

Rows are processed in batches sorted by length and, inside a batch, in depth chunks
of ``C`` Gaussians with the transmittance carried between chunks. Rows whose pixels
have all stopped (T <= 1e-4) leave the active set, which is what makes dense scenes
cheap. Per chunk everything is a dense [rows, pixels, C] tensor operation.

Rules (gsplat 1.5.3 ``RasterizeToPixels3DGSFwd``): pixel centre (x + 0.5, y + 0.5);
sigma = 0.5 (a dx^2 + c dy^2) + b dx dy; alpha = min(alpha_max, o exp(-sigma)); skip
if sigma < 0 or alpha < 1/255; stop, excluding the Gaussian, when T (1 - alpha) <= 1e-4.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gaussdet.render._project import Projection

ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4


@dataclass
class Rows:
    """Intersections grouped in rows. ``pair_gid`` [M] Gaussian per intersection, rows
    are contiguous ranges ``[start, start + length)`` sorted by depth; ``tile`` [R]."""

    pair_gid: Tensor
    start: Tensor
    length: Tensor
    tile: Tensor


def build_rows(proj: Projection, width: int, height: int, tile_size: int, group_ids: Tensor | None = None) -> Rows:
    dev = proj.means2d.device
    tw = (width + tile_size - 1) // tile_size
    th = (height + tile_size - 1) // tile_size
    m, e = proj.means2d, proj.extent
    x0 = torch.floor((m[:, 0] - e[:, 0]) / tile_size).clamp(0, tw).long()
    x1 = torch.ceil((m[:, 0] + e[:, 0]) / tile_size).clamp(0, tw).long()
    y0 = torch.floor((m[:, 1] - e[:, 1]) / tile_size).clamp(0, th).long()
    y1 = torch.ceil((m[:, 1] + e[:, 1]) / tile_size).clamp(0, th).long()
    nx, ny = x1 - x0, y1 - y0
    cnt = torch.where(proj.visible, nx * ny, torch.zeros_like(nx))
    # Depth order first (stable: equal depths keep index order, as gsplat's radix sort).
    order = torch.argsort(proj.depths, stable=True)
    order = order[cnt[order] > 0]
    rep = cnt[order]
    total = int(rep.sum())
    gid = torch.repeat_interleave(order, rep)
    first = torch.repeat_interleave(torch.cumsum(rep, 0) - rep, rep)
    local = torch.arange(total, device=dev) - first
    gx = nx[gid]
    tile = (y0[gid] + local // gx) * tw + (x0[gid] + local % gx)
    if group_ids is not None:
        ngroups = int(group_ids.max()) + 1 if len(group_ids) else 1
        key = tile * ngroups + group_ids[gid].long()
    else:
        key = tile
    srt = torch.argsort(key, stable=True)
    key, gid = key[srt], gid[srt]
    ukey, length = torch.unique_consecutive(key, return_counts=True)
    start = torch.cumsum(length, 0) - length
    rtile = ukey // ngroups if group_ids is not None else ukey
    return Rows(gid, start, length, rtile)


@dataclass
class Composite:
    """Accumulators filled by :func:`composite` (per-tile pixel layout [tiles, P, D])."""

    colors: Tensor | None  # [n_tiles, P, D]
    T: Tensor | None  # [n_tiles, P] final transmittance (plain mode)
    max_weight: Tensor  # [N]
    sum_weight: Tensor  # [N]
    pix_index: list[Tensor]  # for sparse weights: flat pixel ids
    pix_gid: list[Tensor]
    pix_w: list[Tensor]


def composite(
    rows: Rows,
    proj: Projection,
    width: int,
    height: int,
    tile_size: int,
    features: Tensor | None,
    alpha_max: float,
    per_pixel: bool,
    collect_pixels: bool = False,
    budget: int = 1 << 19,
    t_stop: float = 0.0,
) -> Composite:
    """Run the compositing over all rows. ``features`` [N, D] or None.

    ``per_pixel`` keeps per-tile colour and transmittance (plain mode); it must be False
    for isolated-groups rows, where several rows share a tile. ``budget`` bounds the
    elements of one [rows, C, pixels] chunk (memory ~ 8 such arrays).
    ``t_stop`` > 0 (isolated mode only) also stops a pixel once its transmittance is at
    or below ``t_stop``: every later weight there is below ``t_stop`` (w = alpha T), so
    max weights above ``t_stop`` stay exact while deep rows end early.
    """
    if t_stop > 0 and (per_pixel or collect_pixels):
        raise ValueError("t_stop is only for per-Gaussian weights (isolated mode)")
    dev, dt = proj.means2d.device, proj.means2d.dtype
    n = proj.means2d.shape[0]
    tw = (width + tile_size - 1) // tile_size
    th = (height + tile_size - 1) // tile_size
    P = tile_size * tile_size
    # Packed per-Gaussian parameters (+ one zero-opacity dummy, index n, that pads chunks):
    # mean x, mean y, conic a, b, c, log opacity.
    logo = torch.log(proj.opacities.clamp_min(1e-30))
    params = torch.cat([proj.means2d, proj.conics, logo[:, None]], dim=1)
    dummy = params.new_zeros(1, 6)
    dummy[0, 5] = -1e4
    params = torch.cat([params, dummy])
    feats = None
    D = 0
    if features is not None:
        D = features.shape[1]
        feats = torch.cat([features.to(dt), features.new_zeros(1, D, dtype=dt)])
    pair_gid = torch.cat([rows.pair_gid, rows.pair_gid.new_full((1,), n)])
    M = rows.pair_gid.shape[0]

    py, px = torch.meshgrid(torch.arange(tile_size, device=dev), torch.arange(tile_size, device=dev), indexing="ij")
    py, px = py.reshape(-1), px.reshape(-1)
    u, v = px.to(dt) + 0.5, py.to(dt) + 0.5  # pixel centres relative to the tile origin
    basis = torch.stack([u * u, v * v, u * v, u, v, torch.ones_like(u)], dim=0)  # [6, P]

    colors = torch.zeros(tw * th, P, D, dtype=dt, device=dev) if (per_pixel and D) else None
    T_img = torch.ones(tw * th, P, dtype=dt, device=dev) if per_pixel else None
    wmax = torch.zeros(n + 1, dtype=dt, device=dev)
    wsum = torch.zeros(n + 1, dtype=dt, device=dev)
    out = Composite(colors, T_img, wmax, wsum, [], [], [])
    ctx = _Ctx(rows, params, feats, pair_gid, M, width, height, tile_size, tw, px, py, basis,
               _below(ALPHA_MIN, dt), alpha_max, out, collect_pixels, budget, float(t_stop))

    nrows = rows.start.shape[0]
    if nrows and not per_pixel:
        # Rows holding one Gaussian (most (tile, group) rows): T = 1 and one alpha <= 0.99
        # cannot trigger the stop, so the weight is alpha itself.
        single = (rows.length == 1).nonzero()[:, 0]
        step = max(1, budget // P)
        for i in range(0, single.numel(), step):
            _single_rows(ctx, single[i : i + step])
        multi = (rows.length > 1).nonzero()[:, 0]
        nrows = multi.numel()
    if nrows:
        by_len = torch.argsort(rows.length, descending=True, stable=True)
        if not per_pixel:
            by_len = multi[torch.argsort(rows.length[multi], descending=True, stable=True)]
        lengths = rows.length[by_len].tolist()
        i = 0
        while i < nrows:
            lmax = lengths[i]
            b = max(1, min(nrows - i, budget // (P * min(lmax, 64))))
            _composite_batch(ctx, by_len[i : i + b], lmax)
            i += b
    out.max_weight, out.sum_weight = wmax[:n], wsum[:n]
    return out


def _below(x: float, dt: torch.dtype) -> float:
    """Largest value of dtype below x: threshold(y, t) keeps y > t, gsplat keeps y >= x."""
    return float(torch.nextafter(torch.tensor(x, dtype=dt), torch.tensor(0.0, dtype=dt)))


@dataclass
class _Ctx:
    rows: Rows
    params: Tensor
    feats: Tensor | None
    pair_gid: Tensor
    M: int
    width: int
    height: int
    ts: int
    tw: int
    px: Tensor
    py: Tensor
    basis: Tensor
    alpha_thr: float
    alpha_max: float
    out: Composite
    collect_pixels: bool
    budget: int
    t_stop: float = 0.0


def _composite_batch(ctx: _Ctx, sel: Tensor, lmax: int) -> None:
    rows, out, ts = ctx.rows, ctx.out, ctx.ts
    dt, dev = ctx.params.dtype, ctx.params.device
    P = ts * ts
    start, length, tile = rows.start[sel], rows.length[sel], rows.tile[sel]
    ox = ((tile % ctx.tw) * ts).to(dt)  # tile origins
    oy = ((tile // ctx.tw) * ts).to(dt)
    pxi = (tile % ctx.tw)[:, None] * ts + ctx.px[None, :]
    pyi = (tile // ctx.tw)[:, None] * ts + ctx.py[None, :]
    outside = (pxi >= ctx.width) | (pyi >= ctx.height)
    B = sel.shape[0]
    T = torch.ones(B, P, dtype=dt, device=dev)  # transmittance after the last included Gaussian
    # Carried transmittance: 0 on stopped pixels, so every later weight there is 0.
    Tc = torch.where(outside, torch.zeros_like(T), T)
    acc = torch.zeros(B, P, ctx.feats.shape[1], dtype=dt, device=dev) if out.colors is not None else None
    act = torch.arange(B, device=dev)
    j = 0
    while j < lmax:
        act = act[(length[act] > j) & (Tc[act] > 0).any(1)]
        A = act.numel()
        if A == 0:
            break
        C = int(max(1, min(lmax - j, ctx.budget // (A * P))))
        k = j + torch.arange(C, device=dev)
        pos = start[act][:, None] + k[None, :]
        pos = torch.where(k[None, :] < length[act][:, None], pos, torch.full_like(pos, ctx.M))
        gid = ctx.pair_gid[pos]  # [A, C]; padding -> dummy Gaussian
        prm = ctx.params[gid]  # [A, C, 6]
        mx = prm[..., 0] - ox[act][:, None]
        my = prm[..., 1] - oy[act][:, None]
        a, b, c, lo = prm[..., 2], prm[..., 3], prm[..., 4], prm[..., 5]
        # sigma - log(o) as a quadratic form in the local pixel centre (u, v).
        coef = torch.stack(
            [0.5 * a, 0.5 * c, b, -(a * mx + b * my), -(c * my + b * mx),
             0.5 * a * mx * mx + 0.5 * c * my * my + b * mx * my - lo],
            dim=-1,
        )
        alpha = torch.matmul(coef, ctx.basis)  # [A, C, P]
        alpha.neg_().exp_().clamp_(max=ctx.alpha_max)
        torch.nn.functional.threshold_(alpha, ctx.alpha_thr, 0.0)  # skip alpha < 1/255
        T0 = Tc[act][:, None, :]  # [A, 1, P]
        Tinc = torch.cumprod(torch.rsub(alpha, 1.0), dim=1).mul_(T0)
        Texc = torch.cat([T0, Tinc[:, :-1]], dim=1)
        torch.nn.functional.threshold_(Tinc, T_MIN, 0.0)  # stop: T (1 - alpha) <= 1e-4
        w = alpha.mul_(Texc).mul_(torch.sign(Tinc))
        T[act] = _t_after(T[act], T0[:, 0], w)
        Tc[act] = Tinc[:, -1] if ctx.t_stop <= 0 else torch.nn.functional.threshold(Tinc[:, -1], ctx.t_stop, 0.0)
        if acc is not None:
            acc[act] += torch.bmm(w.transpose(1, 2), ctx.feats[gid])
        flat = gid.reshape(-1)
        out.max_weight.scatter_reduce_(0, flat, w.amax(2).reshape(-1), reduce="amax")
        out.sum_weight.index_add_(0, flat, w.sum(2).reshape(-1))
        if ctx.collect_pixels:
            a_i, c_i, p_i = (w > 0).nonzero(as_tuple=True)
            r = act[a_i]
            out.pix_index.append(pyi[r, p_i] * ctx.width + pxi[r, p_i])
            out.pix_gid.append(gid[a_i, c_i])
            out.pix_w.append(w[a_i, c_i, p_i])
        j += C
    if out.T is not None:
        out.T[tile] = T
        if acc is not None:
            out.colors[tile] = acc


def _single_rows(ctx: _Ctx, sel: Tensor) -> None:
    """Rows of length 1: weight = alpha on the pixels inside the image."""
    rows, out, ts = ctx.rows, ctx.out, ctx.ts
    dt = ctx.params.dtype
    tile = rows.tile[sel]
    gid = ctx.pair_gid[rows.start[sel]]
    prm = ctx.params[gid]  # [R, 6]
    mx = prm[:, 0] - ((tile % ctx.tw) * ts).to(dt)
    my = prm[:, 1] - ((tile // ctx.tw) * ts).to(dt)
    a, b, c, lo = prm[:, 2], prm[:, 3], prm[:, 4], prm[:, 5]
    coef = torch.stack(
        [0.5 * a, 0.5 * c, b, -(a * mx + b * my), -(c * my + b * mx),
         0.5 * a * mx * mx + 0.5 * c * my * my + b * mx * my - lo],
        dim=-1,
    )
    w = torch.matmul(coef, ctx.basis)  # [R, P]
    w.neg_().exp_().clamp_(max=ctx.alpha_max)
    torch.nn.functional.threshold_(w, ctx.alpha_thr, 0.0)
    edge = (((tile % ctx.tw) + 1) * ts > ctx.width) | (((tile // ctx.tw) + 1) * ts > ctx.height)
    if bool(edge.any()):
        pxi = (tile % ctx.tw)[:, None] * ts + ctx.px[None, :]
        pyi = (tile // ctx.tw)[:, None] * ts + ctx.py[None, :]
        w = w.masked_fill((pxi >= ctx.width) | (pyi >= ctx.height), 0.0)
    out.max_weight.scatter_reduce_(0, gid, w.amax(1), reduce="amax")
    out.sum_weight.index_add_(0, gid, w.sum(1))


def _t_after(T_prev: Tensor, T0: Tensor, w: Tensor) -> Tensor:
    """Transmittance after the included Gaussians: T0 - sum of their weights
    (= T0 prod(1 - alpha)); pixels already stopped (T0 = 0) keep their value."""
    return torch.where(T0 > 0, T0 - w.sum(1), T_prev)


def tiles_to_image(x: Tensor, width: int, height: int, tile_size: int) -> Tensor:
    """[n_tiles, P, ...] per-tile pixels -> [H, W, ...] image."""
    tw = (width + tile_size - 1) // tile_size
    th = (height + tile_size - 1) // tile_size
    rest = x.shape[2:]
    img = x.reshape(th, tw, tile_size, tile_size, *rest)
    img = img.permute(0, 2, 1, 3, *range(4, 4 + len(rest))).reshape(th * tile_size, tw * tile_size, *rest)
    return img[:height, :width]
