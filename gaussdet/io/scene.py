"""A scene folder as trainers write it: Gaussians + cameras + images.

Layouts understood:

* INRIA / LaGa / OpenGaussian output: ``cameras.json`` and
  ``point_cloud/iteration_*/point_cloud.ply`` (highest iteration unless ``iteration``),
  images in ``SCENE/images`` or ``images=``.
* A COLMAP dataset folder (``sparse/0``) or a ``transforms.json`` plus ``ply=``.
* A bare splat file in any format :mod:`gaussdet.io.splats` reads (``.ply``,
  ``.compressed.ply``, ``.sog``, ``meta.json``, ``.spz``, ``.splat``, ``.ksplat``):
  Gaussians only, no cameras.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image, UnidentifiedImageError

from gaussdet.errors import ConfigError, GaussDetError
from gaussdet.io import trainers
from gaussdet.io.cameras import Camera, check_cameras, load_cameras
from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.splats import detect_format, is_splat_path, read_gaussians
from gaussdet.utils.params import Integer, validate

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG")
PLY_NAMES = ("point_cloud.ply", "scene_point_cloud.ply", "point_cloud.compressed.ply", "point_cloud.spz",
             "point_cloud.sog", "point_cloud.splat", "point_cloud.ksplat")


@dataclass(frozen=True)
class SceneConfig:
    """Where a scene is and how to open it (the options of :func:`load_scene`).

    path: a scene folder or a bare splat file (any format of :mod:`gaussdet.io.splats`); iteration: ``point_cloud/iteration_N``
    (default: the highest); images: the image folder (default ``PATH/images``); ply: the
    Gaussians when ``path`` is a COLMAP or nerfstudio dataset; dataparser_transforms:
    nerfstudio's (default: found next to the PLY); gsplat_normalize: the PLY is in
    gsplat's normalised world (automatic for ``ckpt_*.pt``); downscale: use
    ``images_<d>`` and scale the intrinsics; drop_invalid: drop Gaussians with NaN/Inf
    values instead of refusing the file; cameras: a camera file (INRIA ``cameras.json``,
    ``transforms.json`` or a COLMAP model folder) to use instead of the folder's own, or
    with a bare splat file.
    """

    path: str
    iteration: int | None = None
    images: str | None = None
    ply: str | None = None
    dataparser_transforms: str | None = None
    gsplat_normalize: bool | None = None
    downscale: int = 1
    drop_invalid: bool = False
    cameras: str | None = None

    def __post_init__(self):
        validate(self, {"downscale": Integer(1), "iteration": Integer(0, none="None (the highest)")})


@dataclass
class Scene:
    """Gaussians, cameras (sorted by name) and where the images are.

    Build one from files with :func:`open_scene`, or directly from a
    :class:`GaussianModel` and a list of :class:`Camera` (no files needed).
    ``source`` is the :class:`SceneConfig` it was opened with (None in memory).
    """

    gaussians: GaussianModel
    cameras: list[Camera]
    root: Path | None = None
    ply_path: Path | None = None
    images_dir: Path | None = None
    meta: dict = field(default_factory=dict)
    source: SceneConfig | None = None

    def __post_init__(self):
        check_cameras(self.cameras, self.root or "scene")

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name or c.image_name == name:
                return c
        known = ", ".join(c.name for c in self.cameras[:5])
        raise GaussDetError(f"no camera named '{name}' (cameras: {known}{', ...' if len(self.cameras) > 5 else ''})")

    def image_path(self, cam: Camera) -> Path:
        """The image file of ``cam``; a one-line error if there is none."""
        if self.images_dir is None:
            raise GaussDetError(f"no image folder for camera '{cam.name}' (give --images)")
        cands = [self.images_dir / cam.image_name] if cam.image_name else []
        cands += [self.images_dir / Path(cam.image_name).name] if cam.image_name else []
        cands += [self.images_dir / f"{cam.name}{ext}" for ext in IMAGE_EXTS]
        for p in cands:
            if p.is_file():
                return p
        raise GaussDetError(f"camera '{cam.name}' has no image", self.images_dir)

    def load_image(self, cam: Camera) -> np.ndarray:
        """[H, W, 3] uint8 RGB image of ``cam``, resized to the camera size if needed."""
        return read_image(self.image_path(cam), (cam.width, cam.height))

    def check_images(self) -> None:
        for c in self.cameras:
            self.image_path(c)


def read_image(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            if size is not None and im.size != tuple(size):
                im = im.resize(tuple(size), Image.BILINEAR)
            return np.asarray(im, np.uint8).copy()
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise GaussDetError(f"unreadable image ({type(e).__name__}: {e})", path) from None


def find_ply(root: Path, iteration: int | None = None) -> Path:
    pc = root / "point_cloud"
    if not pc.is_dir():
        raise GaussDetError("no point_cloud/ folder (expected point_cloud/iteration_*/point_cloud.ply)", root)
    its = []
    for d in pc.iterdir():
        m = re.fullmatch(r"iteration_(\d+)", d.name)
        if m and d.is_dir() and any((d / n).is_file() for n in PLY_NAMES):
            its.append((int(m.group(1)), d))
    if not its:
        raise GaussDetError("no point_cloud/iteration_*/point_cloud.ply found", root)
    if iteration is not None:
        match = [d for it, d in its if it == iteration]
        if not match:
            raise GaussDetError(f"no iteration_{iteration} (have {sorted(i for i, _ in its)})", pc)
        d = match[0]
    else:
        d = max(its)[1]
    return next(d / n for n in PLY_NAMES if (d / n).is_file())


def load_scene(
    path: str | os.PathLike,
    *,
    iteration: int | None = None,
    images: str | os.PathLike | None = None,
    ply: str | os.PathLike | None = None,
    drop_invalid: bool = False,
    dataparser_transforms: str | os.PathLike | None = None,
    gsplat_normalize: bool | None = None,
    downscale: int = 1,
    cameras: str | os.PathLike | None = None,
) -> Scene:
    """Open a scene folder (or a bare PLY). See the module docstring for layouts.

    nerfstudio: ``transforms.json`` + ``ply=`` the ``ns-export`` PLY; the cameras are
    moved into the PLY's frame with ``dataparser_transforms`` (found next to the PLY or in
    the folder when not given). gsplat: ``ply=`` a ``ckpt_*.pt`` checkpoint (or its PLY
    export with ``gsplat_normalize=True``) and the dataset's COLMAP model; the cameras get
    gsplat's world normalisation. ``downscale`` picks ``images_<d>`` and scales K.
    """
    path = Path(path)
    if not path.exists():
        raise GaussDetError("no such file or folder", path)
    if path.is_file():
        fmt = detect_format(path)
        g = read_gaussians(path, drop_invalid=drop_invalid, format=fmt)
        meta = {"gaussians_format": fmt, "camera_source": None}
        cams = []
        if cameras is not None:
            cams = sorted(load_cameras(Path(cameras)), key=lambda c: c.name)
            meta["camera_source"] = str(cameras)
        if downscale > 1:
            cams = trainers.scaled_images(cams, downscale)
        images_dir = None
        if images is not None:
            images_dir = Path(images)
            if not images_dir.is_dir():
                raise GaussDetError("image folder not found", images_dir)
        return Scene(g, cams, root=path.parent, ply_path=path, images_dir=images_dir, meta=meta)

    if ply is not None:
        ply_path = Path(ply)
    elif (path / "point_cloud").is_dir():
        ply_path = find_ply(path, iteration)
    elif list((path / "ckpts").glob("ckpt_*_rank*.pt")):
        ply_path = sorted((path / "ckpts").glob("ckpt_*_rank*.pt"), key=lambda p: int(p.name.split("_")[1]))[-1]
    else:
        # a folder holding cameras and one splat file beside them (a phone app's export)
        found = sorted(p for p in path.iterdir() if p.is_file() and is_splat_path(p) and p.name != "meta.json")
        if len(found) != 1:
            what = f"{len(found)} splat files ({', '.join(p.name for p in found[:4])})" if found else "no splat file"
            raise GaussDetError(f"no Gaussians: no point_cloud/iteration_*/point_cloud.ply and {what} here "
                                "(give --ply)", path)
        ply_path = found[0]
    if ply_path.suffix == ".pt":
        gaussians = trainers.read_gsplat_checkpoint(ply_path)
        if gsplat_normalize is None:
            gsplat_normalize = True
        gaussians = gaussians.checked(ply_path, drop_invalid)
    else:
        fmt = detect_format(ply_path)
        gaussians = read_gaussians(ply_path, drop_invalid=drop_invalid, format=fmt)

    cam_src = Path(cameras) if cameras is not None else None
    for cand in () if cam_src is not None else ("cameras.json", "transforms.json", "transforms_train.json"):
        if (path / cand).is_file():
            cam_src = path / cand
            break
    if cam_src is None and cameras is None:
        for sub in (path / "sparse" / "0", path / "sparse", path):
            if (sub / "cameras.bin").is_file() or (sub / "cameras.txt").is_file():
                cam_src = sub
                break
    cameras = sorted(load_cameras(cam_src), key=lambda c: c.name) if cam_src is not None else []
    meta = {"camera_source": str(cam_src) if cam_src else None,
            "gaussians_format": "gsplat checkpoint" if ply_path.suffix == ".pt" else fmt}
    if cam_src is not None and cam_src.name.startswith("transforms"):
        dp = Path(dataparser_transforms) if dataparser_transforms else next(
            (p for p in (ply_path.parent / "dataparser_transforms.json", path / "dataparser_transforms.json") if p.is_file()),
            None)
        if dp is not None:
            cameras = trainers.apply_similarity(cameras, trainers.read_dataparser_transforms(dp))
            meta["frame"] = f"nerfstudio dataparser frame ({dp})"
    if gsplat_normalize:
        if cam_src is None or cam_src.name.endswith(".json"):
            raise GaussDetError("gsplat normalisation needs the dataset's COLMAP model (sparse/0)", path)
        pts = np.array([p.xyz for p in pycolmap.Reconstruction(str(cam_src)).points3D.values()], np.float64)
        A = trainers.gsplat_normalization(cameras, pts if len(pts) else None)
        cameras = trainers.apply_similarity(cameras, A)
        meta["frame"] = "gsplat normalised world (recovered from the COLMAP model)"
        meta["normalization"] = A.tolist()
    if downscale > 1:
        cameras = trainers.scaled_images(cameras, downscale)

    sub = f"images_{downscale}" if downscale > 1 else "images"
    if images is not None:
        images_dir = Path(images)
        if not images_dir.is_dir():
            raise GaussDetError("image folder not found", images_dir)
    else:
        images_dir = path / sub if (path / sub).is_dir() else None
    return Scene(gaussians, cameras, root=path, ply_path=ply_path, images_dir=images_dir, meta=meta)


def open_scene(path: str | os.PathLike | SceneConfig, **options) -> Scene:
    """Open a trained scene as the CLI does: ``open_scene("output/garden")`` or
    ``open_scene(SceneConfig(...))``; keyword options are :class:`SceneConfig`'s fields.
    The returned scene remembers its ``source`` so a run can open it again."""
    cfg = path if isinstance(path, SceneConfig) else SceneConfig(str(path), **options)
    if isinstance(path, SceneConfig) and options:
        raise ConfigError("give either a SceneConfig or keyword options, not both")
    scene = load_scene(cfg.path, iteration=cfg.iteration, images=cfg.images, ply=cfg.ply,
                       drop_invalid=cfg.drop_invalid, dataparser_transforms=cfg.dataparser_transforms,
                       gsplat_normalize=cfg.gsplat_normalize, downscale=cfg.downscale, cameras=cfg.cameras)
    scene.source = cfg
    return scene
