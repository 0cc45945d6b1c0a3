"""Cameras: one type for every source format.

A :class:`Camera` holds a world-to-camera 4x4 in the OpenCV convention (+x right,
+y down, +z forward), a 3x3 pinhole K whose pixel centres are at +0.5 (COLMAP's
convention, which gsplat uses), and the image size. Readers:

* INRIA ``cameras.json`` (camera centre + camera-to-world rotation, centred principal point),
* COLMAP sparse models (``.bin`` or ``.txt``) through pycolmap,
* nerfstudio / Blender ``transforms.json`` (camera-to-world, OpenGL axes: y and z flipped).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap

from gaussdet.errors import GaussDetError
from gaussdet.utils.atomic import write_json

# COLMAP models whose undistorted part is a pinhole; distortion is recorded, not applied.
_COLMAP_PINHOLE_LIKE = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"}


@dataclass
class Camera:
    """A pinhole camera.

    Attributes:
        name: image name without extension (``frame_00001``), the key that ties cameras,
            images, masks, detections and label files together.
        viewmat: [4, 4] float64 world-to-camera (OpenCV).
        K: [3, 3] float64 intrinsics.
        width, height: image size in pixels.
        image_name: file name of the image as the source lists it (may include an extension).
        distortion: lens parameters the source gave (k1, k2, p1, p2...), not applied.
    """

    name: str
    viewmat: np.ndarray
    K: np.ndarray
    width: int
    height: int
    image_name: str = ""
    distortion: dict[str, float] = field(default_factory=dict)

    @property
    def center(self) -> np.ndarray:
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[N, 2] pixel coordinates of world ``points`` [N, 3] (pinhole, as the renderer's
        ``means2d``) and [N] whether each lies in front of the camera and inside the image."""
        pc = points @ self.viewmat[:3, :3].T + self.viewmat[:3, 3]
        z = pc[:, 2]
        front = z > 1e-6
        uv = pc[:, :2] / np.where(front, z, 1)[:, None] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
        return uv, inside

    def scaled(self, factor: float) -> "Camera":
        """The same camera at ``factor`` times the resolution (0.25 = quarter size)."""
        w = max(1, int(round(self.width * factor)))
        h = max(1, int(round(self.height * factor)))
        sx, sy = w / self.width, h / self.height
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        return replace(self, K=K, width=w, height=h)

    def to_inria_json(self, idx: int) -> dict:
        c2w_rot = self.viewmat[:3, :3].T
        return {
            "id": idx,
            "img_name": self.name,
            "width": int(self.width),
            "height": int(self.height),
            "position": self.center.tolist(),
            "rotation": c2w_rot.tolist(),
            "fx": float(self.K[0, 0]),
            "fy": float(self.K[1, 1]),
        }


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """World-to-camera (OpenCV) for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    vm = np.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ eye
    return vm


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------
def load_cameras(path: str | os.PathLike) -> list[Camera]:
    """Read cameras from ``cameras.json``, ``transforms*.json`` or a COLMAP model folder,
    and check their values (:func:`check_cameras`)."""
    cams = _read_cameras(Path(path))
    check_cameras(cams, path)
    return cams


ROTATION_TOL = 1e-3  # max |R R^T - I|: JSON files round, real rotations stay far inside
MAX_SIDE = 16384  # pixels: an image side beyond any camera's; a render allocates side x side before it starts


def check_cameras(cams: list[Camera], path) -> None:
    """Refuse, naming the camera, values that would silently break everything later:
    non-finite poses or intrinsics, a rotation that is not orthonormal (beyond
    ``ROTATION_TOL``) or is a reflection, focal lengths <= 0, image sizes < 1 or above
    ``MAX_SIDE``."""
    for c in cams:
        def bad(what):
            raise GaussDetError(f"camera '{c.name}': {what}", path)

        if not (isinstance(c.width, (int, np.integer)) and isinstance(c.height, (int, np.integer))) \
                or c.width < 1 or c.height < 1:
            bad(f"image size {c.width}x{c.height} (width and height must be >= 1)")
        if c.width > MAX_SIDE or c.height > MAX_SIDE:
            bad(f"image size {c.width}x{c.height} (width and height must be at most {MAX_SIDE})")
        if not np.isfinite(c.viewmat).all():
            bad("position or rotation is NaN or Inf")
        if not np.isfinite(c.K).all():
            bad("intrinsics are NaN or Inf")
        if not (c.K[0, 0] > 0 and c.K[1, 1] > 0):
            bad(f"focal length fx={c.K[0, 0]:g}, fy={c.K[1, 1]:g} (must be > 0)")
        R = c.viewmat[:3, :3]
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > ROTATION_TOL:
            bad(f"rotation is not orthonormal (|R R^T - I| = {err:.2g})")
        if np.linalg.det(R) < 0:
            bad("rotation is a reflection (determinant -1)")


def _read_cameras(path: Path) -> list[Camera]:
    if path.is_dir():
        for sub in (path, path / "sparse" / "0", path / "sparse"):
            if (sub / "cameras.bin").is_file() or (sub / "cameras.txt").is_file():
                return read_colmap(sub)
        raise GaussDetError("no cameras.json, transforms.json or COLMAP model (cameras.bin/.txt) found", path)
    if not path.is_file():
        raise GaussDetError("file not found", path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise GaussDetError(f"not valid JSON ({e})", path) from None
    if isinstance(data, list):
        return read_inria_cameras(path, data)
    if isinstance(data, dict) and "frames" in data:
        return read_transforms(path, data)
    raise GaussDetError("unrecognised camera file: expected an INRIA cameras.json list or a transforms.json", path)


def read_inria_cameras(path: Path, data: list | None = None) -> list[Camera]:
    """INRIA ``cameras.json``: position = camera centre, rotation = camera-to-world."""
    if data is None:
        data = json.loads(Path(path).read_text())
    cams = []
    for i, c in enumerate(data):
        try:
            R_c2w = np.asarray(c["rotation"], np.float64)
            pos = np.asarray(c["position"], np.float64)
            w, h = int(c["width"]), int(c["height"])
            fx, fy = float(c["fx"]), float(c["fy"])
            name = str(c["img_name"])
        except (KeyError, TypeError, ValueError) as e:
            raise GaussDetError(f"camera entry {i} is malformed ({type(e).__name__}: {e})", path) from None
        if R_c2w.shape != (3, 3) or pos.shape != (3,):
            raise GaussDetError(f"camera entry {i}: rotation must be 3x3 and position 3 values", path)
        R = R_c2w.T
        vm = np.eye(4)
        vm[:3, :3] = R
        vm[:3, 3] = -R @ pos
        # INRIA assumes a centred principal point.
        cams.append(Camera(Path(name).stem, vm, intrinsics(fx, fy, w / 2, h / 2), w, h, image_name=name))
    _check_unique(cams, path)
    return cams


def write_inria_cameras(path: str | os.PathLike, cams: list[Camera]) -> None:
    write_json(path, [c.to_inria_json(i) for i, c in enumerate(cams)], indent=None)


def read_colmap(folder: str | os.PathLike) -> list[Camera]:
    """COLMAP sparse model (``.bin`` or ``.txt``) through pycolmap, sorted by image name."""

    folder = Path(folder)
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as e:  # pycolmap raises RuntimeError/ValueError with C++ messages
        raise GaussDetError(f"cannot read COLMAP model ({e})", folder) from None
    cams = []
    for _, im in sorted(rec.images.items(), key=lambda kv: kv[1].name):
        cam = rec.cameras[im.camera_id]
        model = cam.model.name
        if model not in _COLMAP_PINHOLE_LIKE:
            raise GaussDetError(
                f"camera {im.camera_id} uses model {model}; supported: {', '.join(sorted(_COLMAP_PINHOLE_LIKE))}",
                folder,
            )
        vm = np.eye(4)
        vm[:3, :4] = np.asarray(im.cam_from_world().matrix(), np.float64)
        p = list(map(float, cam.params))
        dist = {}
        if model == "SIMPLE_RADIAL":
            dist = {"k1": p[3]}
        elif model == "RADIAL":
            dist = {"k1": p[3], "k2": p[4]}
        elif model == "OPENCV":
            dist = dict(zip(("k1", "k2", "p1", "p2"), p[4:8]))
        K = np.asarray(cam.calibration_matrix(), np.float64)
        cams.append(Camera(Path(im.name).stem, vm, K, int(cam.width), int(cam.height), im.name, dist))
    if not cams:
        raise GaussDetError("COLMAP model has no images", folder)
    _check_unique(cams, folder)
    return cams


_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def read_transforms(path: Path, data: dict | None = None) -> list[Camera]:
    """nerfstudio / Blender ``transforms.json``: camera-to-world in OpenGL axes."""
    if data is None:
        data = json.loads(Path(path).read_text())
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise GaussDetError("transforms file has no frames", path)
    cams = []
    for i, fr in enumerate(frames):
        get = lambda k, d=None: fr.get(k, data.get(k, d))  # noqa: E731  per-frame overrides
        try:
            c2w = np.asarray(fr["transform_matrix"], np.float64)
            w, h = int(get("w")), int(get("h"))
            if get("fl_x") is not None:
                fx = float(get("fl_x"))
                fy = float(get("fl_y", fx))
            elif get("camera_angle_x") is not None:  # Blender synthetic format
                fx = fy = 0.5 * w / np.tan(0.5 * float(get("camera_angle_x")))
            else:
                raise KeyError("fl_x or camera_angle_x")
            cx, cy = float(get("cx", w / 2)), float(get("cy", h / 2))
            file_path = str(fr["file_path"])
        except (KeyError, TypeError, ValueError) as e:
            raise GaussDetError(f"frame {i} is malformed (missing or bad {e})", path) from None
        model = get("camera_model", "OPENCV")
        if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
            raise GaussDetError(f"frame {i}: camera_model {model} is not supported (pinhole models only)", path)
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0, 0, 0, 1]])
        if c2w.shape != (4, 4):
            raise GaussDetError(f"frame {i}: transform_matrix must be 4x4", path)
        vm = np.linalg.inv(c2w @ _GL_TO_CV)
        dist = {k: float(get(k)) for k in ("k1", "k2", "k3", "k4", "p1", "p2") if get(k) not in (None, 0, 0.0)}
        cams.append(Camera(Path(file_path).stem, vm, intrinsics(fx, fy, cx, cy), w, h, file_path, dist))
    _check_unique(cams, path)
    return cams


def _check_unique(cams: list[Camera], path) -> None:
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[:3]
        raise GaussDetError(f"duplicate camera names: {', '.join(dup)}", path)
