"""The model views: which of the candidate cameras SAM and the detector are run on.

A run's cost is its model calls (one SAM pass per image, one detector call per image
and prompt), so the views stage chooses, among candidate cameras, the ``count`` views
that cover the scene's opaque Gaussians best:

* a Gaussian is *seen* in a view when its maximum blending weight there (``alpha * T``,
  the renderer's significance) is at least ``weight_threshold``;
* each opaque Gaussian should be seen in ``min_views`` views; a view's gain is the summed
  weight of the Gaussians it sees that still lack views;
* a view whose direction from the scene's centre is within ``min_angle`` degrees of a
  chosen one counts for less (views spread rather than cluster).

Greedy in that gain, ties to the first candidate: deterministic. Its artifact is
``OUT/views.json`` (:class:`ViewSelection`): the candidates, the chosen ``model_views`` in
the order chosen, and the coverage reached (share of the opaque Gaussians any candidate
sees that the chosen views see in >= 1 and >= 3 views).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera
from gaussdet.render.view import SceneTensors, render_view
from gaussdet.utils.atomic import write_json
from gaussdet.utils.params import Integer, Real, validate


@dataclass(frozen=True)
class ViewsConfig:
    """How the model views are chosen.

    count: views to choose (None: every candidate). min_views: views each Gaussian should
    be seen in. weight_threshold: the blending weight that counts as seen.
    opacity_threshold: the Gaussians that count (the opaque ones). min_angle: degrees
    between view directions below which two views count as one direction. max_side:
    candidates are rendered at most this many pixels on their longer side.
    """

    count: int | None = None
    min_views: int = 3
    weight_threshold: float = 0.1
    opacity_threshold: float = 0.5
    min_angle: float = 15.0
    max_side: int = 256

    _constraints = {"count": Integer(1, none="all"), "min_views": Integer(1),
                    "weight_threshold": Real(0, 1, "neither"), "opacity_threshold": Real(0, 1, "left"),
                    "min_angle": Real(0, 180, "left", unit="degrees"), "max_side": Integer(16)}

    def __post_init__(self):
        validate(self, self._constraints, {"count": "the number of model views"})


@dataclass
class ViewSelection:
    """What the views stage chose (``OUT/views.json``)."""

    candidates: list[str]
    model_views: list[str]  # in the order chosen
    coverage: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    generated: dict = field(default_factory=dict)  # generated views: framing, families (gaussdet.views.generate)
    mask_views: list[str] | None = None  # the views the mask source sees (a run's budgets: gaussdet.pipeline)
    detect_views: list[str] | None = None  # the views the detector sees

    def save(self, path: str | os.PathLike) -> None:
        write_json(path, asdict(self))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ViewSelection":
        try:
            d = json.loads(Path(path).read_text())
            sel = cls(list(d["candidates"]), list(d["model_views"]), dict(d.get("coverage", {})),
                      dict(d.get("config", {})), dict(d.get("generated", {})),
                      *(None if d.get(k) is None else list(d[k]) for k in ("mask_views", "detect_views")))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise GaussDetError(f"not a views.json ({type(e).__name__}: {e})", path) from None
        if not set(sel.model_views) <= set(sel.candidates):
            raise GaussDetError("views.json lists model views that are not candidates", path)
        return sel


def choose_views(st: SceneTensors, cameras: list[Camera], config: ViewsConfig = ViewsConfig(),
                 progress: bool = False, desc: str = "views: coverage") -> ViewSelection:
    """Choose ``config.count`` of ``cameras`` by coverage of the opaque Gaussians (see
    the module docstring). ``st``: the scene's tensors ([N] Gaussians); every camera is
    rendered once, downscaled to ``config.max_side``."""
    names = [c.name for c in cameras]
    if not cameras:
        raise GaussDetError("no candidate views to choose from")
    count = len(cameras) if config.count is None else min(config.count, len(cameras))
    opaque = st.opacities.detach().cpu().numpy() >= config.opacity_threshold
    if not opaque.any():
        raise GaussDetError(f"no Gaussian has opacity >= {config.opacity_threshold}: nothing for the views to see")
    seen_idx, seen_w = [], []
    for cam in tqdm(cameras, desc=desc, unit="view", disable=not progress):
        s = min(1.0, config.max_side / max(cam.width, cam.height))
        with torch.no_grad():
            w = render_view(st, cam.scaled(s) if s < 1 else cam).max_weight.cpu().numpy()
        keep = np.flatnonzero(opaque & (w >= config.weight_threshold))
        seen_idx.append(keep)
        seen_w.append(np.minimum(w[keep], 1.0).astype(np.float64))
    visible = np.zeros(len(opaque), bool)
    for k in seen_idx:
        visible[k] = True
    if not visible.any():
        raise GaussDetError("no candidate view sees any opaque Gaussian (all behind the cameras or too small)")
    order = _greedy(seen_idx, seen_w, _directions(st, cameras, visible), count, config)
    chosen = [names[i] for i in order]
    cov = {"opaque_gaussians": int(opaque.sum()), "seen_by_candidates": int(visible.sum()),
           **_coverage(seen_idx, order, visible, "chosen"),
           **_coverage(seen_idx, range(len(cameras)), visible, "candidates")}
    return ViewSelection(names, chosen, cov, asdict(config))


def _directions(st: SceneTensors, cameras: list[Camera], visible: np.ndarray) -> np.ndarray:
    """[V, 3] unit directions from the seen Gaussians' median to each camera."""
    centre = np.median(st.means.detach().cpu().numpy()[visible], axis=0)
    d = np.stack([c.center for c in cameras]) - centre
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _greedy(seen_idx, seen_w, dirs: np.ndarray, count: int, cfg: ViewsConfig) -> list[int]:
    n = max((int(k.max()) + 1 for k in seen_idx if len(k)), default=0)
    have = np.zeros(n, np.int32)
    chosen: list[int] = []
    left = list(range(len(seen_idx)))
    cos_min = math.cos(math.radians(cfg.min_angle))
    while len(chosen) < count:
        best, best_gain = left[0], -1.0
        for v in left:
            need = have[seen_idx[v]] < cfg.min_views
            gain = float(seen_w[v][need].sum())
            if chosen and cfg.min_angle > 0:
                # 1 beyond min_angle of every chosen view, falling to 0 at the same direction
                cos = float((dirs[chosen] @ dirs[v]).max())
                angle = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
                if cos > cos_min:
                    gain *= angle / cfg.min_angle
            if gain > best_gain:
                best, best_gain = v, gain
        chosen.append(best)
        left.remove(best)
        have[seen_idx[best]] += 1
    return chosen


def _coverage(seen_idx, views, visible: np.ndarray, name: str) -> dict:
    c = np.zeros(len(visible), np.int32)
    for v in views:
        c[seen_idx[v]] += 1
    ref = max(int(visible.sum()), 1)
    return {f"{name}_seen_ge1": round(float((c[visible] >= 1).sum()) / ref, 4),
            f"{name}_seen_ge3": round(float((c[visible] >= 3).sum()) / ref, 4)}
