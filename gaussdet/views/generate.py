"""Views made from the Gaussians alone: cameras and images for a bare splat file.

A splat downloaded or exported from an app often comes without its cameras. GaussDet
then makes its own (``gaussdet views SPLAT --out V``, or ``gaussdet run SPLAT`` without
cameras, into ``OUT/views/``):

1. **Framing** (:func:`frame_scene`): the opaque Gaussians inside their 1st-99th
   percentile box are the *bulk* (far outliers dropped); the cells of a grid over the
   bulk at least ``core_density`` as dense as its densest tenth, in touching parts that
   hold 5% of them or more, are the *dense core* (floaters and sparse background, walls
   and floors, do not set the framing). The up axis is the bulk's flattest direction
   (see :func:`frame_scene` for its sign) unless given.
2. **Candidates** (:func:`candidate_cameras`): *outside-in*, rings at several elevations
   and a dome top around the core's centre (denser rings when many views are kept: the
   outside-in candidates are about 1.5x the views kept, up to 4x the base rings), each
   at the distance where the core fills
   the frame (all of its box's opaque Gaussians inside, a margin kept) and, for a flat
   core (a table top, a floor with things on it), also at 0.65 of it, where small objects
   fill more pixels (a single object keeps the framing distance: closer views cut it);
   *inside-out*, from free points within the bulk (no opaque
   Gaussian within a clearance) looking outward, for rooms.
3. **Which to keep** is measured, not guessed: :func:`gaussdet.views.choose_views`
   renders every candidate once and keeps the ``count`` that cover the opaque Gaussians
   best (each seen in 3 views from spread directions). Outside-in views behind a wall,
   inside-out views facing a wall, and views of empty space cover little and are left.
4. **Images** (:func:`render_images`): the kept views rendered at ``size`` with the SH
   evaluated per view, written as PNG beside an INRIA ``cameras.json`` and ``views.json``
   (the candidates, the kept views in order, the coverage, the framing).

The folder is then a scene folder like any capture (``gaussdet run V --ply SPLAT``).
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.stats import skew
from tqdm import tqdm

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera, intrinsics, look_at, write_inria_cameras
from gaussdet.io.gaussians import GaussianModel
from gaussdet.render.view import SceneTensors, render_view, scene_tensors, to_uint8
from gaussdet.utils.atomic import save_png, write_text
from gaussdet.utils.log import logger
from gaussdet.utils.params import Integer, OneOf, Pair, Real, validate
from gaussdet.views.choose import ViewSelection, ViewsConfig, choose_views

UP_CHOICES = ("auto", "x", "y", "z", "-x", "-y", "-z")
_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
# (elevation in degrees, azimuths) of the outside-in rings; 90 is the dome's top
RINGS = ((-20.0, 8), (5.0, 16), (25.0, 16), (45.0, 12), (65.0, 8), (90.0, 1))
# Each outside-in direction at the framing distance; a flat core (a table top or a floor with
# things on it: at least FLAT times as wide, both ways, as it is tall) also gets one at
# CLOSE of it, where its small objects fill more pixels. Measured on the cluttered preset
# (seed 0, generated against captured views: LeRF-OVS 0.876 -> 0.957 of 0.958, Ref-LeRF
# 0.794 -> 0.880 of 0.888); a single object (the donut: 2.45 times as wide as tall) keeps
# the framing distance alone, since closer views cut it.
CLOSE = 0.65
FLAT = 4.0
INSIDE_POINTS = 6  # free points the inside-out views look out from
INSIDE_DIRECTIONS = ((0.0, 8), (-30.0, 4))  # (elevation, azimuths) from each
GRID = 48  # cells along the bulk's longest side, for the density of the core
SEEN_WARNING = 0.5  # below this share of the opaque Gaussians seen by any candidate, a warning
CORE_SAMPLE = 50_000  # core Gaussians used to frame a view (every one up to this)
# The candidate and framing rules' version, part of a run's generated-views key: raise it
# when they change, so an OUT/views/ made by an older rule is made again on resume
# (2: closer views for a flat core).
RULES_VERSION = 2


@dataclass(frozen=True)
class GenerateConfig:
    """How views are generated for a splat without cameras.

    count: views kept (what SAM and the detector see). size: (width, height) of the
    images. fov: horizontal field of view in degrees. up: the scene's up axis (``auto``
    or ``x``, ``-y``...). opacity_threshold: the Gaussians that count. core_density: the
    dense core's cells hold at least this share of the density of the densest tenth of
    the bulk (its Gaussians' cells' 90th percentile count). margin: share of the half-frame
    kept free around the core.
    """

    count: int = 48
    size: tuple[int, int] = (640, 480)
    fov: float = 60.0
    up: str = "auto"
    opacity_threshold: float = 0.5
    core_density: float = 0.25
    margin: float = 0.03

    _constraints = {"count": Integer(1), "size": Pair(Integer(16, 8192), "(width height)"),
                    "fov": Real(10, 150, unit="degrees"), "up": OneOf(UP_CHOICES),
                    "opacity_threshold": Real(0, 1, "left"), "core_density": Real(0, 1, "right"),
                    "margin": Real(0, 0.5, "left")}
    _names = {"count": "the number of views", "size": "the image size", "fov": "the field of view"}

    def __post_init__(self):
        if isinstance(self.size, list):  # from JSON
            object.__setattr__(self, "size", tuple(self.size))
        validate(self, self._constraints, self._names)


@dataclass
class Framing:
    """Where the scene is, as the generated views frame it.

    centre: [3] middle of the dense core; up: [3] unit up axis; up_rule: how it was
    chosen; core: [M, 3] a sample of the core's Gaussians; bulk_lo, bulk_hi: [3] the
    bulk's box; counts: Gaussians opaque / in the bulk / in the core.
    """

    centre: np.ndarray
    up: np.ndarray
    up_rule: str
    core: np.ndarray
    bulk_lo: np.ndarray
    bulk_hi: np.ndarray
    counts: dict = field(default_factory=dict)
    _bulk: np.ndarray | None = field(default=None, repr=False)
    core_radius: np.ndarray | None = field(default=None, repr=False)  # [M] footprint of each core sample
    flatness: float = 0.0  # the core's smaller horizontal span over its height (2nd-98th percentiles)

    def to_json(self) -> dict:
        r = lambda a: [round(float(x), 6) for x in a]  # noqa: E731
        lo, hi = np.percentile(self.core, [0, 100], axis=0) if len(self.core) else (self.centre, self.centre)
        return {"centre": r(self.centre), "up": r(self.up), "up_rule": self.up_rule, "core_lo": r(lo),
                "core_hi": r(hi), "bulk_lo": r(self.bulk_lo), "bulk_hi": r(self.bulk_hi),
                "flatness": round(float(self.flatness), 3), **self.counts}


@dataclass
class GeneratedViews:
    """What :func:`generate_views` made: the kept ``cameras`` (in candidate order), the
    views stage's ``selection`` over the candidates (its ``generated`` record holds the
    framing and each candidate's family), the ``folder``."""

    cameras: list[Camera]
    selection: ViewSelection
    folder: Path | None = None

    @property
    def framing(self) -> dict:
        return self.selection.generated["framing"]


