"""Surface samplers for procedural objects: points, normals and a flat splat per point.

Each sampler returns ``points [n, 3]`` and ``normals [n, 3]`` in object coordinates
(z up, the object standing on z = 0), with ``n`` about ``area / spacing^2``.
"""

from __future__ import annotations

import numpy as np


def _n(area: float, spacing: float) -> int:
    return max(8, int(area / (spacing * spacing)))


def box(rng, w, d, h, spacing):
    """Axis-aligned box [-w/2, w/2] x [-d/2, d/2] x [0, h]."""
    faces = [  # (normal axis, sign, extent a, extent b)
        (0, 1, d, h), (0, -1, d, h), (1, 1, w, h), (1, -1, w, h), (2, 1, w, d), (2, -1, w, d)
    ]
    half = np.array([w / 2, d / 2, h / 2])
    pts, nrm = [], []
    for ax, sgn, ea, eb in faces:
        k = _n(ea * eb, spacing)
        uv = rng.uniform(-0.5, 0.5, (k, 2)) * [ea, eb]
        p = np.zeros((k, 3))
        others = [i for i in range(3) if i != ax]
        p[:, others[0]], p[:, others[1]] = uv[:, 0], uv[:, 1]
        p[:, ax] = sgn * half[ax]
        p[:, 2] += h / 2
        nn = np.zeros((k, 3))
        nn[:, ax] = sgn
        pts.append(p)
        nrm.append(nn)
    return np.concatenate(pts), np.concatenate(nrm)


def cylinder(rng, r, h, spacing, z0=0.0, caps=True):
    k = _n(2 * np.pi * r * h, spacing)
    th = rng.uniform(0, 2 * np.pi, k)
    z = rng.uniform(0, h, k)
    pts = [np.stack([r * np.cos(th), r * np.sin(th), z0 + z], 1)]
    nrm = [np.stack([np.cos(th), np.sin(th), np.zeros(k)], 1)]
    if caps:
        for zc, s in ((z0 + h, 1.0), (z0, -1.0)):
            kc = _n(np.pi * r * r, spacing)
            rr = r * np.sqrt(rng.uniform(0, 1, kc))
            tc = rng.uniform(0, 2 * np.pi, kc)
            pts.append(np.stack([rr * np.cos(tc), rr * np.sin(tc), np.full(kc, zc)], 1))
            nrm.append(np.tile([0.0, 0.0, s], (kc, 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def ellipsoid(rng, rx, ry, rz, spacing, center=(0.0, 0.0, None)):
    area = 4 * np.pi * ((rx * ry) ** 1.6 + (rx * rz) ** 1.6 + (ry * rz) ** 1.6) ** (1 / 1.6) / 3 ** (1 / 1.6)
    k = _n(area, spacing)
    d = rng.normal(size=(k, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * [rx, ry, rz]
    n = d / [rx, ry, rz]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    cz = rz if center[2] is None else center[2]
    return p + [center[0], center[1], cz], n


def sphere(rng, r, spacing, center=(0.0, 0.0, None)):
    return ellipsoid(rng, r, r, r, spacing, center)


def bowl(rng, r, spacing):
    """Open hemispherical shell, rim at z = r."""
    k = _n(2 * np.pi * r * r, spacing)
    d = rng.normal(size=(k, 3))
    d[:, 2] = -np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * r + [0, 0, r], d


def cone(rng, r, h, spacing, z0=0.0):
    slant = np.hypot(r, h)
    k = _n(np.pi * r * slant, spacing)
    t = np.sqrt(rng.uniform(0, 1, k))  # area-uniform along the slant
    th = rng.uniform(0, 2 * np.pi, k)
    rr = r * t
    p = np.stack([rr * np.cos(th), rr * np.sin(th), z0 + h * (1 - t)], 1)
    n = np.stack([h * np.cos(th), h * np.sin(th), np.full(k, r)], 1) / slant
    return p, n


def tube_arc(rng, radius_arc, r, angle, spacing):
    """A tube bent along a circular arc in the x-z plane (a banana)."""
    L = radius_arc * angle
    k = _n(2 * np.pi * r * L, spacing)
    a = rng.uniform(-angle / 2, angle / 2, k)
    th = rng.uniform(0, 2 * np.pi, k)
    c = np.stack([radius_arc * np.sin(a), np.zeros(k), radius_arc * (1 - np.cos(a))], 1)
    tangent = np.stack([np.cos(a), np.zeros(k), np.sin(a)], 1)
    ey = np.tile([0.0, 1.0, 0.0], (k, 1))
    ez = np.cross(tangent, ey)
    n = np.cos(th)[:, None] * ey + np.sin(th)[:, None] * ez
    p = c + r * n
    p[:, 2] -= p[:, 2].min()
    return p, n


def torus_handle(rng, R, r, spacing, offset):
    """Half torus in the x-z plane (a mug handle) at ``offset``."""
    k = _n(np.pi * R * 2 * np.pi * r, spacing)
    u = rng.uniform(-np.pi / 2, np.pi / 2, k)
    v = rng.uniform(0, 2 * np.pi, k)
    cx, cz = R * np.cos(u), R * np.sin(u)
    n = np.stack([np.cos(u) * np.cos(v), np.sin(v), np.sin(u) * np.cos(v)], 1)
    p = np.stack([cx, np.zeros(k), cz], 1) + r * n
    return p + offset, n


def plane(rng, x0, x1, y0, y1, spacing):
    k = _n((x1 - x0) * (y1 - y0), spacing)
    p = np.stack([rng.uniform(x0, x1, k), rng.uniform(y0, y1, k), np.zeros(k)], 1)
    return p, np.tile([0.0, 0.0, 1.0], (k, 1))


def normal_to_quat(n: np.ndarray, rng) -> np.ndarray:
    """Quaternions (wxyz) of rotations taking +z to each normal, random spin about it."""
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    a = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    spin = rng.uniform(0, 2 * np.pi, len(n))[:, None]
    u = np.cos(spin) * t1 + np.sin(spin) * t2
    v = np.cross(n, u)
    R = np.stack([u, v, n], axis=2)  # columns
    return rotmat_to_quat(R)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    m = R
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    q = np.zeros((len(m), 4))
    s = np.sqrt(np.maximum(1.0 + tr, 1e-12)) * 2
    c0 = tr > 0
    q[c0, 0] = 0.25 * s[c0]
    q[c0, 1] = (m[c0, 2, 1] - m[c0, 1, 2]) / s[c0]
    q[c0, 2] = (m[c0, 0, 2] - m[c0, 2, 0]) / s[c0]
    q[c0, 3] = (m[c0, 1, 0] - m[c0, 0, 1]) / s[c0]
    for i in np.nonzero(~c0)[0]:
        M = m[i]
        k = int(np.argmax([M[0, 0], M[1, 1], M[2, 2]]))
        j, l = (k + 1) % 3, (k + 2) % 3
        s2 = np.sqrt(max(1.0 + M[k, k] - M[j, j] - M[l, l], 1e-12)) * 2
        v = np.zeros(4)
        v[0] = (M[l, j] - M[j, l]) / s2
        v[1 + k] = 0.25 * s2
        v[1 + j] = (M[j, k] + M[k, j]) / s2
        v[1 + l] = (M[l, k] + M[k, l]) / s2
        q[i] = v
    return q / np.linalg.norm(q, axis=1, keepdims=True)
