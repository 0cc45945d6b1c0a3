"""EWA projection and SH colour, following gsplat 1.5.3's torch reference
(``_fully_fused_projection``, ``_persp_proj``) and INRIA's ``eval_sh``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gaussdet.io.gaussians import SH_C0

SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)


@dataclass(frozen=True)
class RasterSettings:
    """How every entry point rasterizes (their keyword options ``**settings``).

    near_plane, far_plane: the camera-z range kept. eps2d: the 2D dilation added to each
    projected covariance (pixels squared). alpha_max: alpha clamp (0.99 as INRIA and
    gsplat >= 1.6; 0.999 for gsplat <= 1.5.3). tile_size: screen tile side (default 16
    for numba, 8 for torch); it changes speed only, never a pixel. backend: "numba"
    (CPU), "torch", "gsplat" (CUDA tensors, plain renders only; gsplat 1.5.3: alpha clamp
    0.999) or "auto" (see the module docstring).
    """

    near_plane: float = 0.01
    far_plane: float = 1e10
    eps2d: float = 0.3
    alpha_max: float = 0.99
    tile_size: int | None = None
    backend: str = "auto"


@dataclass(frozen=True)
class View:
    """One render's inputs: the Gaussians (means [N, 3], quats [N, 4] wxyz, scales [N, 3]
    linear, opacities [N] in [0, 1]), the camera (viewmat [4, 4] world-to-camera, K [3, 3],
    width, height) and the :class:`RasterSettings`."""

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    viewmat: Tensor
    K: Tensor
    width: int
    height: int
    s: RasterSettings

    def tiles(self, numba_backend: bool) -> int:
        return self.s.tile_size or (16 if numba_backend else 8)


@dataclass
class Projection:
    """Per-Gaussian screen-space quantities for one view (N Gaussians).

    means2d [N, 2] pixels; conics [N, 3] (a, b, c) of the dilated 2D covariance inverse;
    depths [N] camera z; radii [N, 2] int32 (0 = culled); opacities [N];
    extent [N, 2] float half-size of the box outside which alpha < 1/255 (tile assignment);
    visible [N] bool.
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    opacities: Tensor
    extent: Tensor
    visible: Tensor


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """[N, 4] wxyz (normalised here) -> [N, 3, 3]."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(quats.shape[:-1] + (3, 3))


def project(v: View) -> Projection:
    """EWA projection of ``v``'s Gaussians into its camera (in the means' dtype)."""
    dt = v.means.dtype
    means, quats, scales, opacities = v.means, v.quats.to(dt), v.scales.to(dt), v.opacities.to(dt)
    viewmat, K, width, height = v.viewmat.to(dt), v.K.to(dt), int(v.width), int(v.height)
    eps2d, near_plane, far_plane = v.s.eps2d, v.s.near_plane, v.s.far_plane
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    mc = means @ R.T + t
    Rq = quat_to_rotmat(quats)
    M = Rq * scales[:, None, :]
    cov_c = R @ (M @ M.transpose(1, 2)) @ R.T  # camera-space covariance [N, 3, 3]
    tx, ty, tz = mc.unbind(-1)
    depth_ok = (tz > near_plane) & (tz < far_plane)
    z = torch.where(depth_ok, tz, torch.ones_like(tz))  # keep culled rows finite
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    txc = z * torch.clamp(tx / z, -lim_x_neg, lim_x_pos)  # clamped only for the Jacobian
    tyc = z * torch.clamp(ty / z, -lim_y_neg, lim_y_pos)
    zero = torch.zeros_like(z)
    J = torch.stack(
        [fx / z, zero, -fx * txc / (z * z), zero, fy / z, -fy * tyc / (z * z)], dim=-1
    ).reshape(-1, 2, 3)
    cov2d = J @ cov_c @ J.transpose(1, 2)
    a = cov2d[:, 0, 0] + eps2d
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + eps2d
    det = (a * c - b * b).clamp_min(1e-10)
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)
    means2d = torch.stack([fx * tx / z + cx, fy * ty / z + cy], dim=-1)
    sx, sy = a.sqrt(), c.sqrt()
    radii = torch.stack([torch.ceil(3.33 * sx), torch.ceil(3.33 * sy)], dim=-1)
    inside = (
        (means2d[:, 0] + radii[:, 0] > 0)
        & (means2d[:, 0] - radii[:, 0] < width)
        & (means2d[:, 1] + radii[:, 1] > 0)
        & (means2d[:, 1] - radii[:, 1] < height)
    )
    visible = depth_ok & inside
    radii = torch.where(visible[:, None], radii, torch.zeros_like(radii)).to(torch.int32)
    # Opacity-aware box (as gsplat's CUDA kernel): outside it alpha < 1/255, so it only
    # changes which tiles a Gaussian is tested in, never a pixel value.
    o = opacities
    lo = torch.log((o * 255.0).clamp_min(1.0))
    ext = torch.sqrt(2.0 * lo).clamp(max=3.33)
    visible = visible & (o >= 1.0 / 255.0)
    extent = torch.stack([ext * sx, ext * sy], dim=-1)
    return Projection(means2d, conics, tz, radii, o, extent, visible)


def sh_to_color(sh: Tensor, means: Tensor, campos: Tensor, degree: int | None = None) -> Tensor:
    """Evaluate SH [N, K, 3] toward ``means - campos``; returns clamp_min(rgb + 0.5, 0) [N, 3]."""
    k = sh.shape[1]
    deg = int(round(k**0.5)) - 1 if degree is None else degree
    res = SH_C0 * sh[:, 0]
    if deg > 0:
        d = means - campos
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        x, y, z = (d[:, i : i + 1] for i in range(3))
        res = res - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
        if deg > 1:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            res = (
                res
                + SH_C2[0] * xy * sh[:, 4]
                + SH_C2[1] * yz * sh[:, 5]
                + SH_C2[2] * (2.0 * zz - xx - yy) * sh[:, 6]
                + SH_C2[3] * xz * sh[:, 7]
                + SH_C2[4] * (xx - yy) * sh[:, 8]
            )
            if deg > 2:
                res = (
                    res
                    + SH_C3[0] * y * (3.0 * xx - yy) * sh[:, 9]
                    + SH_C3[1] * xy * z * sh[:, 10]
                    + SH_C3[2] * y * (4.0 * zz - xx - yy) * sh[:, 11]
                    + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[:, 12]
                    + SH_C3[4] * x * (4.0 * zz - xx - yy) * sh[:, 13]
                    + SH_C3[5] * z * (xx - yy) * sh[:, 14]
                    + SH_C3[6] * x * (xx - 3.0 * yy) * sh[:, 15]
                )
    return (res + 0.5).clamp_min(0.0)
