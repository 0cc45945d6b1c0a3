"""A brute-force per-pixel renderer in plain Python loops (float64): the test oracle.

It re-derives everything from the rules (no code shared with gaussdet.render):
EWA projection as gsplat's torch reference, every Gaussian tested at every pixel,
front to back by camera depth (ties by index), alpha = min(alpha_max, o exp(-sigma)),
skip alpha < 1/255, stop (excluding) when T (1 - alpha) <= 1e-4.
"""

import math

import numpy as np


def _rot(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def project_one(mean, quat, scale, viewmat, K, W, H, eps2d=0.3, near=0.01):
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    mc = R @ mean + t
    tx, ty, tz = mc
    if not (tz > near):
        return None
    M = _rot(quat) @ np.diag(scale)
    cov = R @ (M @ M.T) @ R.T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    lx, ly = 0.5 * W / fx, 0.5 * H / fy
    txc = tz * min(max(tx / tz, -(cx / fx + 0.3 * lx)), (W - cx) / fx + 0.3 * lx)
    tyc = tz * min(max(ty / tz, -(cy / fy + 0.3 * ly)), (H - cy) / fy + 0.3 * ly)
    J = np.array([[fx / tz, 0, -fx * txc / tz**2], [0, fy / tz, -fy * tyc / tz**2]])
    c2 = J @ cov @ J.T + eps2d * np.eye(2)
    det = max(c2[0, 0] * c2[1, 1] - c2[0, 1] ** 2, 1e-10)
    conic = (c2[1, 1] / det, -c2[0, 1] / det, c2[0, 0] / det)
    mu = (fx * tx / tz + cx, fy * ty / tz + cy)
    rx, ry = math.ceil(3.33 * math.sqrt(c2[0, 0])), math.ceil(3.33 * math.sqrt(c2[1, 1]))
    if mu[0] + rx <= 0 or mu[0] - rx >= W or mu[1] + ry <= 0 or mu[1] - ry >= H:
        return None
    return mu, conic, tz


def render(means, quats, scales, opac, colors, viewmat, K, W, H, alpha_max=0.99, groups=None, eps2d=0.3):
    """Returns image [H, W, D], alpha [H, W], max_w [N], sum_w [N].
    With ``groups``, transmittance is tracked per group (each group alone)."""
    n = len(means)
    D = colors.shape[1]
    projs = [project_one(means[i], quats[i], scales[i], viewmat, K, W, H, eps2d=eps2d) for i in range(n)]
    order = sorted([i for i in range(n) if projs[i] is not None], key=lambda i: (projs[i][2], i))
    img = np.zeros((H, W, D))
    alpha_img = np.zeros((H, W))
    max_w = np.zeros(n)
    sum_w = np.zeros(n)
    for y in range(H):
        for x in range(W):
            px, py = x + 0.5, y + 0.5
            T = {}
            stopped = set()
            for i in order:
                g = 0 if groups is None else groups[i]
                if g in stopped:
                    continue
                (mx, my), (a, b, c), _ = projs[i]
                dx, dy = px - mx, py - my
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                if sigma < 0:
                    continue
                al = min(alpha_max, opac[i] * math.exp(-sigma))
                if al < 1.0 / 255.0:
                    continue
                t = T.get(g, 1.0)
                nt = t * (1 - al)
                if nt <= 1e-4:
                    stopped.add(g)
                    continue
                w = al * t
                img[y, x] += w * colors[i]
                max_w[i] = max(max_w[i], w)
                sum_w[i] += w
                T[g] = nt
            alpha_img[y, x] = 1 - T.get(0, 1.0)
    return img, alpha_img, max_w, sum_w
