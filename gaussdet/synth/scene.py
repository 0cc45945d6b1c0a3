"""Procedural tabletop scenes made of Gaussians, with full ground truth.

A scene is a table (with legs) on a floor between walls, and objects from the
vocabulary in :mod:`gaussdet.synth.vocab` standing on the table: several categories
more than once (told apart by colour, size or position), some stacked (an apple on a
book), some touching. Cameras orbit the table at several heights, so objects occlude
each other from many views.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from gaussdet.io.cameras import Camera, intrinsics, look_at
from gaussdet.io.gaussians import GaussianModel
from gaussdet.synth import shapes
from gaussdet.synth.errors import CorrelatedErrors
from gaussdet.synth.vocab import CATEGORIES, COLORS, STRUCTURES, object_colors

TABLE_Z = 0.75


@dataclass(frozen=True)
class Preset:
    n_objects: int
    n_views: int
    width: int
    height: int
    spacing: float  # object surface sample spacing (m)
    bg_spacing: float
    table: tuple[float, float] = (1.0, 0.7)
    duplicates: float = 0.4  # fraction of objects that repeat an earlier category
    stack_fraction: float = 0.2
    adjacent: bool = False  # place each object touching one already on the table (no gaps)
    # the simulated sources' noise for this preset (recorded in gt/scene.json): DetectorNoise
    # fields, and the referring detector's p_correct / p_distractor; () = their defaults
    detector_noise: tuple = ()
    referring_noise: tuple = ()
    mask_noise: tuple = ()  # the simulated SAM masks' (gaussdet.synth.sources.MaskNoise fields)
    # errors that persist across views (gaussdet.synth.errors.CorrelatedErrors fields), None:
    # every error drawn afresh in each view (the presets' numbers before #39)
    errors: tuple | None = None


PRESETS = {
    "tiny": Preset(5, 12, 128, 96, 0.012, 0.06, (0.7, 0.5)),
    "small": Preset(10, 24, 240, 180, 0.010, 0.05, (0.9, 0.6)),
    "medium": Preset(24, 60, 320, 240, 0.009, 0.045, (1.3, 0.85)),
    "cluttered": Preset(60, 120, 320, 240, 0.008, 0.045, (1.8, 1.1), 0.5, 0.25),
    # touching objects, stacks, repeats told apart by colour and place, a noisier detector
    # (a quarter of boxes missed, 10% confused, 8% jitter, half the images with a false box;
    # the referring detector right 70% of the time, a same-category distractor 15%)
    "dense": Preset(40, 96, 256, 192, 0.008, 0.045, (1.3, 0.85), 0.5, 0.35, adjacent=True,
                    detector_noise=(("jitter", 0.08), ("miss_rate", 0.25), ("false_positives", 0.69),
                                    ("confusion", 0.10)),
                    referring_noise=(("p_correct", 0.7), ("p_distractor", 0.5))),
    # LeRF's tabletop clutter (Figurines, Ramen): many small objects, repeats, stacks; views
    # like LeRF's (about 150 around the table) at a third of its 986x728; the detectors' errors
    # persist across views (CorrelatedErrors' defaults), and so do SAM's: the same parts, merges
    # and surface cells from every view. Chosen on seeds 0-1 against the paper's ablations
    # (benchmarks/calibrate.py, docs/benchmarks.md "The calibrated preset"; #39)
    "calibrated": Preset(45, 150, 328, 242, 0.008, 0.045, (1.6, 1.0), 0.4, 0.25,
                         detector_noise=(("jitter", 0.10),),
                         mask_noise=(("consistent", True), ("over_segment", 0.5), ("under_segment", 0.15),
                                     ("surface_cell", 0.5)),
                         errors=()),
}


@dataclass
class SynthObject:
    """One object instance: ``instance`` index, category, attributes, pose."""

    instance: int
    category: str
    color: str
    size: str  # "small" | "large" (relative to the category's usual size)
    position: np.ndarray  # base centre on its support [3]
    radius: float  # footprint radius
    height: float
    support: int | None = None  # instance it stands on (stacked), else the table


@dataclass
class SynthScene:
    """Gaussians + cameras + ground truth.

    gaussians: the scene, INRIA layout.
    instance_ids: [N] int32, index into ``objects`` for object Gaussians, -1 for the
        structures (table, floor, walls).
    class_ids: [N] int32, index into ``classes`` (objects, then structures).
    structure_ids: [N] int32, index into STRUCTURES for structure Gaussians, else -1.
    classes: category names; objects' categories first, then table, floor, wall.
    """

    gaussians: GaussianModel
    cameras: list[Camera]
    objects: list[SynthObject]
    instance_ids: np.ndarray
    class_ids: np.ndarray
    structure_ids: np.ndarray
    classes: list[str]
    preset: str
    seed: int
    meta: dict = field(default_factory=dict)

    @property
    def object_categories(self) -> list[str]:
        return sorted({o.category for o in self.objects})


def make_scene(preset: str = "small", seed: int = 0, n_objects: int | None = None, n_views: int | None = None,
               errors: str | None = None) -> SynthScene:
    """Generate a scene. Same preset and seed give the same scene, bit for bit.
    ``errors``: ``"correlated"`` (errors that persist across views, with the preset's
    parameters or the defaults), ``"independent"`` (each view afresh), None: the preset's."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset '{preset}'; choose from {', '.join(PRESETS)}")
    pr = PRESETS[preset]
    rng = np.random.default_rng(seed)
    nobj = pr.n_objects if n_objects is None else n_objects
    objects = _place_objects(rng, pr, nobj)

    pts, nrm, rgb, inst, struct, spacing = [], [], [], [], [], []
    for o in objects:
        sampler = CATEGORIES[o.category][0]
        scale = 1.25 if o.size == "large" else 0.9
        p, n = sampler(rng, scale, pr.spacing)
        yaw = rng.uniform(0, 2 * np.pi)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        p, n = p @ Rz.T + o.position, n @ Rz.T
        pts.append(p)
        nrm.append(n)
        rgb.append(object_colors(rng, o.color, p - o.position))
        inst.append(np.full(len(p), o.instance))
        struct.append(np.full(len(p), -1))
        spacing.append(np.full(len(p), pr.spacing))
    for sid, (p, n, c) in enumerate(_structures(rng, pr)):
        pts.append(p)
        nrm.append(n)
        rgb.append(c)
        inst.append(np.full(len(p), -1))
        struct.append(np.full(len(p), sid))
        spacing.append(np.full(len(p), pr.bg_spacing if sid else pr.spacing * 1.5))
    P, Nn, C = np.concatenate(pts), np.concatenate(nrm), np.concatenate(rgb)
    inst, struct, sp = np.concatenate(inst), np.concatenate(struct), np.concatenate(spacing)
    n = len(P)
    # Flat splats tangent to the surface, a little larger than the sample spacing.
    tang = sp * np.where(struct >= 1, rng.uniform(0.9, 1.2, n), rng.uniform(0.55, 0.8, n))
    scales = np.stack([tang, tang * rng.uniform(0.8, 1.0, n), tang * 0.12], 1)
    quats = shapes.normal_to_quat(Nn, rng)
    opac = np.where(inst >= 0, rng.uniform(0.85, 0.99, n), rng.uniform(0.9, 0.99, n))
    g = GaussianModel.from_activated(P, scales, quats, opac, rgb=C)

    cat_names = sorted({o.category for o in objects})
    classes = cat_names + list(STRUCTURES)
    cls_of = {c: i for i, c in enumerate(classes)}
    class_ids = np.where(inst >= 0, [cls_of[objects[i].category] if i >= 0 else 0 for i in inst],
                         len(cat_names) + np.maximum(struct, 0)).astype(np.int32)
    cams = _cameras(rng, pr, nv=pr.n_views if n_views is None else n_views)
    return SynthScene(g, cams, objects, inst.astype(np.int32), class_ids, struct.astype(np.int32), classes, preset, seed,
                      meta={"table_z": TABLE_Z, "table_size": pr.table, "detector_noise": dict(pr.detector_noise),
                            "referring_noise": dict(pr.referring_noise), "mask_noise": dict(pr.mask_noise),
                            "errors": _errors(pr, errors)})


