"""``gaussdet run``: scene -> masks -> groups -> detections -> VASD -> answers.

Every stage writes one artifact under OUT atomically, next to a ``.key`` file holding
the stage's inputs; a stage whose artifact and key are present and whose inputs have not
changed is skipped, so an interrupted run resumes from the last finished artifact.

Layout (a contract)::

    OUT/run.json                      the configuration of the last run
    OUT/instance_masks/<view>_s.npy   2D masks (when made here)
    OUT/grouping/groups.npz           instance groups (+ features.npz)
    OUT/detections/labels.json        COCO detections of the label space
    OUT/detections/referring.json     COCO detections of the referring sentences
    OUT/detections/cache/             per-image detector cache
    OUT/vasd/views_<level>.npz        per-view validity / significance / visibility
    OUT/vasd/labels_<level>.npz       VASD of the label space
    OUT/query/knn.npz                 16-NN graph for the bilateral filter
    OUT/scores/<query>.npy            per-Gaussian score
    OUT/segments/<query>.ply          the selected Gaussians (opens in any 3DGS viewer)
    OUT/masks/<view>/<query>.png      binary masks: the selection rendered with the full
                                      scene (occluders count); a pixel is in the mask when
                                      selected Gaussians give >= 0.5 of its blending weight
    OUT/overlays/<query>/<view>.png   mask over the image for the first views
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from gaussdet.errors import GaussDetError
from gaussdet.eval.common import query_filename
from gaussdet.io.detections import Detections, read_coco, write_coco
from gaussdet.query.knn import NeighborIndex
from gaussdet.query.score import QueryConfig, QueryResult, score_query
from gaussdet.utils.atomic import save_npy, save_npz, save_png, write_json
from gaussdet.vasd.stats import VASDConfig, ViewStats, compute_view_stats, load_view_stats, save_view_stats
from gaussdet.vasd.vasd import VASD, bbox_baseline, vasd_from_stats

MASK_THRESHOLD = 0.5
OVERLAY_VIEWS = 3


@dataclass
class RunConfig:
    scene: str
    labels: list[str]
    queries: list[str] = field(default_factory=list)
    referring: list[str] = field(default_factory=list)
    images: str | None = None
    iteration: int | None = None
    ply: str | None = None
    dataparser_transforms: str | None = None
    gsplat_normalize: bool | None = None
    downscale: int = 1
    masks: str | None = None
    mask_source: str | None = None
    groups: str | None = None
    grouping: str = "hdbscan"
    kmeans_k: int = 64
    single_level: bool = False
    group_iterations: int = 400
    mask_side: int = 120
    assignment: str = "rendered"
    detector: str | None = None
    detector_options: dict = field(default_factory=dict)
    detections: str | None = None
    referring_detections: str | None = None
    views: list[str] | None = None
    vasd: dict = field(default_factory=dict)  # VASDConfig fields
    query: dict = field(default_factory=dict)  # QueryConfig fields
    assign: str = "vasd"  # or "bbox" (the GaussDet + bbox baseline)
    seed: int = 0

    def vasd_config(self) -> VASDConfig:
        d = dict(self.vasd)
        if "ks" in d:
            d["ks"] = tuple(d["ks"])
        return VASDConfig(**d)

    def query_config(self) -> QueryConfig:
        return QueryConfig(**self.query)

    def grouping_dir(self, out: str | Path) -> Path:
        """Where this run's own grouping lives under OUT (one folder per method)."""
        return Path(out) / ("grouping" if self.grouping == "hdbscan" else f"grouping_{self.grouping}")


def _key(d) -> str:
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


class Stage:
    """An artifact plus the key of the inputs it was made from."""

    def __init__(self, path: Path, inputs: dict):
        self.path = Path(path)
        self.key = _key(inputs)
        self.keyfile = self.path.with_name(self.path.name + ".key")

    def done(self) -> bool:
        return self.path.exists() and self.keyfile.is_file() and self.keyfile.read_text().strip() == self.key

    def mark(self) -> None:
        from gaussdet.utils.atomic import write_text

        write_text(self.keyfile, self.key + "\n")


