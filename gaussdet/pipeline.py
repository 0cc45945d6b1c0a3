"""The pipeline: scene -> masks -> instance groups -> detections -> VASD -> answers.

``Pipeline(scene, config, out)`` is the one centre: one method per stage (each returns
the object it built; the :class:`~gaussdet.store.RunStore` persists it and reuses it
while its inputs are unchanged), ``answer(text)`` / ``query(text)`` for any text after
the run, and ``run()`` for everything. The CLI, the viewer, the demo and the ablations
use only these public methods.

Every input that can be checked cheaply (detection files, queries, masks and groups
given, the detector's name and endpoint, images) is checked when the pipeline is built,
before any heavy stage, so a bad run fails in seconds.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from gaussdet.config import DetectorConfig, MaskConfig, RunConfig
from gaussdet.detect import Detector, detect_scene, make_detector
from gaussdet.detect.base import dropped_reasons, request_bound_line
from gaussdet.errors import GaussDetError
from gaussdet.grouping.build import build_groups
from gaussdet.grouping.groups import Groups
from gaussdet.grouping.importers import load_given_groups
from gaussdet.io.cameras import Camera, load_cameras
from gaussdet.io.detections import Detections, read_coco
from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.splats import write_gaussians
from gaussdet.io.scene import Scene, open_scene
from gaussdet.masks.classical import write_classical_masks
from gaussdet.masks.sam import write_sam_masks
from gaussdet.query.knn import NeighborIndex
from gaussdet.query.referring import head_category, view_dependent, viewer_axis
from gaussdet.query.score import QueryResult, category_prior, score_query
from gaussdet.query.viewpoint import group_centres, transfer_votes, view_order
from gaussdet.render.alignment import alignment_check
from gaussdet.render.view import SceneTensors, render_view, scene_tensors
from gaussdet.store import RunStore, array_digest, digest
from gaussdet.synth.sources import load_gt, simulated_masks
from gaussdet.utils.log import Messages
from gaussdet.vasd.repair import gaussian_votes, repaired_stats, split_groups
from gaussdet.vasd.stats import ViewStats, compute_levels_view_stats
from gaussdet.vasd.vasd import VASD, aggregate, bbox_baseline, vasd_from_stats
from gaussdet.views import GenerateConfig, ViewSelection, ViewsConfig, choose_views, generate_views, render_images
from gaussdet.views import generate as views_generate

MASK_THRESHOLD = 0.5  # a pixel is in a query's mask when the selection gives >= half its weight
OVERLAY_VIEWS = 3
KNN = 16


@dataclass
class RunResult:
    """What :meth:`Pipeline.run` returns."""

    groups: Groups
    stats: dict[str, ViewStats]
    vasd: dict[str, VASD]  # the label space's VASD per level
    results: dict[str, QueryResult]  # per query and referring sentence
    timings: dict[str, float]


@dataclass
class Selection:
    """The Gaussians a text selects.

    gaussians: [N] bool; scores: [N] float32 filtered score in [0, 1];
    group_scores: level -> [G] the groups' scores before thresholding.
    """

    text: str
    gaussians: np.ndarray
    scores: np.ndarray
    group_scores: dict
    pipeline: "Pipeline" = field(repr=False)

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
        ``format``; atomically."""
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