def _errors(pr: Preset, errors: str | None) -> dict | None:
    """The correlated errors' parameters a scene records (None: independent errors)."""
    if errors not in (None, "correlated", "independent"):
        raise ValueError(f"errors must be 'correlated' or 'independent', got '{errors}'")
    if errors == "independent" or (errors is None and pr.errors is None):
        return None
    return asdict(CorrelatedErrors(**dict(pr.errors or ())))


def _place_objects(rng, pr: Preset, nobj: int) -> list[SynthObject]:
    cats = list(CATEGORIES)
    objects: list[SynthObject] = []
    tx, ty = pr.table[0] / 2 - 0.06, pr.table[1] / 2 - 0.06
    used: list[str] = []
    for i in range(nobj):
        if len(set(used)) >= 3 and rng.random() < pr.duplicates:
            cat = used[int(rng.integers(len(used)))]
        else:
            fresh = [c for c in cats if c not in used] or cats
            cat = fresh[int(rng.integers(len(fresh)))]
        used.append(cat)
        _, colors, _, stackable = CATEGORIES[cat]
        same = [o for o in objects if o.category == cat]
        # Repeats differ in colour when the category has several colours, else in size.
        free_cols = [c for c in colors if c not in {o.color for o in same}]
        color = free_cols[int(rng.integers(len(free_cols)))] if free_cols else colors[int(rng.integers(len(colors)))]
        size = "large" if rng.random() < 0.3 else "small"
        if same and not free_cols:
            size = "large" if all(o.size == "small" for o in same) else "small"
        scale = 1.25 if size == "large" else 0.9
        radius, height = _footprint(cat, scale)
        supports = [o for o in objects if CATEGORIES[o.category][2] and o.support is None
                    and not any(p.support == o.instance for p in objects)]
        if stackable and supports and rng.random() < pr.stack_fraction * 2:
            s = supports[int(rng.integers(len(supports)))]
            pos = s.position + [0, 0, s.height]
            objects.append(SynthObject(i, cat, color, size, pos, radius, height, support=s.instance))
            continue
        if pr.adjacent:
            xy = _adjacent_spot(rng, objects, radius, tx, ty)
            if xy is None:
                continue  # table full
        else:
            for _ in range(400):
                xy = rng.uniform([-tx + radius, -ty + radius], [tx - radius, ty - radius])
                touching = rng.random() < 0.15
                gap = 0.0 if touching else 0.02
                if all(np.hypot(*(xy - o.position[:2])) >= radius + o.radius + gap for o in objects if o.support is None):
                    break
            else:
                continue  # table full
        objects.append(SynthObject(i, cat, color, size, np.array([xy[0], xy[1], TABLE_Z]), radius, height))
    for k, o in enumerate(objects):  # dense instance ids
        if o.support is not None:
            o.support = next(j for j, p in enumerate(objects) if p.instance == o.support)
    for k, o in enumerate(objects):
        o.instance = k
    return objects