class Pipeline:
    def __init__(self, cfg: RunConfig, out: str | Path, progress: bool = True, log=print, record: bool = True):
        """``record``: write ``OUT/run.json`` (False for ablation variants that share OUT)."""
        from gaussdet.io.scene import load_scene

        self.cfg = cfg
        self.out = Path(out)
        self.progress = progress
        self.log = log
        self.timings: dict[str, float] = {}
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            probe = self.out / ".write_test"
            probe.write_text("ok")
            probe.unlink()
        except OSError as e:
            raise GaussDetError(f"output folder is not writable ({e.strerror})", self.out) from None
        self.scene = load_scene(cfg.scene, iteration=cfg.iteration, images=cfg.images, ply=cfg.ply,
                                dataparser_transforms=cfg.dataparser_transforms,
                                gsplat_normalize=cfg.gsplat_normalize, downscale=cfg.downscale)
        if not self.scene.cameras:
            raise GaussDetError("the scene has no cameras", cfg.scene)
        if record and not (self.out / "run.json").is_file():  # once per OUT: warn about misaligned cameras
            from gaussdet.io.trainers import alignment_check

            for w in alignment_check(self.scene)["warnings"]:
                self.log(f"warning: {w}")
        if not cfg.labels:
            raise GaussDetError("the label space is empty (give --labels \"a;b;c\")")
        if len(set(cfg.labels)) != len(cfg.labels):
            raise GaussDetError("--labels has duplicates")
        self._st = None
        self.scene_key = {"scene": str(Path(cfg.scene).resolve()), "ply": str(self.scene.ply_path),
                          "n": len(self.scene.gaussians), "cameras": [c.name for c in self.scene.cameras]}
        if record:
            write_json(self.out / "run.json", asdict(cfg))

    @property
    def st(self):
        from gaussdet.render.view import scene_tensors

        if self._st is None:
            self._st = scene_tensors(self.scene.gaussians)
        return self._st

    def _time(self, name, t0):
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0

    # -- stages --------------------------------------------------------------------------
    def mask_dir(self) -> Path:
        c = self.cfg
        if c.masks:
            return Path(c.masks)
        src = c.mask_source or "simulated"
        d = self.out / "instance_masks"
        st = Stage(d / "done", {"scene": self.scene_key, "source": src, "seed": c.seed})
        if st.done():
            return d
        t = time.perf_counter()
        if src == "simulated":
            from gaussdet.synth.sources import simulated_masks

            self.log("masks: simulated SAM-like masks from the synthetic ground truth (a simulation, not SAM)")
            simulated_masks(c.scene, d, seed=c.seed, progress=self.progress)
        elif src == "classical":
            from gaussdet.masks.classical import write_classical_masks

            self.scene.check_images()
            write_classical_masks(self.scene, d, progress=self.progress)
        elif src == "sam":
            from gaussdet.masks.sam import write_sam_masks

            self.scene.check_images()
            write_sam_masks(self.scene, d, **c.detector_options.get("sam", {}), progress=self.progress)
        else:
            raise GaussDetError(f"unknown mask source '{src}' (sam, classical or simulated)")
        (d / "done").write_text("ok\n")
        st.mark()
        self._time("masks", t)
        return d

    def groups(self):
        from gaussdet.grouping.groups import load_groups

        c = self.cfg
        if c.groups:
            from gaussdet.grouping.importers import load_given_groups

            return load_given_groups(c.groups, len(self.scene.gaussians))
        from gaussdet.grouping.cluster import GroupConfig
        from gaussdet.grouping.features import FeatureConfig
        from gaussdet.grouping.pipeline import build_groups

        mdir = self.mask_dir()
        gdir = c.grouping_dir(self.out)
        fc = FeatureConfig(iterations=c.group_iterations, single_level=c.single_level, seed=c.seed)
        st = Stage(gdir / "groups.npz", {"scene": self.scene_key, "masks": str(mdir), "grouping": c.grouping,
                                         "k": c.kmeans_k, "features": asdict(fc), "side": c.mask_side,
                                         "assignment": c.assignment})
        if not st.done():
            t = time.perf_counter()
            # k-means reuses the HDBSCAN run's features when they exist.
            if c.grouping != "hdbscan" and (self.out / "grouping" / "features.npz").is_file():
                gdir.mkdir(parents=True, exist_ok=True)
                import shutil

                shutil.copy(self.out / "grouping" / "features.npz", gdir / "features.npz")
            build_groups(self.scene, mdir, gdir, fc, GroupConfig(assignment=c.assignment), c.mask_side,
                         c.grouping, c.kmeans_k, progress=self.progress)
            st.mark()
            self._time("grouping", t)
        return load_groups(gdir / "groups.npz", len(self.scene.gaussians))

    def detector(self):
        from gaussdet.detect import make_detector

        c = self.cfg
        if not c.detector:
            return None
        opts = dict(c.detector_options.get("detector", {}))
        if c.detector == "simulated":
            opts.setdefault("scene_dir", c.scene)
            opts.setdefault("seed", c.seed)
        return make_detector(c.detector, **opts)

    def detections(self, kind: str, prompts: list[str]) -> Detections:
        """COCO detections of ``prompts`` (kind: labels | referring)."""
        c = self.cfg
        given = c.detections if kind == "labels" else c.referring_detections
        if given:
            det = read_coco(given)
            missing = [p for p in prompts if p not in det.prompts]
            if missing:
                raise GaussDetError(f"prompt '{missing[0]}' is not a category of the detection file", given)
            return det.subset(prompts)
        det_obj = self.detector()
        if det_obj is None:
            raise GaussDetError(f"no detector configured and no {'--detections' if kind == 'labels' else '--referring-detections'} "
                                f"file given: cannot detect {kind} prompts")
        path = self.out / "detections" / f"{kind}.json"
        st = Stage(path, {"scene": self.scene_key, "detector": det_obj.name, "config": det_obj.config,
                          "prompts": prompts})
        if st.done():
            return read_coco(path)
        from gaussdet.detect import detect_scene

        if det_obj.simulated:
            self.log(f"detections ({kind}): SIMULATED detector from the synthetic ground truth (not a real model)")
        t = time.perf_counter()
        if not det_obj.simulated:
            self.scene.check_images()
        det = detect_scene(self.scene, det_obj, prompts, self.out / "detections" / "cache", progress=self.progress)
        write_coco(path, det)
        st.mark()
        self._time("detection", t)
        return det

    def view_stats(self, groups, vcfg: VASDConfig | None = None, tag: str = "") -> dict[str, ViewStats]:
        vcfg = vcfg or self.cfg.vasd_config()
        out = {}
        for lv, ids in groups.levels.items():
            path = self.out / "vasd" / f"views{tag}_{lv}.npz"
            st = Stage(path, {"scene": self.scene_key, "groups": _key(ids.tolist()),
                              "opacity": vcfg.opacity_threshold, "sig": vcfg.significance_threshold,
                              "occlusion_aware": vcfg.occlusion_aware})
            if not st.done():
                t = time.perf_counter()
                vs = compute_view_stats(self.st, self.scene.cameras, ids, lv, vcfg, self.progress)
                save_view_stats(path, vs)
                st.mark()
                self._time("vasd_views", t)
            out[lv] = load_view_stats(path)
        return out

    def vasd(self, stats: dict[str, ViewStats], det: Detections, vcfg: VASDConfig | None = None,
             assign: str | None = None) -> dict[str, VASD]:
        vcfg = vcfg or self.cfg.vasd_config()
        assign = assign or self.cfg.assign
        t = time.perf_counter()
        res = {lv: (bbox_baseline(s, det) if assign == "bbox" else vasd_from_stats(s, det, vcfg)) for lv, s in stats.items()}
        self._time("vasd_labels", t)
        return res

    def neighbor_index(self) -> NeighborIndex:
        path = self.out / "query" / "knn.npz"
        st = Stage(path, {"scene": self.scene_key, "k": 16})
        if not st.done():
            t = time.perf_counter()
            NeighborIndex.build(self.scene.gaussians.means, 16).save(path)
            st.mark()
            self._time("knn", t)
        return NeighborIndex.load(path)

    # -- everything ----------------------------------------------------------------------
    def run(self, write_outputs: bool = True) -> dict:
        c = self.cfg
        groups = self.groups()
        stats = self.view_stats(groups)
        results: dict[str, QueryResult] = {}
        index = self.neighbor_index()
        qcfg = c.query_config()
        unknown = [q for q in c.queries if q not in c.labels]
        if unknown:
            raise GaussDetError(f"query '{unknown[0]}' is not in the label space (--labels); "
                                f"use 'gaussdet query' for new prompts")
        det = self.detections("labels", c.labels)
        vasds = self.vasd(stats, det)
        self._save_vasd("labels", vasds)
        t = time.perf_counter()
        for q in c.queries:
            results[q] = self._score(q, groups, vasds, 1 + c.labels.index(q), index, qcfg)
        if c.referring:
            rdet = self.detections("referring", c.referring)
            for s in c.referring:
                one = rdet.subset([s])
                rv = self.vasd(stats, one)
                results[s] = self._score(s, groups, rv, 1, index, qcfg)
        self._time("queries", t)
        if write_outputs:
            self.write_outputs(results)
        return {"groups": groups, "stats": stats, "vasd": vasds, "results": results, "timings": self.timings}

    def _score(self, q, groups, vasds, col, index, qcfg) -> QueryResult:
        dists = {lv: v.distribution(qcfg.topk) for lv, v in vasds.items()}
        try:
            return score_query(q, groups.levels, dists, col, index, qcfg)
        except GaussDetError:
            self.log(f"warning: no instance group supports '{q}'; its masks are empty")
            n = len(self.scene.gaussians)
            return QueryResult(q, np.zeros(n, np.float32), np.zeros(n, bool), {})

    def _save_vasd(self, name, vasds: dict[str, VASD]) -> None:
        for lv, v in vasds.items():
            save_npz(self.out / "vasd" / f"{name}_{lv}.npz", ensemble=v.ensemble, per_k=v.per_k,
                     ks=np.array(v.ks), prompts=np.array(json.dumps(v.prompts)))

    def write_outputs(self, results: dict[str, QueryResult], views: list[str] | None = None) -> None:
        from gaussdet.io.gaussians import write_ply

        t = time.perf_counter()
        views = views or self.cfg.views or [cam.name for cam in self.scene.cameras]
        for q, r in results.items():
            fn = query_filename(q)
            save_npy(self.out / "scores" / f"{fn}.npy", r.scores)
            write_ply(self.out / "segments" / f"{fn}.ply", self.scene.gaussians.subset(r.selected))
        render_query_masks(self, results, views, self.out / "masks", overlays=self.out / "overlays")
        self._time("outputs", t)