class Pipeline:
    """GaussDet on one scene.

    Args:
        scene: a :class:`Scene` (``open_scene(path)``, or built in memory from a
            :class:`GaussianModel` and cameras).
        config: the :class:`RunConfig`.
        out: the OUT folder (or a :class:`RunStore`).
        groups: instance groups given in memory (a :class:`Groups` or [N] int ids),
            instead of grouping here.
        detections / referring_detections: :class:`Detections` given in memory.
        record: write OUT/run.json (False for variants that share an OUT).
    """

    def __init__(self, scene: Scene, config: RunConfig, out, *, groups: Groups | np.ndarray | None = None,
                 detections: Detections | None = None, referring_detections: Detections | None = None,
                 progress: bool = True, log=None, record: bool = True):
        self.scene = scene
        self.config = config.with_scene(scene.source)
        self.store = out if isinstance(out, RunStore) else RunStore(out, log)
        self.progress = progress
        self.log = log  # None: the 'gaussdet' logger (gaussdet.utils.log)
        self.msg = Messages(log)
        self.device = resolve_device(self.config.device)
        self.timings: dict[str, float] = {}
        self._tensors: SceneTensors | None = None
        self._keys: dict[str, str] = {}
        self._groups = _as_groups(groups, len(scene.gaussians)) if groups is not None else None
        self._given = {"labels": detections, "referring": referring_detections}
        self._detector: Detector | None = None
        self._label_vasd: dict[str, VASD] | None = None
        self._stats: tuple[Groups, dict[str, ViewStats]] | None = None
        self._repaired: tuple[dict, dict[str, ViewStats]] | None = None
        self._sentence_vasd: dict[str, dict[str, VASD]] = {}
        self._output_visibility: dict[tuple, dict[str, np.ndarray]] = {}
        self._centres: dict[tuple, np.ndarray] = {}
        self._label_votes: dict[str, np.ndarray] = {}
        self._model_scene: Scene | None = None
        self.scene = self._with_views(scene)
        self.check()
        if record:
            if not self.store.has_config():  # once per OUT: warn about misaligned cameras
                for w in alignment_check(self.scene)["warnings"]:
                    self.msg.warning(w)
            dropped = {k: self._given[k].info.get("dropped_on_load") for k in self._given
                       if self._given[k] is not None and self._given[k].info.get("dropped_on_load")}
            self.store.save_config(self.config, {"boxes dropped on load": dropped} if dropped else None)

    @classmethod
    def open(cls, out, scene: Scene | None = None, query_overrides: dict | None = None, device: str | None = None,
             **kw) -> "Pipeline":
        """The pipeline of a processed OUT folder, its scene opened again from run.json
        (or given), for answering queries. ``query_overrides``: QueryConfig fields;
        ``device``: where to compute now (default: the run's)."""
        store = out if isinstance(out, RunStore) else RunStore(out, kw.get("log"))
        cfg = store.load_config()
        if device is not None:
            cfg = replace(cfg, device=device)
        if query_overrides:
            cfg = replace(cfg, query=replace(cfg.query, **query_overrides))
        if scene is None:
            if cfg.scene is None:
                raise GaussDetError("this run's scene was given in memory: pass it (Pipeline.open(out, scene=...))",
                                    store.out)
            scene = open_scene(cfg.scene)
        return cls(scene, cfg, store, record=False, **kw)

    @property
    def out(self) -> Path:
        return self.store.out

    @property
    def scene_tensors(self) -> SceneTensors:
        """The scene's activated parameters as tensors (converted once)."""
        if self._tensors is None:
            self._tensors = scene_tensors(self.scene.gaussians, device=self.device)
        return self._tensors

    def _time(self, name, t0):
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0

    # -- checks before any work -------------------------------------------------------------
    def check(self) -> None:
        """Refuse, in seconds, what would otherwise fail after minutes of work."""
        c, sc = self.config, self.scene
        if not sc.cameras:
            raise GaussDetError("the scene has no cameras", sc.root)
        for v in c.views or ():
            sc.camera(v)
        if self._groups is None and not c.grouping.given:
            if not c.masks.path and not c.masks.source:
                raise GaussDetError("give --masks DIR, --mask-source sam|classical|simulated, or --groups FILE")
            if c.masks.path and not Path(c.masks.path).is_dir():
                raise GaussDetError("mask folder not found", c.masks.path)
            if not c.masks.path:
                check_mask_source(sc, c.masks)
        elif self._groups is None and not Path(c.grouping.given).exists():
            raise GaussDetError("groups file or folder not found", c.grouping.given)
        need_detector = []
        for kind, prompts in (("labels", c.labels), ("referring", c.referring)):
            if not prompts:
                continue
            det = self._given_detections(kind)
            if det is None:
                need_detector.append(kind)
                continue
            missing = [p for p in prompts if p not in det.prompts]
            if missing:
                raise GaussDetError(f"prompt '{missing[0]}' is not a category of the detection file",
                                    self._given_path(kind))
            if c.model_views is None:  # else checked once the model views are chosen
                self._check_coverage(kind, det, sc.cameras)
        if need_detector:
            if not c.detector.name:
                flag = "--detections" if need_detector[0] == "labels" else "--referring-detections"
                raise GaussDetError(f"no detector configured and no {flag} file given: cannot detect "
                                    f"{need_detector[0]} prompts")
            if c.detector.name in ("simulated", "qwen-openai"):  # cheap to build: build now
                self.detector().check_prompts([p for k in need_detector
                                               for p in (c.labels if k == "labels" else c.referring)])
            elif c.model_views is None:
                sc.check_images()

    def _check_coverage(self, kind: str, det: Detections, cameras) -> None:
        uncovered = [cam.name for cam in cameras if cam.name not in det.images]
        if uncovered:
            raise GaussDetError(f"the detection file has no image for view '{uncovered[0]}' "
                                f"({len(uncovered)} of {len(cameras)} model views missing)", self._given_path(kind))

    # -- the views the models see -----------------------------------------------------------
    def _with_views(self, scene: Scene) -> Scene:
        """A scene without cameras gets generated views (``OUT/views/``: cameras.json,
        images, views.json); one whose cameras have no images gets them rendered
        (``OUT/views/images/``) when SAM, the classical masks or a real detector need them."""
        if not scene.cameras:
            return self._generated_scene(scene)
        if scene.images_dir is None and self._needs_images():
            folder = self.store.generated_views_dir / "images"
            key = digest([self._key("gaussians"), self._key("all_cameras")])
            st = self.store.stage("rendered images", folder, {"key": key})
            if not st.done():
                self.msg.info(f"no images for the {len(scene.cameras)} cameras: rendering them from the Gaussians "
                              f"into {folder}")
                t = time.perf_counter()
                render_images(self.scene_tensors, scene.cameras, folder, progress=self.progress, key=key)
                self.store.finish(st)
                self._time("views", t)
            return replace(scene, images_dir=folder, meta={**scene.meta, "images": "rendered", "views_key": key})
        return scene

    def _needs_images(self) -> bool:
        c = self.config
        masks = self._groups is None and not c.grouping.given and not c.masks.path and c.masks.source in ("sam",
                                                                                                        "classical")
        return masks or bool(c.detector.name and c.detector.name != "simulated")

    def generation_config(self) -> GenerateConfig:
        """How views are generated for a scene without cameras (``--model-views`` sets
        their number)."""
        g = self.config.generated_views
        return g if self.config.model_views is None else replace(g, count=self.config.model_views)

    def _generated_scene(self, scene: Scene) -> Scene:
        gcfg = self.generation_config()
        folder = self.store.generated_views_dir
        key = digest([self._key("gaussians"), asdict(gcfg), views_generate.RULES_VERSION])
        st = self.store.stage("generated views", folder / "views.json", {"key": key})
        t = time.perf_counter()
        cams = self.store.load_generated_cameras() if st.done() else None
        if cams is not None:
            render_images(self.scene_tensors, cams, folder / "images", progress=self.progress, key=key)  # if interrupted
        else:
            self.msg.info(f"no cameras: generating {gcfg.count} views from the Gaussians into {folder} "
                          f"(gaussdet views; {gcfg.size[0]}x{gcfg.size[1]}, fov {gcfg.fov:g} deg)")
            gv = generate_views(self.scene_tensors, gcfg, folder, progress=self.progress, key=key)
            cams = sorted(gv.cameras, key=lambda c: c.name)
            cov = gv.selection.coverage
            self.msg.info(f"generated views: {len(cams)} kept of {len(gv.selection.candidates)} candidates "
                          f"({', '.join(f'{n} {f}' for f, n in gv.selection.generated['kept_families'].items())}); "
                          f"opaque Gaussians seen in >= 1 / >= 3 of them: {cov['chosen_seen_ge1']:.1%} / "
                          f"{cov['chosen_seen_ge3']:.1%}")
            self.store.finish(st)
        self._time("views", t)
        return replace(scene, cameras=cams, images_dir=folder / "images",
                       meta={**scene.meta, "camera_source": str(folder / "cameras.json"), "views": "generated",
                             "views_key": key})

    @property
    def model_scene(self) -> Scene:
        """The scene as SAM and the detector see it: its cameras limited to the model views
        the views stage chose (``config.model_views``; all cameras when None). Masks,
        detections, grouping and VASD read only these views; output masks are rendered at
        any camera of :attr:`scene`."""
        if self._model_scene is None:
            self._model_scene = self._choose_model_views()
        return self._model_scene

    def view_selection(self) -> ViewSelection | None:
        """OUT/views.json's selection (None when every camera is a model view)."""
        n = self.config.model_views
        if n is None or n >= len(self.scene.cameras):
            return None
        vcfg = ViewsConfig(count=n)
        st = self.store.stage("views", self.store.view_selection_path,
                              {"gaussians": self._key("gaussians"), "cameras": self._key("all_cameras"),
                               "views": asdict(vcfg)})
        sel = self.store.load_view_selection() if st.done() else None
        if sel is None:
            t = time.perf_counter()
            sel = choose_views(self.scene_tensors, self.scene.cameras, vcfg, self.progress)
            self.store.save_view_selection(sel)
            self.store.finish(st)
            self._time("views", t)
        return sel

    def _choose_model_views(self) -> Scene:
        n, cams = self.config.model_views, self.scene.cameras
        if n is not None and n > len(cams):
            self.msg.info(f"model views: {n} asked, the scene has {len(cams)} cameras: using all of them")
        sel = self.view_selection()
        if sel is None:
            return self.scene
        keep = set(sel.model_views)
        scene = replace(self.scene, cameras=[c for c in cams if c.name in keep])
        cov = sel.coverage
        self.msg.info(f"model views: {len(scene.cameras)} of {len(cams)} cameras (OUT/views.json); opaque Gaussians "
                      f"seen in >= 1 / >= 3 of them: {cov['chosen_seen_ge1']:.1%} / {cov['chosen_seen_ge3']:.1%} "
                      f"(all cameras: {cov['candidates_seen_ge1']:.1%} / {cov['candidates_seen_ge3']:.1%})")
        for kind, prompts in (("labels", self.config.labels), ("referring", self.config.referring)):
            det = self._given_detections(kind) if prompts else None
            if det is not None:
                self._check_coverage(kind, det, scene.cameras)
        if self.config.detector.name and self.config.detector.name not in ("simulated",):
            scene.check_images()
        return scene

    def plan(self) -> str:
        """One line: how many images each model is run on (a run's cost is its model calls)."""
        c, ms = self.config, self.model_scene
        n, total = len(ms.cameras), len(self.scene.cameras)
        parts = [f"{n} of {total} views to the models"]
        if not c.grouping.given and self._groups is None and not c.masks.path:
            parts.append(f"{c.masks.source} masks on {n} images")
        for kind, prompts in (("labels", c.labels), ("referring", c.referring)):
            if prompts and self._given_detections(kind) is None and c.detector.name:
                # Qwen2.5-VL: one call per image and prompt; open-set detectors batch the prompts
                parts.append(f"detector {c.detector.name} on {n} images for {len(prompts)} "
                             f"{'label' if kind == 'labels' else 'sentence'} prompt{'s' * (len(prompts) != 1)}")
        return "plan: " + "; ".join(parts)

    def _given_path(self, kind: str) -> str | None:
        d = self.config.detector
        return d.detections if kind == "labels" else d.referring_detections

    def _given_detections(self, kind: str) -> Detections | None:
        """Detections given in memory or as a file (read once)."""
        if self._given[kind] is None and self._given_path(kind):
            self._given[kind] = read_coco(self._given_path(kind))
            dropped = self._given[kind].info.get("dropped_on_load", {})
            if dropped:
                self.msg.warning(f"{self._given_path(kind)}: dropped {sum(dropped.values())} boxes on load "
                         f"({dropped_reasons(dropped)})")
        return self._given[kind]

    # -- content keys -----------------------------------------------------------------------
    def _key(self, part: str) -> str:
        """Content fingerprints of the inputs, computed once per pipeline."""
        if part not in self._keys:
            sc, fp = self.scene, self.store.fingerprints
            if part in ("cameras", "images"):  # what the model stages read: the model views
                sc = self.model_scene
            if part == "gaussians":
                g = sc.gaussians
                if sc.source is not None and sc.ply_path is not None:
                    v = digest([fp.file(sc.ply_path), sc.source.drop_invalid, len(g)])
                else:
                    v = array_digest(g.means, g.log_scales, g.quats_raw, g.opacity_logits, g.sh)
            elif part in ("cameras", "all_cameras"):
                v = digest([(c.name, c.width, c.height, array_digest(c.viewmat, c.K)) for c in sc.cameras])
            elif part == "images":
                v = fp.files(sc.image_path(c) for c in sc.cameras)
            elif part == "gt":
                v = fp.folder(Path(sc.root) / "gt") if sc.root is not None else "none"
            else:
                raise KeyError(part)
            self._keys[part] = v
        return self._keys[part]

    # -- stages -----------------------------------------------------------------------------
    def masks(self) -> Path:
        """The folder of 2D instance masks (given, or made here and reused)."""
        c = self.config
        if c.masks.path:
            return Path(c.masks.path)
        d = self.store.mask_dir
        src = c.masks.source
        inputs = {"cameras": self._key("cameras"), "masks": asdict(c.masks), "seed": c.seed,
                  "from": self._key("gt") if src == "simulated" else self._key("images")}
        st = self.store.stage("masks", d / "done", inputs)
        if st.done():
            return d
        t = time.perf_counter()
        write_masks(self.model_scene, c.masks, d, seed=c.seed, progress=self.progress, log=self.log)
        (d / "done").write_text("ok\n")
        self.store.finish(st)
        self._time("masks", t)
        return d

    def groups(self) -> Groups:
        """The instance groups (given, or made here and reused)."""
        if self._groups is not None:
            return self._groups
        c, n = self.config, len(self.scene.gaussians)
        if c.grouping.given:
            self._groups = load_given_groups(c.grouping.given, n)
            return self._groups
        mdir = self.masks()
        g = c.grouping
        fp = self.store.fingerprints
        if c.model_views is None:
            masks_key = fp.folder(mdir, "*.npy")
        else:  # nothing outside the model views is read, not even to be hashed
            masks_key = fp.files(mdir / f"{cam.name}_s.npy" for cam in self.model_scene.cameras)
        base = {"gaussians": self._key("gaussians"), "cameras": self._key("cameras"), "masks": masks_key}
        tag = g.file_tag
        extra = self._feature_cameras()
        gkey = asdict(replace(g, given=None))
        if extra:  # the cameras only the renderer reads; without a budget the option changes nothing
            gkey["feature_cameras"] = self._key("all_cameras")
        else:
            gkey.pop("feature_views")
        st = self.store.stage("grouping", self.store.groups_path(g.method, tag), {**base, "grouping": gkey})
        groups = self.store.load_groups(g.method, n, tag) if st.done() else None
        if groups is None:
            t = time.perf_counter()
            fkey = digest({**base, "features": asdict(g.features), "side": g.mask_side})
            groups, _ = build_groups(self.model_scene, mdir, g, (self.store.features_path, fkey),
                                     progress=self.progress, extra_cameras=extra)
            self.store.save_groups(g.method, groups, tag)
            self.store.finish(st)
            self._time("grouping", t)
        self._groups = groups
        return groups

    def _feature_cameras(self) -> list:
        """The cameras outside the model views that grouping renders (no model reads them):
        all of them when ``grouping.feature_views`` is "all" and a budget left some out."""
        if self.config.grouping.feature_views != "all" or self.config.grouping.method != "hdbscan":
            return []
        keep = {c.name for c in self.model_scene.cameras}
        return [c for c in self.scene.cameras if c.name not in keep]

    def detector(self) -> Detector | None:
        """The run's detector, built once (None when the run uses detection files only)."""
        if self._detector is None and self.config.detector.name:
            self._detector = build_detector(self.config.detector, self.scene, self.config.seed)
        return self._detector

    def detections(self, kind: str, prompts) -> Detections:
        """COCO detections of ``prompts`` (kind: labels | referring): given, or detected
        and reused."""
        prompts = list(prompts)
        given = self._given_detections(kind)
        if given is not None:
            return given.subset(prompts)
        return self._detected(kind, self.store.detections_path(kind), prompts)

    def _detected(self, what: str, path: Path, prompts: list[str], announce: bool = False) -> Detections:
        """The run detector's detections of ``prompts``, kept at ``path`` and reused while
        the cameras, the images (or ground truth), the detector and the prompts are the same.
        ``announce``: say so before detecting (prompts asked after the run)."""
        det_obj = self.detector()
        st = self.store.stage(f"detections ({what})", path,
                              {"cameras": self._key("cameras"), "detector": det_obj.name, "config": det_obj.config,
                               "prompts": prompts, "from": self._key("gt") if det_obj.simulated else self._key("images")})
        det = self.store.load_detections(path) if st.done() else None
        if det is not None:
            return det
        if announce:
            self.msg.info(f"detecting {what} with {det_obj.name}{' (SIMULATED)' if det_obj.simulated else ''} "
                     f"on {len(self.model_scene.cameras)} views")
        if det_obj.simulated:
            self.msg.warning(f"detections ({what}): SIMULATED detector from the synthetic ground truth (not a real model)")
        else:
            self.model_scene.check_images()
        bound = request_bound_line(det_obj, len(self.model_scene.cameras), prompts)
        if bound:
            self.msg.info(f"detections ({what}): {bound}")
        t = time.perf_counter()
        cache = self.store.detection_cache_for(self.scene.meta.get("views_key"))
        det = detect_scene(self.model_scene, det_obj, prompts, cache, progress=self.progress,
                           batch_size=self.config.detector.batch_size)
        dropped = det.info.get("dropped", {})
        if dropped:
            self.msg.warning(f"detections ({what}): dropped {sum(dropped.values())} bad boxes ({dropped_reasons(dropped)})")
        self._time("detection", t)
        self.store.save_detections(path, det)
        self.store.finish(st)
        return det

    def _stats_tag(self) -> str:
        c = self.config
        return ("" if c.vasd.occlusion_aware else "_isolated") + ("" if c.grouping.method == "hdbscan" else f"_{c.grouping.method}")

    def view_stats(self, groups: Groups | None = None) -> dict[str, ViewStats]:
        """Per level: the valid Gaussians of every group in every view (paper 4.3); kept in
        memory once made or read (new prompts reuse them)."""
        groups = groups if groups is not None else self.groups()
        if self._stats is not None and self._stats[0] is groups:
            return self._stats[1]
        vcfg = self.config.vasd
        out, todo = {}, {}
        tag = self._stats_tag()
        for lv, ids in groups.levels.items():
            st = self.store.stage(f"view statistics ({lv})", self.store.views_path(lv, tag),
                                  {"gaussians": self._key("gaussians"), "cameras": self._key("cameras"),
                                   "groups": array_digest(ids), "opacity": vcfg.opacity_threshold,
                                   "sig": vcfg.significance_threshold, "occlusion_aware": vcfg.occlusion_aware})
            out[lv] = self.store.load_view_stats(lv, tag) if st.done() else None
            if out[lv] is None:
                todo[lv] = st
        # The levels not made yet: together where a view's render serves them all
        # (occlusion-aware significance), else one at a time, each saved when done.
        batches = [list(todo)] if vcfg.occlusion_aware and todo else [[lv] for lv in todo]
        for batch in batches:
            t = time.perf_counter()
            made = compute_levels_view_stats(self.scene_tensors, self.model_scene.cameras,
                                             {lv: groups.levels[lv] for lv in batch}, vcfg, self.progress)
            for lv in batch:
                self.store.save_view_stats(lv, tag, made[lv])
                self.store.finish(todo[lv])
                out[lv] = made[lv]
            self._time("vasd_views", t)
        self._stats = (groups, out)
        return out

    def vasd_stats(self) -> dict[str, ViewStats]:
        """The view statistics VASD and the answers use: :meth:`view_stats`, with the
        groups split by their Gaussians' label votes when ``config.vasd.repair`` is set
        (beyond the paper; no new renders). Their ``group_ids`` are the groups answered."""
        rc = self.config.vasd.repair
        stats = self.view_stats()
        if rc is None:
            return stats
        if self._repaired is not None and self._repaired[0] is stats:
            return self._repaired[1]
        if self.config.label_assignment == "bbox":
            raise GaussDetError("group repair needs VASD votes; the bbox baseline assigns whole groups")
        t = time.perf_counter()
        det = self.detections("labels", self.config.labels)
        means = self.scene.gaussians.means
        out = {}
        for lv, vs in stats.items():
            # the parts keep each view's valid Gaussians and significance, so these votes are
            # the repaired stats' too: kept for the view transfer's category centres
            self._label_votes[lv] = votes = gaussian_votes(vs, det)
            new = split_groups(vs.group_ids, votes, means, rc)
            out[lv] = repaired_stats(vs, new)
            self.msg.info(f"group repair (level {lv}): {vs.num_groups} -> {out[lv].num_groups} groups")
        self._time("group_repair", t)
        self._repaired = (stats, out)
        return out

    def vasd(self, stats: dict[str, ViewStats], det: Detections) -> dict[str, VASD]:
        """VASD of ``det``'s prompts per level (paper 4.4), or the bbox baseline."""
        t = time.perf_counter()
        if self.config.label_assignment == "bbox":
            res = {lv: bbox_baseline(s, det) for lv, s in stats.items()}
        else:
            res = {lv: vasd_from_stats(s, det, self.config.vasd) for lv, s in stats.items()}
        self._time("vasd_labels", t)
        return res

    def neighbor_index(self) -> NeighborIndex:
        """The 16-NN graph of the Gaussian centres (for the bilateral filter)."""
        n = len(self.scene.gaussians)
        st = self.store.stage("kNN graph", self.store.knn_path, {"gaussians": self._key("gaussians"), "k": KNN})
        index = self.store.load_knn(n) if st.done() else None
        if index is None:
            t = time.perf_counter()
            index = NeighborIndex.build(self.scene.gaussians.means, KNN)
            self.store.save_knn(index)
            self.store.finish(st)
            self._time("knn", t)
        return index

    def label_vasd(self) -> dict[str, VASD]:
        """The label space's VASD (from this run, from OUT, or computed)."""
        if self._label_vasd is None:
            levels = list(self.groups().levels)
            v = self.store.load_vasd("labels", levels)
            stats = self.vasd_stats()
            if v is None or any(x.prompts != list(self.config.labels) or x.ensemble.shape[0] != stats[lv].num_groups
                                for lv, x in v.items()):
                v = self.vasd(self.vasd_stats(), self.detections("labels", self.config.labels))
                self.store.save_vasd("labels", v)
            self._label_vasd = v
        return self._label_vasd

    # -- answers ----------------------------------------------------------------------------
    def score(self, text: str, vasds: dict[str, VASD], col: int, allow_empty: bool = False,
              prior: dict[str, np.ndarray] | None = None) -> QueryResult:
        """Per-Gaussian scores of column ``col`` of ``vasds`` (supplementary B).
        ``allow_empty``: no supporting group gives an empty answer with a warning;
        ``prior``: level -> [G] weights of the groups (the referring prior)."""
        qcfg = self.config.query
        dists = {lv: v.distribution(qcfg.topk) for lv, v in vasds.items()}
        index = self.neighbor_index() if qcfg.bilateral else None
        levels = {lv: s.group_ids for lv, s in self.vasd_stats().items()}
        try:
            return score_query(text, levels, dists, col, index, qcfg, prior)
        except GaussDetError:
            if not allow_empty:
                raise
            self.msg.warning(f"no instance group supports '{text}'; its masks are empty")
            n = len(self.scene.gaussians)
            return QueryResult(text, np.zeros(n, np.float32), np.zeros(n, bool), {})

    def answer(self, text: str) -> QueryResult:
        """Any text: a label from the label space, a sentence the run detected, or a new
        prompt (detected on demand with the run's detector, cached in OUT)."""
        text = text.strip()
        if not text:
            raise GaussDetError("empty query")
        labels = list(self.config.labels)
        if text in labels:
            return self.score(text, self.label_vasd(), 1 + labels.index(text))
        det = self.prompt_detections(text)
        return self.score(text, self.vasd(self.vasd_stats(), det), 1, prior=self.referring_prior(text))

    def view_answer(self, text: str, view: str | Camera) -> QueryResult:
        """A view-dependent sentence as seen from ``view``: its VASD from the votes of the
        ``config.query.view_neighbors`` views nearest ``view`` (camera position and
        direction; the view itself first), all of them counted, each carried to ``view`` by
        the rank of the group it names among the head category's groups where the sentence
        ranks left-right or near-far (``config.query.view_transfer``); beyond the paper."""
        m = self.config.query.view_neighbors
        if text not in self._sentence_vasd:
            self._sentence_vasd[text] = self.vasd(self.vasd_stats(), self.prompt_detections(text))
        cam = view if isinstance(view, Camera) else self.scene.camera(view)
        near = nearest_views(self.model_scene.cameras, cam, m)  # rows of the model views
        vcfg = self.config.vasd
        prior = self.referring_prior(text)
        qcfg = self.config.query
        head, axis = head_category(text, self.config.labels), viewer_axis(text)
        transfer = qcfg.view_transfer and head is not None and axis is not None
        if transfer:  # the head category's groups, as the gate of the referring prior has them
            col = 1 + list(self.config.labels).index(head)
            gate_cfg = replace(qcfg, referring_prior="gate")
            gates = {lv: category_prior(v.distribution(qcfg.topk), col, gate_cfg) > 0
                     for lv, v in self.label_vasd().items()}
        local = {}
        for lv, v in self._sentence_vasd[text].items():
            votes = v.votes[near]
            if transfer:
                votes = self._transferred(lv, votes, near, cam, gates[lv], axis, col)
            d = aggregate(votes, self.vasd_stats()[lv].visibility[near], (0,), vcfg.sbr)
            local[lv] = VASD(lv, v.prompts, (0,), d, d[0], votes)
        return self.score(text, local, 1, allow_empty=True, prior=prior)

    def _transferred(self, lv: str, votes: np.ndarray, near: np.ndarray, cam: Camera, gate: np.ndarray,
                     axis: str, col: int) -> np.ndarray:
        """A view-dependent sentence's votes of the ``near`` model views carried to ``cam``
        by rank along ``axis`` among the groups of ``gate`` ([G] bool: the head category's,
        label column ``col``; :func:`gaussdet.query.viewpoint.transfer_votes`)."""
        stats = self.vasd_stats()[lv]
        centres = self._category_centres(lv, col)

        def candidates(vis: np.ndarray, view: Camera):
            c = np.nonzero(gate & (vis >= VISIBLE_SHARE))[0]
            return c, view_order(view, centres[c], axis)

        cams = self.model_scene.cameras
        near_c = [candidates(stats.visibility[r], cams[r]) for r in near]
        return transfer_votes(votes, near_c, candidates(self.output_visibility(cam)[lv], cam))

    def _category_centres(self, lv: str, col: int) -> np.ndarray:
        """[G, 3] where each group of level ``lv`` stands, for ranking it across a view: the
        mean position of its Gaussians whose label-map votes (summed over the model views) go
        most to column ``col``, the category ranked. A group also holds the table round an
        object's base, which pulls its plain mean off the object; a group with no such
        Gaussian keeps its plain mean."""
        key = (lv, col)
        if key not in self._centres:
            stats = self.vasd_stats()[lv]
            if lv not in self._label_votes:  # per level: only a grouped Gaussian has votes
                self._label_votes[lv] = gaussian_votes(stats, self.detections("labels", self.config.labels))
            votes, means = self._label_votes[lv], self.scene.gaussians.means
            ids, G = stats.group_ids, stats.num_groups
            own = (votes.argmax(1) == col) & (votes.sum(1) > 0) & (ids >= 0)
            has = np.bincount(ids[own], minlength=G) > 0
            self._centres[key] = np.where(has[:, None], group_centres(means, np.where(own, ids, -1), G),
                                          group_centres(means, ids, G))
        return self._centres[key]

    def output_visibility(self, cam: Camera) -> dict[str, np.ndarray]:
        """Level -> [G] share of each group's Gaussians valid in ``cam`` (as a model view's
        ``visibility``), from one render there, kept for the run."""
        key = (cam.name, cam.width, cam.height, cam.viewmat.tobytes())
        if key not in self._output_visibility:
            stats = self.vasd_stats()
            one = compute_levels_view_stats(self.scene_tensors, [cam], {lv: s.group_ids for lv, s in stats.items()},
                                            self.config.vasd, progress=False)
            self._output_visibility[key] = {lv: s.visibility[0] for lv, s in one.items()}
        return self._output_visibility[key]

    def is_view_dependent(self, text: str) -> bool:
        """Whether ``text``'s masks are answered per view (see :meth:`view_answer`)."""
        return (self.config.query.view_neighbors > 0 and text not in self.config.labels
                and view_dependent(text))

    def referring_prior(self, sentence: str) -> dict[str, np.ndarray] | None:
        """Level -> [G] weights of the groups that may answer ``sentence``: its head
        category's label score (``config.query.referring_prior``; beyond the paper). None
        when off or when the sentence names no label."""
        qcfg = self.config.query
        if qcfg.referring_prior == "off":
            return None
        head = head_category(sentence, self.config.labels)
        if head is None:
            return None
        col = 1 + list(self.config.labels).index(head)
        return {lv: category_prior(v.distribution(qcfg.topk), col, qcfg) for lv, v in self.label_vasd().items()}

    def query(self, text: str) -> Selection:
        """The Gaussians ``text`` selects (see :class:`Selection`)."""
        r = self.answer(text)
        return Selection(r.query, r.selected, r.scores, r.group_scores, self)

    def prompt_detections(self, text: str) -> Detections:
        """Detections of one prompt outside the label space."""
        c = self.config
        if text in c.referring:
            return self.detections("referring", c.referring).subset([text])
        for kind in ("labels", "referring"):
            det = self._given_detections(kind)
            if det is not None and text in det.prompts:
                return det.subset([text])
        if not c.detector.name:
            raise GaussDetError(f"'{text}' is not in the label space and no detector is configured for this run "
                                f"(it used detection files); rerun with --detector NAME or add it to --labels")
        path = self.store.ondemand_path(digest([asdict(replace(c.detector, api_key=None)), text])[:16])
        return self._detected(f"'{text}'", path, [text], announce=True)

    def answer_queries(self, save_vasd: bool = True) -> dict[str, QueryResult]:
        """Every query and referring sentence of the config."""
        c = self.config
        stats = self.vasd_stats()
        self.neighbor_index()
        det = self.detections("labels", c.labels)
        vasds = self.vasd(stats, det)
        if save_vasd:
            self.store.save_vasd("labels", vasds)
        self._label_vasd = vasds
        t = time.perf_counter()
        labels = list(c.labels)
        results = {q: self.score(q, vasds, 1 + labels.index(q), allow_empty=True) for q in c.query_texts}
        if c.referring:
            rdet = self.detections("referring", c.referring)
            for s in c.referring:
                results[s] = self.score(s, self.vasd(stats, rdet.subset([s])), 1, allow_empty=True,
                                        prior=self.referring_prior(s))
        self._time("queries", t)
        self.store.fingerprints.flush()  # digests computed this run, also when every stage was reused
        return results

    def run(self, write_outputs: bool = True) -> RunResult:
        """All stages, then scores, segments and masks under OUT."""
        self.msg.info(self.plan())
        results = self.answer_queries()
        if write_outputs:
            self.write_outputs(results)
        return RunResult(self.groups(), self.vasd_stats(), self._label_vasd, results, self.timings)

    # -- outputs ----------------------------------------------------------------------------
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