def _adjacent_spot(rng, objects: list[SynthObject], radius: float, tx: float, ty: float) -> np.ndarray | None:
    """A free spot on the table touching an object already standing on it (the first
    object anywhere); None when there is none."""
    bases = [o for o in objects if o.support is None]
    lo, hi = np.array([-tx + radius, -ty + radius]), np.array([tx - radius, ty - radius])
    for attempt in range(400):
        if not bases:
            xy = rng.uniform(lo, hi)
        else:
            b = bases[int(rng.integers(len(bases)))]
            a = rng.uniform(0, 2 * np.pi)
            xy = b.position[:2] + (radius + b.radius + 1e-3) * np.array([np.cos(a), np.sin(a)])
            if np.any(xy < lo) or np.any(xy > hi):
                continue
        if all(np.hypot(*(xy - o.position[:2])) >= radius + o.radius for o in bases):
            return xy
    return None


def _footprint(cat: str, s: float) -> tuple[float, float]:
    table = {
        "mug": (0.07, 0.095), "bowl": (0.075, 0.075), "plate": (0.11, 0.015), "apple": (0.038, 0.076),
        "orange": (0.042, 0.084), "banana": (0.1, 0.05), "book": (0.1, 0.03), "bottle": (0.032, 0.22),
        "can": (0.033, 0.12), "rubik's cube": (0.04, 0.057), "rubber duck": (0.05, 0.09), "vase": (0.055, 0.2),
        "candle": (0.02, 0.1), "ball": (0.06, 0.12), "toy car": (0.075, 0.055), "teapot": (0.09, 0.1),
        "pear": (0.038, 0.11), "glass": (0.035, 0.11),
    }
    r, h = table[cat]
    return r * s, h * s