def render_query_masks(pipe: Pipeline, results: dict[str, QueryResult], views: list[str], out: Path,
                       overlays: Path | None = None) -> None:
    """All queries of a view in one render: one channel per query (selected = 1)."""
    from gaussdet.render.view import render_view

    queries = list(results)
    if not queries:
        return
    sel = torch.as_tensor(np.stack([results[q].selected for q in queries], 1).astype(np.float32))
    for vi, name in enumerate(tqdm(views, desc="rendering query masks", unit="view", disable=not pipe.progress)):
        cam = pipe.scene.camera(name)
        img = render_view(pipe.st, cam, features=sel).colors.numpy()
        rgb = None
        if overlays is not None and vi < OVERLAY_VIEWS:
            try:
                rgb = pipe.scene.load_image(cam)
            except GaussDetError:
                rgb = None
        for qi, q in enumerate(queries):
            m = img[..., qi] >= MASK_THRESHOLD
            save_png(out / cam.name / f"{query_filename(q)}.png", (m * 255).astype(np.uint8))
            if rgb is not None:
                save_png(overlays / query_filename(q) / f"{cam.name}.png", overlay(rgb, m))


def overlay(rgb: np.ndarray, mask: np.ndarray, color=(255, 40, 40), alpha: float = 0.55) -> np.ndarray:
    """The mask over the image: tinted inside, outlined."""
    import cv2

    out = rgb.astype(np.float32).copy()
    out[mask] = (1 - alpha) * out[mask] + alpha * np.array(color, np.float32)
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    out[edge] = color
    return out.astype(np.uint8)