# -- the one place each source is dispatched -------------------------------------------------
def check_mask_source(scene: Scene, cfg: MaskConfig) -> None:
    """What a mask source needs, checked before any work."""
    if cfg.source == "simulated":
        if scene.root is None:
            raise GaussDetError("simulated masks need a synthetic scene (made by 'gaussdet synth')")
        load_gt(scene.root)
    elif cfg.source == "sam":
        if not cfg.checkpoint:
            raise GaussDetError("SAM needs --checkpoint (e.g. sam_vit_h_4b8939.pth from the segment-anything release)")
        if not Path(cfg.checkpoint).is_file():
            raise GaussDetError("SAM checkpoint not found", cfg.checkpoint)
        scene.check_images()
    elif cfg.source == "classical":
        scene.check_images()


def write_masks(scene: Scene, cfg: MaskConfig, out_dir, seed: int = 0, progress: bool = True, log=None) -> Path:
    """Make 2D instance masks for every view with ``cfg.source`` into ``out_dir``."""
    check_mask_source(scene, cfg)
    if cfg.source == "simulated":
        Messages(log).warning("masks: simulated SAM-like masks from the synthetic ground truth (a simulation, not SAM)")
        return simulated_masks(scene.root, out_dir, seed=seed, progress=progress, cameras=scene.cameras)
    if cfg.source == "classical":
        return write_classical_masks(scene, out_dir, progress=progress)
    if cfg.source == "sam":
        return write_sam_masks(scene, out_dir, checkpoint=cfg.checkpoint, model_type=cfg.model_type,
                               device=cfg.device, progress=progress)
    raise GaussDetError("no mask source given (sam, classical or simulated)")


