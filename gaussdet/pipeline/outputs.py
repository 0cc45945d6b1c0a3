"""What a run leaves for people: per-query scores, the selected Gaussians as splat files,
binary masks at any camera and overlays on the images; and :class:`Selection`, one
text's answer in the Python API.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera, load_cameras
from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.splats import write_gaussians
from gaussdet.query.score import QueryResult
from gaussdet.render.view import render_view

MASK_THRESHOLD = 0.5  # a pixel is in a query's mask when the selection gives >= half its weight
OVERLAY_VIEWS = 3


@dataclass
class Selection:
    """The Gaussians a text selects.

    gaussians: [N] bool; scores: [N] float32 filtered score in [0, 1];
    group_scores: level -> [G] the groups' scores before thresholding. A text the scene
    does not hold selects nothing: ``empty`` is True and ``reason`` says why.
    """

    text: str
    gaussians: np.ndarray
    scores: np.ndarray
    group_scores: dict
    pipeline: object = field(repr=False)  # the Pipeline that answered
    reason: str | None = None  # why nothing is selected (None when something is)

    @property
    def empty(self) -> bool:
        """True when nothing in the scene answers the text (see :attr:`reason`)."""
        return not bool(self.gaussians.any())

    @property
    def model(self) -> GaussianModel:
        """The selected Gaussians as a model of their own."""
        return self.pipeline.scene.gaussians.subset(self.gaussians)

    @property
    def rest(self) -> GaussianModel:
        """The scene without the selection (the "delete the vase" edit)."""
        return self.pipeline.scene.gaussians.subset(~self.gaussians)

    def save(self, path, remove: bool = False, format: str | None = None) -> Path:
        """Write the selected Gaussians (``remove=True``: every other Gaussian) in the
        format the name asks for (``.ply``, ``.compressed.ply``, ``.spz``, ``.sog``) or
        ``format``; atomically. An input of the run is never written over."""
        self.pipeline.check_not_an_input(path)
        return write_gaussians(path, self.rest if remove else self.model, format)

    def save_ply(self, path) -> Path:
        """Write the selected Gaussians as an INRIA PLY (opens in any 3DGS viewer)."""
        return self.save(path, format="ply")

    def render(self, camera: Camera | str, threshold: float = MASK_THRESHOLD) -> np.ndarray:
        """[H, W] bool mask of the selection in ``camera`` (a Camera or a camera name),
        rendered with the full scene so occluders count."""
        cam = self.pipeline.scene.camera(camera) if isinstance(camera, str) else camera
        st = self.pipeline.scene_tensors
        sel = torch.as_tensor(self.gaussians.astype(np.float32), device=st.means.device)[:, None]
        img = render_view(st, cam, features=sel).colors.cpu().numpy()
        return img[..., 0] >= threshold



class Outputs:
    """The pipeline's outputs (a part of :class:`~gaussdet.pipeline.Pipeline`)."""

    def write_outputs(self, results: dict[str, QueryResult], views: list[str] | None = None,
                      scores: bool = True, segments: bool = True) -> None:
        t = time.perf_counter()
        views = views or list(self.config.views or [cam.name for cam in self.scene.cameras])
        for q, r in results.items():
            if scores:
                self.store.save_scores(q, r.scores)
            if segments:
                self.store.save_segment(q, self.scene.gaussians.subset(r.selected), self.config.segment_format)
        self.render_masks(results, views)
        self._time("outputs", t)

    def cameras_from(self, path, names: list[str] | None = None) -> list[Camera]:
        """Cameras of another camera file (``cameras.json``, ``transforms.json``, a COLMAP
        model), in the scene's frame: novel views, or a bare splat's original captures.
        ``names``: only these (each must be in the file)."""
        cams = sorted(load_cameras(path), key=lambda c: c.name)
        if not cams:
            raise GaussDetError("the camera file holds no camera", path)
        if names is not None:
            by = {c.name: c for c in cams}
            missing = [n for n in names if n not in by]
            if missing:
                raise GaussDetError(f"no camera named '{missing[0]}' in the camera file", path)
            cams = [by[n] for n in names]
        return cams

    def render_masks(self, results: dict[str, QueryResult], views: list[str | Camera], root: Path | None = None,
                     overlays: bool = True) -> None:
        """Masks of every query in ``views`` (names of the scene's cameras, or
        :class:`Camera` objects from anywhere) under ``root`` (default OUT/masks): all
        queries of a view in one render, one channel per query (selected = 1); the same
        rule at every camera."""
        queries = list(results)
        if not queries:
            return
        st = self.scene_tensors
        sel = torch.as_tensor(np.stack([results[q].selected for q in queries], 1).astype(np.float32),
                              device=st.means.device)
        local = [qi for qi, q in enumerate(queries) if self.is_view_dependent(q)]
        for vi, view in enumerate(tqdm(views, desc="rendering query masks", unit="view", disable=not self.progress)):
            cam = view if isinstance(view, Camera) else self.scene.camera(view)
            if local:  # view-dependent sentences: this view's own answer
                sel = sel.clone()
                for qi in local:
                    sel[:, qi] = torch.as_tensor(self.view_answer(queries[qi], cam).selected, device=sel.device)
            img = render_view(st, cam, features=sel).colors.cpu().numpy()
            rgb = None
            if overlays and vi < OVERLAY_VIEWS and not isinstance(view, Camera):
                try:
                    rgb = self.scene.load_image(cam)
                except GaussDetError:
                    rgb = None
            for qi, q in enumerate(queries):
                m = img[..., qi] >= MASK_THRESHOLD
                self.store.save_mask(cam.name, q, m, root)
                if rgb is not None:
                    self.store.save_overlay(q, cam.name, overlay(rgb, m))


def overlay(rgb: np.ndarray, mask: np.ndarray, color=(255, 40, 40), alpha: float = 0.55) -> np.ndarray:
    """The mask over the image: tinted inside, outlined."""
    out = rgb.astype(np.float32).copy()
    out[mask] = (1 - alpha) * out[mask] + alpha * np.array(color, np.float32)
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    out[edge] = color
    return out.astype(np.uint8)