def _structures(rng, pr: Preset):
    """Table top + legs, floor, walls: (points, normals, colours) per structure."""
    tw, td = pr.table
    sp = pr.spacing * 1.5
    top, ntop = shapes.box(rng, tw, td, 0.03, sp)
    top = top + [0, 0, TABLE_Z - 0.03]
    parts, nparts = [top], [ntop]
    for x in (-tw / 2 + 0.05, tw / 2 - 0.05):
        for y in (-td / 2 + 0.05, td / 2 - 0.05):
            p, n = shapes.cylinder(rng, 0.025, TABLE_Z - 0.03, pr.bg_spacing * 0.6, caps=False)
            parts.append(p + [x, y, 0])
            nparts.append(n)
    wood = np.array(COLORS["brown"]) * 1.2
    tp = np.concatenate(parts)
    grain = 0.05 * np.sin(tp[:, 0] * 40)[:, None]
    table = (tp, np.concatenate(nparts), np.clip(wood + grain + rng.normal(0, 0.02, (len(tp), 3)), 0, 1))
    L = 2.6
    fp, fn = shapes.plane(rng, -L, L, -L, L, pr.bg_spacing)
    checker = ((np.floor(fp[:, 0] * 2) + np.floor(fp[:, 1] * 2)) % 2)[:, None]
    floor = (fp, fn, np.clip(0.35 + 0.15 * checker + rng.normal(0, 0.02, (len(fp), 3)), 0, 1))
    walls_p, walls_n, walls_c = [], [], []
    for k, (ax, sgn) in enumerate(((0, 1), (0, -1), (1, 1), (1, -1))):
        p, _ = shapes.plane(rng, -L, L, 0, 2.2, pr.bg_spacing)
        q = np.zeros_like(p)
        other = 1 - ax
        q[:, other], q[:, 2], q[:, ax] = p[:, 0], p[:, 1], sgn * L
        n = np.zeros_like(q)
        n[:, ax] = -sgn
        tint = np.array([[0.75, 0.72, 0.65], [0.62, 0.70, 0.75], [0.72, 0.65, 0.72], [0.70, 0.74, 0.62]][k])
        stripes = 0.06 * (np.floor(q[:, 2] * 3) % 2)[:, None]
        walls_p.append(q)
        walls_n.append(n)
        walls_c.append(np.clip(tint + stripes + rng.normal(0, 0.015, (len(q), 3)), 0, 1))
    walls = (np.concatenate(walls_p), np.concatenate(walls_n), np.concatenate(walls_c))
    return [table, floor, walls]


def _cameras(rng, pr: Preset, nv: int) -> list[Camera]:
    W, H = pr.width, pr.height
    f = 0.9 * W
    K = intrinsics(f, f, W / 2, H / 2)
    tw, td = pr.table
    rad = 0.75 * max(tw, td) + 0.35
    cams = []
    for i in range(nv):
        ang = 2 * np.pi * i / nv + rng.uniform(-0.1, 0.1)
        ring = i % 3  # three heights
        z = TABLE_Z + (0.35, 0.6, 0.9)[ring] + rng.uniform(-0.05, 0.05)
        r = rad * (1.0, 0.9, 0.75)[ring] * rng.uniform(0.95, 1.05)
        eye = np.array([r * np.cos(ang), r * np.sin(ang) * (td / tw) ** 0.3, z])
        target = np.array([rng.uniform(-0.08, 0.08) * tw, rng.uniform(-0.08, 0.08) * td, TABLE_Z + 0.05])
        cams.append(Camera(f"frame_{i + 1:05d}", look_at(eye, target), K.copy(), W, H, image_name=f"frame_{i + 1:05d}.png"))
    return cams