def resolve_device(device: str) -> torch.device:
    """``auto``: the first CUDA device when there is one, else the CPU; ``cuda`` without
    one is a one-line error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise GaussDetError(f"--device {device}: no CUDA device here (torch {torch.__version__}, "
                            f"cuda available: no); use --device cpu or auto")
    return dev


def build_detector(cfg: DetectorConfig, scene: Scene, seed: int = 0) -> Detector:
    """The backend of ``cfg`` (the simulated one reads the synthetic scene's ground truth)."""
    if cfg.name == "simulated":
        return make_detector("simulated", scene_dir=scene.root, seed=seed, cameras=scene.cameras)
    return make_detector(cfg.name, **cfg.options())


def _as_groups(groups, n: int) -> Groups:
    if isinstance(groups, Groups):
        g = groups
    else:
        ids = np.asarray(groups)
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise GaussDetError(f"group ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
        g = Groups({"0": ids.astype(np.int32)}, meta={"method": "given in memory"})
    if g.num_gaussians != n:
        raise GaussDetError(f"groups cover {g.num_gaussians} Gaussians but the scene has {n}")
    return g


# A group counts among a view's candidates for a view-dependent sentence when this share of
# its Gaussians is valid there (the view statistics' filters).
VISIBLE_SHARE = 0.1


def nearest_views(cameras, cam, m: int) -> np.ndarray:
    """Indices of the ``m`` cameras nearest ``cam``: distance between centres (in units of
    the cameras' median distance to their centroid) plus 1 - cos of the angle between the
    viewing directions."""
    c = np.stack([x.center for x in cameras])
    d = np.stack([np.linalg.inv(x.viewmat)[:3, 2] for x in cameras])
    c0, d0 = cam.center, np.linalg.inv(cam.viewmat)[:3, 2]
    scale = float(np.median(np.linalg.norm(c - c.mean(0), axis=1))) or 1.0
    score = np.linalg.norm(c - c0, axis=1) / scale + (1.0 - d @ d0)
    return np.argsort(score, kind="stable")[:m]


def overlay(rgb: np.ndarray, mask: np.ndarray, color=(255, 40, 40), alpha: float = 0.55) -> np.ndarray:
    """The mask over the image: tinted inside, outlined."""
    out = rgb.astype(np.float32).copy()
    out[mask] = (1 - alpha) * out[mask] + alpha * np.array(color, np.float32)
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    out[edge] = color
    return out.astype(np.uint8)
