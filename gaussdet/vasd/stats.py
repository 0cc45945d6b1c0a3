"""Per-view validity, significance and visibility of every instance group."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from gaussdet.errors import READ_ERRORS, ConfigError, GaussDetError
from gaussdet.render.rasterize import isolated_group_weights, rasterize
from gaussdet.render.view import camera_tensors
from gaussdet.utils.atomic import save_npz
from gaussdet.vasd.repair import RepairConfig

DEFAULT_KS = (20, 40, 60, 80, 120, 0)  # 0 = all views (|V|)


LABEL_MAPS = ("boxes", "masks")


@dataclass(frozen=True)
class VASDConfig:
    """Parameters of view filtering and VASD. Defaults: the best measured setting (see
    README); :meth:`paper` gives the paper's choices.

    opacity_threshold / significance_threshold: a Gaussian votes in a view only above
    both (0.1, 0.2); ks: the top-K ensemble, 0 meaning |V| (K > |V| clamps);
    sbr: keep background votes (Semantic Background Regulariser);
    occlusion_aware: significance from the full-scene render instead of the
    isolated-groups render, so Gaussians hidden behind other objects do not vote;
    repair: split groups whose Gaussians' label votes disagree (``vasd/repair.py``,
    None = off); label_maps: ``masks`` paints a detection's instance mask where the
    detector gives one (beyond the paper, measured and not the default), ``boxes`` always
    its box (the paper's). The first two are beyond the paper. label_space: ``all`` (every
    label painted into one label map, the paper's method) or ``single`` (each label's VASD from
    its own boxes alone, the query and the background: the paper's single-label ablation).
    label_nms: where boxes of different labels overlap by more than this IoU, the label map
    paints the higher-scoring only (beyond the paper; None = off, every box painted).
    """

    opacity_threshold: float = 0.1
    significance_threshold: float = 0.2
    ks: tuple[int, ...] = DEFAULT_KS
    sbr: bool = True
    occlusion_aware: bool = True
    repair: RepairConfig | None = field(default_factory=RepairConfig)
    label_maps: str = "boxes"  # masks cost 0.010 LeRF-OVS on a dense seed (docs/benchmarks.md): not the default
    label_space: str = "all"
    label_nms: float | None = None

    def __post_init__(self):
        if self.label_maps not in LABEL_MAPS:
            raise ConfigError(f"label_maps must be one of {', '.join(LABEL_MAPS)}, got '{self.label_maps}'")
        if self.label_space not in ("all", "single"):
            raise ConfigError(f"label_space must be 'all' or 'single', got '{self.label_space}'")
        if self.label_nms is not None and not 0 < self.label_nms <= 1:
            raise ConfigError(f"label_nms must be an IoU in (0, 1] or None (off), got {self.label_nms}")
        if not self.ks or any(k < 0 for k in self.ks):
            raise ConfigError(f"ks must be non-empty, each >= 0 (0 = all views), got {self.ks}")
        if not (0 <= self.significance_threshold < 1 and 0 <= self.opacity_threshold < 1):
            raise ConfigError("opacity and significance thresholds must be in [0, 1)")

    def paper(self) -> "VASDConfig":
        """The paper's choices: isolated-groups significance, groups as clustered."""
        return replace(self, occlusion_aware=False, repair=None, label_maps="boxes", label_nms=None)

    @property
    def masks(self) -> bool:
        """Whether label maps paint instance masks where detections carry them."""
        return self.label_maps == "masks"


@dataclass
class ViewStats:
    """For one grouping level. Per view v: ``gid[v]`` valid Gaussian indices, ``px[v]``,
    ``py[v]`` floored centres (image pixels), ``sig[v]`` significance; ``visibility``
    [V, G] s_iv; ``boxes`` [V, G, 4] the box of each group's valid footprints (for the
    bbox baseline), NaN where invisible."""

    level: str
    view_names: list[str]
    sizes: list[tuple[int, int]]
    group_ids: np.ndarray
    gid: list[np.ndarray]
    px: list[np.ndarray]
    py: list[np.ndarray]
    sig: list[np.ndarray]
    visibility: np.ndarray
    boxes: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def num_groups(self) -> int:
        return self.visibility.shape[1]


def compute_view_stats(st, cameras, group_ids: np.ndarray, level: str, cfg: VASDConfig = VASDConfig(),
                       progress: bool = True) -> ViewStats:
    """One level's view statistics: :func:`compute_levels_view_stats` for one level."""
    return compute_levels_view_stats(st, cameras, {level: group_ids}, cfg, progress)[level]


def compute_levels_view_stats(st, cameras, levels: dict[str, np.ndarray], cfg: VASDConfig = VASDConfig(),
                              progress: bool = True) -> dict[str, ViewStats]:
    """Every level's view statistics from one render per view (never one per group).

    With occlusion-aware significance (the default) a view's significance is the
    full-scene render's and does not depend on the groups, so one render serves every
    level; isolated-groups significance (the paper's) takes one pass per view and level.

    Args:
        st: SceneTensors of the scene; cameras: the views with label maps.
        levels: level name -> [N] int group per Gaussian (-1 = none; such Gaussians
            never vote).
    Returns:
        level name -> :class:`ViewStats`.
    """
    n = len(st)
    opaque = st.opacities.cpu().numpy() > cfg.opacity_threshold
    outs, gts, sizes = {}, {}, {}
    for level, group_ids in levels.items():
        gids = np.asarray(group_ids)
        if gids.shape != (n,):
            raise GaussDetError(f"group ids cover {len(gids)} Gaussians but the scene has {n}")
        G = int(gids.max()) + 1 if (gids >= 0).any() else 0
        if G == 0:
            raise GaussDetError(f"level '{level}' has no instance groups")
        gts[level] = torch.as_tensor(gids, device=st.means.device)
        sizes[level] = np.maximum(np.bincount(gids[gids >= 0], minlength=G), 1).astype(np.float64)
        outs[level] = ViewStats(level, [c.name for c in cameras], [(c.width, c.height) for c in cameras], gids,
                                [], [], [], [], np.zeros((len(cameras), G), np.float32),
                                np.full((len(cameras), G, 4), np.nan, np.float32),
                                meta={"opacity_threshold": cfg.opacity_threshold,
                                      "significance_threshold": cfg.significance_threshold,
                                      "occlusion_aware": cfg.occlusion_aware})
    names = ", ".join(outs)
    # Only significances above the threshold are used, so pixels may stop there.
    thr = cfg.significance_threshold
    one = torch.zeros(n, dtype=torch.long, device=st.means.device)  # every Gaussian in one group
    for v, cam in enumerate(tqdm(cameras, desc=f"VASD: views (level{'s' * (len(outs) > 1)} {names})", unit="view",
                                 disable=not progress)):
        vm, K = camera_tensors(cam, st.means.dtype, st.means.device)
        if cfg.occlusion_aware:
            cands = _candidates(cam, _scene_significance(st, one, vm, K, cam, thr), opaque, thr)
        for level, out in outs.items():
            if not cfg.occlusion_aware:
                cands = _candidates(cam, isolated_group_weights(st.means, st.quats, st.scales, st.opacities, gts[level],
                                                                vm, K, cam.width, cam.height, min_weight=thr,
                                                                near_plane=st.near_plane), opaque, thr)
            _add_view(out, v, cam, cands, sizes[level])
    return outs


def _scene_significance(st, one, vm, K, cam, threshold: float):
    """The full-scene render's per-Gaussian max weight, exact wherever it exceeds
    ``threshold``. A pixel's later Gaussians weigh at most its transmittance, so on the
    CPU its pixels stop once that falls to the threshold: the isolated pass with every
    Gaussian in one group (``one``: [N] zeros), which skips the deep rows a plain render
    composites."""
    if st.means.is_cuda:
        return rasterize(st.means, st.quats, st.scales, st.opacities, None, vm, K, cam.width, cam.height,
                         near_plane=st.near_plane)
    return isolated_group_weights(st.means, st.quats, st.scales, st.opacities, one, vm, K, cam.width, cam.height,
                                  min_weight=threshold, near_plane=st.near_plane)


def _candidates(cam, r, opaque: np.ndarray, threshold: float):
    """The level-independent filters of paper 4.3 on one view's render ``r``: the opaque
    Gaussians above the significance threshold whose projected centre lies in the image.
    Returns (indices [C], centres [C, 2], significances [C], radii [C, 2])."""
    sig_all = r.max_weight.cpu().numpy()
    cand = np.nonzero(sig_all > threshold)[0]  # few of N: the other tests run on these alone
    m2, radii = r.means2d.cpu().numpy()[cand], r.radii.cpu().numpy()[cand]
    ok = (opaque[cand] & (m2[:, 0] >= 0) & (m2[:, 0] < cam.width) & (m2[:, 1] >= 0) & (m2[:, 1] < cam.height)
          & (radii[:, 0] > 0) & (radii[:, 1] > 0))
    return cand[ok], m2[ok], sig_all[cand[ok]], radii[ok]


def _add_view(out: ViewStats, v: int, cam, cands, sizes: np.ndarray) -> None:
    """One view's valid Gaussians of ``out``'s groups (:func:`_candidates` of a group),
    appended to ``out``. sizes: [G] Gaussians a group (>= 1)."""
    gids, G = out.group_ids, out.num_groups
    cand, m2, sig, radii = cands
    keep = gids[cand] >= 0
    idx = cand[keep].astype(np.int32)
    m2, sig, ext = m2[keep], sig[keep], radii[keep]
    out.gid.append(idx)
    out.px.append(np.floor(m2[:, 0]).astype(np.int32))
    out.py.append(np.floor(m2[:, 1]).astype(np.int32))
    out.sig.append(sig.astype(np.float32))
    gv = gids[idx]
    out.visibility[v] = np.bincount(gv, minlength=G) / sizes
    if len(idx):
        x1, y1 = m2[:, 0] - ext[:, 0], m2[:, 1] - ext[:, 1]
        x2, y2 = m2[:, 0] + ext[:, 0], m2[:, 1] + ext[:, 1]
        bx = out.boxes[v]
        for arr, col, fn in ((x1, 0, np.fmin), (y1, 1, np.fmin), (x2, 2, np.fmax), (y2, 3, np.fmax)):
            tmp = np.full(G, np.nan)
            fn.at(tmp, gv, arr)
            bx[:, col] = tmp
        bx[:, [0, 2]] = np.clip(bx[:, [0, 2]], 0, cam.width)
        bx[:, [1, 3]] = np.clip(bx[:, [1, 3]], 0, cam.height)


def save_view_stats(path: str | Path, vs: ViewStats) -> None:
    counts = np.array([len(a) for a in vs.gid], np.int64)
    save_npz(path, level=np.array(vs.level), view_names=np.array(json.dumps(vs.view_names)),
             sizes=np.array(vs.sizes, np.int32), group_ids=vs.group_ids.astype(np.int32), counts=counts,
             gid=np.concatenate(vs.gid) if vs.gid else np.zeros(0, np.int32),
             px=np.concatenate(vs.px) if vs.px else np.zeros(0, np.int32),
             py=np.concatenate(vs.py) if vs.py else np.zeros(0, np.int32),
             sig=np.concatenate(vs.sig) if vs.sig else np.zeros(0, np.float32),
             visibility=vs.visibility, boxes=vs.boxes, meta=np.array(json.dumps(vs.meta)))


def load_view_stats(path: str | Path) -> ViewStats:
    try:
        z = np.load(path)
        counts = z["counts"]
        splits = np.cumsum(counts)[:-1]
        return ViewStats(str(z["level"]), json.loads(str(z["view_names"])), [tuple(s) for s in z["sizes"].tolist()],
                         z["group_ids"], np.split(z["gid"], splits), np.split(z["px"], splits),
                         np.split(z["py"], splits), np.split(z["sig"], splits), z["visibility"], z["boxes"],
                         json.loads(str(z["meta"])))
    except READ_ERRORS as e:
        raise GaussDetError(f"not a VASD view-statistics file ({e})", path) from None
