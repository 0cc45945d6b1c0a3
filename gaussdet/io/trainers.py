"""Scenes from the trainers users have, with cameras brought into the Gaussians' frame.

Moving cameras (not Gaussians) keeps SH untouched: a Gaussian's view-dependent colour
would otherwise need its SH rotated.

* nerfstudio splatfacto: ``ns-export gaussian-splat`` PLY is in the dataparser frame:
  ``transforms.json`` poses (already in nerfstudio's axes) are mapped by
  ``dataparser_transforms.json``: c2w' = [T; 0 0 0 1] @ c2w, then translation * scale.
* gsplat ``simple_trainer``: checkpoints and exports are in its normalised world frame
  (``normalize_world_space=True``). The similarity is recovered from the dataset's
  COLMAP model exactly as gsplat's parser builds it: T1 from the cameras (rotate the
  mean camera up to +z, recentre on the median point nearest to all camera axes,
  scale by 1 / median camera distance), then T2 from the COLMAP points transformed by
  T1 (PCA: median-centred, axes by decreasing variance, right-handed); A = T2 @ T1.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera
from gaussdet.io.gaussians import GaussianModel


def c2w_of(cam: Camera) -> np.ndarray:
    return np.linalg.inv(cam.viewmat)


def with_c2w(cam: Camera, c2w: np.ndarray) -> Camera:
    """The camera with a new camera-to-world; the rotation is re-orthonormalised
    (a similarity's scale is removed from it, as gsplat does)."""
    R = c2w[:3, :3]
    s = np.linalg.norm(R[0])
    m = np.eye(4)
    m[:3, :3] = R / s
    m[:3, 3] = c2w[:3, 3]
    return replace(cam, viewmat=np.linalg.inv(m))


def apply_similarity(cams: list[Camera], A: np.ndarray) -> list[Camera]:
    """Cameras after the world is mapped by the 4x4 similarity A (x' = A x)."""
    return [with_c2w(c, A @ c2w_of(c)) for c in cams]


def _up_rotation(world_up: np.ndarray) -> np.ndarray:
    """Rodrigues rotation taking ``world_up`` onto (0, -1, 0), as gsplat's parser builds it
    (what matters is reproducing its frame; a 180-degree turn about x if antiparallel)."""
    target = np.array([0.0, -1.0, 0.0])
    c = float(target @ world_up)
    v = np.cross(world_up, target)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if c > -1:
        return np.eye(3) + K + K @ K / (1 + c)
    return np.diag([-1.0, 1.0, 1.0])


def camera_similarity(c2w: np.ndarray) -> np.ndarray:
    """T1 of gsplat's parser from [N, 4, 4] OpenCV camera-to-worlds."""
    R, t = c2w[:, :3, :3], c2w[:, :3, 3]
    up = (R * np.array([0.0, -1.0, 0.0])).sum(-1).mean(0)  # mean of the cameras' -y axes
    up /= np.linalg.norm(up)
    Ra = _up_rotation(up)
    R2 = Ra @ R
    fwd = (R2 * np.array([0.0, 0.0, 1.0])).sum(-1)
    t2 = t @ Ra.T
    nearest = t2 + ((-t2) * fwd).sum(-1)[:, None] * fwd  # point of each camera axis nearest the origin
    translate = -np.median(nearest, axis=0)
    T = np.eye(4)
    T[:3, :3] = Ra
    T[:3, 3] = translate
    scale = 1.0 / np.median(np.linalg.norm(t2 + translate, axis=-1))
    T[:3, :] *= scale
    return T


def principal_axes(points: np.ndarray) -> np.ndarray:
    """T2: median-centred PCA frame, largest variance on x, smallest on z, det +1."""
    c = np.median(points, axis=0)
    w, V = np.linalg.eigh(np.cov(points - c, rowvar=False))
    V = V[:, np.argsort(w)[::-1]]
    if np.linalg.det(V) < 0:
        V[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3] = V.T
    T[:3, 3] = -V.T @ c
    return T


def gsplat_normalization(cams: list[Camera], points: np.ndarray | None) -> np.ndarray:
    c2w = np.stack([c2w_of(c) for c in cams])
    T1 = camera_similarity(c2w)
    if points is None or len(points) < 4:
        return T1
    p = points @ T1[:3, :3].T + T1[:3, 3]
    return principal_axes(p) @ T1


def read_gsplat_checkpoint(path: str | Path) -> GaussianModel:
    """gsplat ``ckpts/ckpt_{step}_rank{r}.pt``: ``splats`` = means, scales (log), quats (raw),
    opacities (logit), sh0 [N, 1, 3], shN [N, K-1, 3]."""

    path = Path(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        sp = ck["splats"]
        means, scales, quats = (sp[k].float().numpy() for k in ("means", "scales", "quats"))
        op = sp["opacities"].float().numpy().reshape(-1)
        sh = torch.cat([sp["sh0"], sp["shN"]], 1).float().numpy() if "shN" in sp else sp["sh0"].float().numpy()
    except Exception as e:  # torch.load raises many kinds (pickle, zip, EOF...) on a bad file
        raise GaussDetError(f"not a gsplat checkpoint ({type(e).__name__}: {e})", path) from None
    return GaussianModel(means.astype(np.float32), scales.astype(np.float32), quats.astype(np.float32),
                         op.astype(np.float32), sh.astype(np.float32))


def read_dataparser_transforms(path: str | Path) -> np.ndarray:
    """nerfstudio ``dataparser_transforms.json`` -> 4x4 similarity (x' = s (T x))."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        T = np.asarray(d["transform"], np.float64)
        s = float(d["scale"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise GaussDetError(f"not a nerfstudio dataparser_transforms.json ({e})", path) from None
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1]])
    if T.shape != (4, 4):
        raise GaussDetError("'transform' must be 3x4 or 4x4", path)
    S = np.diag([s, s, s, 1.0])
    return S @ T


def scaled_images(cams: list[Camera], factor: int) -> list[Camera]:
    """Cameras for nerfstudio's downscaled image folders (``images_2``...): K / factor."""
    return [c.scaled(1.0 / factor) for c in cams] if factor > 1 else cams