def frame_scene(means: np.ndarray, opacities: np.ndarray, config: GenerateConfig = GenerateConfig(),
                scales: np.ndarray | None = None) -> Framing:
    """The bulk, dense core and up axis of a scene (see the module docstring).

    Args:
        means: [N, 3] Gaussian centres; opacities: [N] activated opacities;
        scales: [N, 3] linear scales (a splat's footprint reaches 2 sigma past its
            centre: the framing keeps that inside the image too).

    ``up="auto"``: the bulk's flattest principal direction. Snapped to a coordinate axis
    (within 25 degrees) it follows that axis's usual convention: ``+z`` (z-up trainers,
    nerfstudio, gsplat's normalised world); ``y`` points away from the denser side when
    the spread is clearly skewed (a floor or a table below), else ``-y`` (COLMAP's frame,
    y down); ``x`` and an oblique direction point away from the denser side.
    """
    means = np.asarray(means, np.float64)
    op = np.asarray(opacities, np.float64).reshape(-1)
    ok = np.isfinite(means).all(1) & np.isfinite(op) & (op >= config.opacity_threshold)
    radius = np.zeros(len(means)) if scales is None else 2.0 * np.nan_to_num(np.asarray(scales, np.float64)).max(1)
    if not ok.any():
        raise GaussDetError(f"no Gaussian is opaque (opacity >= {config.opacity_threshold}) and finite: "
                            f"nothing to generate views of")
    p, rad = means[ok], radius[ok]
    lo, hi = np.percentile(p, [1, 99], axis=0)
    inside = ((p >= lo) & (p <= hi)).all(1)
    bulk = p[inside] if inside.sum() >= 8 else p
    cell = max(float((hi - lo).max()) / GRID, 1e-12)
    ijk = np.floor((bulk - lo) / cell).astype(np.int64)
    ijk -= ijk.min(0)  # (a bulk of under 8 Gaussians is all of them, outside the box too)
    cells, inv, counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    per = counts[inv.reshape(-1)]  # each Gaussian's cell count
    dense_cell = counts >= config.core_density * np.percentile(per, 90)
    # dense cells that touch form parts; parts with under 5% of the dense Gaussians
    # (where two sparse walls meet a floor) do not set the framing
    occ = np.zeros(tuple(ijk.max(0) + 1), bool)
    occ[tuple(cells[dense_cell].T)] = True
    lab, n_parts = ndimage.label(occ, structure=np.ones((3, 3, 3), bool))
    part = lab[tuple(cells.T)]  # per cell: its part (0 = not dense)
    weight = np.bincount(part, weights=counts * dense_cell, minlength=n_parts + 1)
    keep_part = weight >= 0.05 * weight[1:].sum()
    keep_part[0] = False
    # no part holding 5% (points spread evenly through a volume, or a few hundred): no core,
    # and the whole bulk frames the views
    core = bulk[keep_part[part][inv.reshape(-1)]] if keep_part.any() else bulk
    clo, chi = np.percentile(core, [2, 98], axis=0)
    # what frames a view: the opaque Gaussians within the core's box grown by a twentieth
    # a side (the core's edges are thinner than its middle, and must not be cut)
    pad = 0.05 * (chi - clo)
    inbox = ((p >= clo - pad) & (p <= chi + pad)).all(1)
    core = p[inbox]
    # a footprint counts up to a tenth of the box (one huge splat must not push the camera away)
    core_r = np.minimum(rad[inbox], 0.1 * float(np.linalg.norm(chi - clo)))
    up, rule = _up(bulk, config.up)
    step = max(1, len(core) // CORE_SAMPLE)
    return Framing((clo + chi) / 2, up, rule, core[::step], bulk.min(0), bulk.max(0),
                   {"opaque_gaussians": int(ok.sum()), "bulk_gaussians": int(len(bulk)),
                    "core_gaussians": int(len(core))}, bulk, core_r[::step], _flatness(core[::step], up))


def _flatness(core: np.ndarray, up: np.ndarray) -> float:
    """The smaller of the core's two horizontal spans (along its principal axes) over its
    height, each between the 2nd and 98th percentiles."""
    if len(core) < 3:
        return 0.0
    c = core - core.mean(0)
    e1, e2 = _basis(up)
    flat = np.stack([c @ e1, c @ e2], 1)
    _, axes = np.linalg.eigh(np.cov(flat.T))
    spans = np.ptp(np.percentile(flat @ axes, [2, 98], axis=0), axis=0)
    height = float(np.ptp(np.percentile(c @ up, [2, 98])))
    return float(min(spans.min() / max(height, 1e-12), 1e6))  # a flat sheet: very flat, and finite


def _up(bulk: np.ndarray, choice: str) -> tuple[np.ndarray, str]:
    if choice != "auto":
        v = np.array(_AXES[choice[-1]]) * (-1.0 if choice.startswith("-") else 1.0)
        return v, f"--up {choice}"
    if len(bulk) < 4:
        return np.array(_AXES["z"]), "auto: too few Gaussians to tell; +z"
    c = bulk - bulk.mean(0)
    _, vecs = np.linalg.eigh(np.cov(c.T))
    a = vecs[:, 0]  # least spread
    sk = float(skew(c @ a)) if np.std(c @ a) > 0 else 0.0
    away = 1.0 if sk >= 0 else -1.0  # the denser side (a floor) has the long tail above it
    k = int(np.argmax(np.abs(a)))
    if abs(a[k]) >= math.cos(math.radians(25.0)):
        axis = "xyz"[k]
        v = np.array(_AXES[axis])
        if axis == "z":
            return v, "auto: flattest along z; +z up (the z-up convention)"
        if axis == "y":
            if abs(sk) >= 0.25:
                s = away * np.sign(a[k])
                return v * s, f"auto: flattest along y; {'+' if s > 0 else '-'}y up (away from the denser side)"
            return -v, "auto: flattest along y; -y up (COLMAP's frame, y down)"
        s = away * np.sign(a[k])
        return v * s, f"auto: flattest along x; {'+' if s > 0 else '-'}x up (away from the denser side)"
    return a * away, "auto: the flattest direction, away from the denser side"


def candidate_cameras(framing: Framing, config: GenerateConfig = GenerateConfig()) -> tuple[list[Camera], list[str]]:
    """Candidate cameras (named ``view_0001``... in order) and each one's family
    (``outside-in`` or ``inside-out``); see the module docstring."""
    W, H = config.size
    fx = (W / 2) / math.tan(math.radians(config.fov) / 2)
    K = intrinsics(fx, fx, W / 2, H / 2)
    tx, ty = (W / 2) / fx * (1 - config.margin), (H / 2) / fx * (1 - config.margin)
    up, c = framing.up, framing.centre
    e1, e2 = _basis(up)
    extent = float(np.linalg.norm(framing.bulk_hi - framing.bulk_lo))
    d_min = 1e-3 * extent if extent > 0 else 1e-3  # scale-free: a scene millimetres across is framed too
    # denser rings when many views are kept: the coverage choice needs candidates to leave
    k = int(min(4, max(1, math.ceil(1.5 * config.count / sum(n for _, n in RINGS)))))
    distances = (1.0, CLOSE) if framing.flatness >= FLAT else (1.0,)
    poses, fams = [], []
    for ri, (el, n_ring) in enumerate(RINGS):
        n_az = n_ring * k if el < 90 else 1
        for j in range(n_az):
            az = 2 * math.pi * (j + 0.5 * (ri % 2)) / n_az
            e = math.radians(el)
            dirn = math.cos(e) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(e) * up
            d = max(_framing_distance(framing.core - c, c, dirn, up, tx, ty, framing.core_radius), d_min)
            for s in distances:
                poses.append(look_at(c + s * d * dirn, c, _roll_up(up, dirn, e1)))
                fams.append("outside-in")
    for p in _free_points(framing, extent):
        for el, n_dir in INSIDE_DIRECTIONS:
            n_az = n_dir * k
            for j in range(n_az):
                az = 2 * math.pi * j / n_az
                e = math.radians(el)
                dirn = math.cos(e) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(e) * up
                poses.append(look_at(p, p + dirn, up))
                fams.append("inside-out")
    cams = [Camera(f"view_{i + 1:04d}", vm, K.copy(), W, H, image_name=f"view_{i + 1:04d}.png")
            for i, vm in enumerate(poses)]
    return cams, fams


def _basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - up * float(ref @ up)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def _roll_up(up: np.ndarray, dirn: np.ndarray, e1: np.ndarray) -> np.ndarray:
    """The image's up for a camera along ``dirn``: the scene's up, or for the dome's top
    (looking straight down) a horizontal axis, so the roll is defined."""
    return up if abs(float(dirn @ up)) < 0.999 else e1


def _framing_distance(rel: np.ndarray, centre: np.ndarray, dirn: np.ndarray, up: np.ndarray, tx: float,
                      ty: float, radius: np.ndarray | None = None) -> float:
    """Distance along ``dirn`` from the centre at which all of the core (``rel``, [M, 3]
    relative to the centre) projects inside the frame shrunk by the margin:
    ``|x| <= tx * z`` and ``|y| <= ty * z`` in camera coordinates, z = z' + d."""
    R = look_at(centre + dirn, centre, _roll_up(up, dirn, _basis(up)[0]))[:3, :3]
    q = rel @ R.T
    r = 0.0 if radius is None else radius
    need = np.maximum((np.abs(q[:, 0]) + r) / tx, (np.abs(q[:, 1]) + r) / ty) - q[:, 2]
    return float(need.max()) if len(need) else 0.0


def _free_points(framing: Framing, extent: float) -> list[np.ndarray]:
    """Up to INSIDE_POINTS points of a 5x5x5 grid inside the bulk's box with no opaque
    Gaussian within 4% of the box's diagonal, spread (farthest-point order from the one
    nearest the centre). A solid object has none; a room has many."""
    bulk = framing._bulk if framing._bulk is not None else framing.core
    if len(bulk) < 8 or extent <= 0:
        return []
    t = (np.arange(5) + 0.5) / 5
    lo, hi = framing.bulk_lo, framing.bulk_hi
    grid = np.stack(np.meshgrid(*[lo[i] + t * (hi[i] - lo[i]) for i in range(3)], indexing="ij"), -1).reshape(-1, 3)
    dist, _ = cKDTree(bulk).query(grid, k=1)
    free = grid[dist >= 0.04 * extent]
    if not len(free):
        return []
    chosen = [int(np.argmin(np.linalg.norm(free - framing.centre, axis=1)))]
    dmin = np.linalg.norm(free - free[chosen[0]], axis=1)
    while len(chosen) < min(INSIDE_POINTS, len(free)):
        i = int(np.argmax(dmin))
        if dmin[i] <= 0:
            break
        chosen.append(i)
        dmin = np.minimum(dmin, np.linalg.norm(free - free[i], axis=1))
    return [free[i] for i in chosen]


def generate_views(gaussians: GaussianModel | SceneTensors, config: GenerateConfig = GenerateConfig(),
                   folder: str | os.PathLike | None = None, progress: bool = False,
                   framing: Framing | None = None, key: str | None = None) -> GeneratedViews:
    """Cameras (and, with ``folder``, images) for ``gaussians`` [N] with no cameras of
    their own: frame, make candidates, keep the ``config.count`` that cover the opaque
    Gaussians best (:func:`choose_views`), render them. ``folder`` receives
    ``cameras.json``, ``images/<view>.png`` and ``views.json`` (last); images an
    interrupted call left are kept when ``key`` (what they were made from) is the same."""
    st = gaussians if isinstance(gaussians, SceneTensors) else scene_tensors(gaussians)
    if framing is None:
        framing = frame_scene(st.means.detach().cpu().numpy(), st.opacities.detach().cpu().numpy(), config,
                              st.scales.detach().cpu().numpy())
    cands, fams = candidate_cameras(framing, config)
    sel = choose_views(st, cands, ViewsConfig(count=config.count, opacity_threshold=config.opacity_threshold),
                       progress=progress, desc="views: candidates")
    keep = set(sel.model_views)
    kept = [c for c in cands if c.name in keep]
    fam = dict(zip((c.name for c in cands), fams))
    sel.generated = {"framing": framing.to_json(), "families": {n: fam[n] for n in sel.candidates},
                     "kept_families": {f: sum(1 for n in sel.model_views if fam[n] == f)
                                       for f in ("outside-in", "inside-out")},
                     "config": asdict(config)}
    cov = sel.coverage
    share = cov["seen_by_candidates"] / max(cov["opaque_gaussians"], 1)
    if share < SEEN_WARNING:  # coverage is measured against what the candidates see: say when that is little
        logger.warning(f"the candidate views see {cov['seen_by_candidates']} of the {cov['opaque_gaussians']} opaque "
                       f"Gaussians ({share:.1%}); parts far apart, or too small to see from the framing distance, "
                       f"are missed: give cameras of your own (--cameras) for such a splat")
    out = GeneratedViews(kept, sel)
    if folder is not None:
        folder = Path(folder)
        render_images(st, kept, folder / "images", progress=progress,
                      key=key if key is not None else _digest(kept, st))
        write_inria_cameras(folder / "cameras.json", kept)
        sel.save(folder / "views.json")
        out.folder = folder
    return out


def render_images(gaussians: GaussianModel | SceneTensors, cameras: list[Camera], folder: str | os.PathLike,
                  progress: bool = False, background: tuple[float, float, float] = (0.0, 0.0, 0.0),
                  key: str | None = None) -> Path:
    """``folder/<camera>.png`` for each camera, rendered from the Gaussians (SH per view).

    Resumes after an interruption: images already there are kept when ``key`` (a digest
    of what they are made from, recorded in ``folder/.key``) is the one they were made
    with, and redone otherwise (default key: the cameras and the Gaussians)."""
    st = gaussians if isinstance(gaussians, SceneTensors) else scene_tensors(gaussians)
    folder = Path(folder)
    key = key if key is not None else _digest(cameras, st)
    kf = folder / ".key"
    old = kf.read_text().strip() if kf.is_file() else None
    if old != key:
        for c in cameras:
            (folder / f"{c.name}.png").unlink(missing_ok=True)
        write_text(kf, key + "\n")
    todo = [c for c in cameras if not (folder / f"{c.name}.png").is_file()]
    for cam in tqdm(todo, desc="views: rendering images", unit="view", disable=not progress):
        with torch.no_grad():
            img = render_view(st, cam, background=background).colors
        save_png(folder / f"{cam.name}.png", to_uint8(img))
    return folder


def _digest(cameras: list[Camera], st: SceneTensors) -> str:
    h = hashlib.sha1()
    for c in cameras:
        h.update(f"{c.name} {c.width} {c.height}".encode())
        h.update(np.ascontiguousarray(c.viewmat, np.float64).tobytes() + np.ascontiguousarray(c.K, np.float64).tobytes())
    for t in (st.means, st.scales, st.quats, st.opacities, st.sh):
        h.update(np.ascontiguousarray(t.detach().cpu().numpy()).tobytes())
    return h.hexdigest()[:20]


def describe(framing: Framing, config: GenerateConfig) -> str:
    """One line for ``gaussdet info``: what would be generated."""
    lo, hi = np.percentile(framing.core, [0, 100], axis=0)
    size = " x ".join(f"{x:.3g}" for x in hi - lo)
    return (f"{config.count} views at {config.size[0]}x{config.size[1]} (fov {config.fov:g} deg) around a dense core "
            f"of {framing.counts['core_gaussians']} Gaussians ({size}"
            f"{', flat: closer views too' if framing.flatness >= FLAT else ''}); up {_fmt(framing.up)} ({framing.up_rule})")


def _fmt(v: np.ndarray) -> str:
    for name, a in _AXES.items():
        if np.allclose(v, a):
            return f"+{name}"
        if np.allclose(v, -np.array(a)):
            return f"-{name}"
    return "(" + ", ".join(f"{x:.2f}" for x in v) + ")"
