"""The stages of a run after the views: masks -> instance groups -> detections -> view
statistics (-> group repair) -> VASD, and the kNN graph of the bilateral filter.

Each stage is one :meth:`RunStore.cached <gaussdet.store.RunStore.cached>` call: its
artifact in OUT is reused while the key of its inputs matches, else made and saved.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from gaussdet.detect import Detector
from gaussdet.detect.refine import refine_scene
from gaussdet.errors import GaussDetError
from gaussdet.grouping.build import build_groups
from gaussdet.grouping.groups import Groups
from gaussdet.grouping.importers import load_given_groups
from gaussdet.io.detections import Detections, detections_key
from gaussdet.query.knn import NeighborIndex
from gaussdet.sources import build_detector, build_refiner, detect, write_masks
from gaussdet.store import array_digest, digest, features_key
from gaussdet.utils.atomic import write_text
from gaussdet.vasd.bbox import MATCH_IOU, rendered_boxes
from gaussdet.vasd.repair import gaussian_votes, repaired_stats, split_groups, view_labels
from gaussdet.vasd.stats import ViewStats, compute_levels_view_stats
from gaussdet.vasd.vasd import VASD, bbox_baseline, vasd_from_stats

KNN = 16


class Stages:
    """The pipeline's stages (a part of :class:`~gaussdet.pipeline.Pipeline`)."""

    def masks(self) -> Path:
        """The folder of 2D instance masks (given, or made here and reused)."""
        c = self.config
        if c.masks.path:
            return Path(c.masks.path)
        d = self.store.mask_dir
        inputs = {"cameras": self._key("mask_cameras"), "masks": asdict(c.masks), "seed": c.seed,
                  "from": self._key("gt_masks") if c.masks.source == "simulated" else self._key("mask_images")}

        def make():
            # an image's file is kept (an interrupted run resumes, a view added reuses the
            # others) only while it is made the same way: another source, checkpoint, seed or
            # synthetic ground truth makes every file again (images changed in place are not seen)
            key = digest({"masks": inputs["masks"], "seed": c.seed,
                          **({"from": inputs["from"]} if c.masks.source == "simulated" else {})})
            mark = d / "inputs.key"
            if d.is_dir() and (not mark.is_file() or mark.read_text().strip() != key):
                for f in d.glob("*_s.npy"):
                    f.unlink()
            d.mkdir(parents=True, exist_ok=True)
            write_text(mark, key + "\n")
            write_masks(self.mask_scene, c.masks, d, seed=c.seed, progress=self.progress, log=self.log)
            (d / "done").write_text("ok\n")
            return d

        return self.store.cached("masks", d / "done", inputs, self._timed("masks", make), lambda: d)

    def groups(self) -> Groups:
        """The instance groups (given, or made here and reused)."""
        if self._groups is not None:
            return self._groups
        c, n = self.config, len(self.scene.gaussians)
        if c.grouping.given:
            self._groups = load_given_groups(c.grouping.given, n)
            return self._groups
        mdir, g, fp = self.masks(), c.grouping, self.store.fingerprints
        if c.mask_budget is None:
            masks_key = fp.folder(mdir, "*.npy")
        else:  # nothing outside the mask views is read, not even to be hashed
            masks_key = fp.files(mdir / f"{cam.name}_s.npy" for cam in self.mask_scene.cameras)
        base = {"gaussians": self._key("gaussians"), "cameras": self._key("mask_cameras"), "masks": masks_key}
        extra = self._feature_cameras()
        gkey = asdict(replace(g, given=None))
        if extra:  # the cameras only the renderer reads; without a budget the option changes nothing
            gkey["feature_cameras"] = self._key("all_cameras")
        else:
            gkey.pop("feature_views")

        def make():
            fkey = features_key(**base, grouping=g)
            return build_groups(self.mask_scene, mdir, g, (self.store.features_path, fkey),
                                progress=self.progress, extra_cameras=extra)[0]

        self._groups = self.store.cached(
            "grouping", self.store.groups_path(g.method, g.file_tag), {**base, "grouping": gkey},
            self._timed("grouping", make), lambda: self.store.load_groups(g.method, n, g.file_tag),
            lambda groups: self.store.save_groups(g.method, groups, g.file_tag))
        return self._groups

    def _feature_cameras(self) -> list:
        """The cameras outside the mask views that grouping renders (no model reads them):
        all of them when ``grouping.feature_views`` is "all" and a budget left some out."""
        if self.config.grouping.feature_views != "all" or self.config.grouping.method != "hdbscan":
            return []
        keep = {c.name for c in self.mask_scene.cameras}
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
        given = self.given.get(kind)
        path = self.store.detections_path(kind)
        det = given.subset(prompts) if given is not None else self._detected(kind, path, prompts)
        return self.refined(kind, det, path.with_name(f"{kind}_refined.json"))

    def refined(self, what: str, det: Detections, path: Path) -> Detections:
        """``det`` with a mask for every box that has none (``--refine-masks``), kept at
        ``path`` and reused while the detections and the refiner are the same."""
        if self.config.detector.refine_masks == "off":
            return det
        key = detections_key(det)
        if key in self._refined:
            return self._refined[key]
        if self._refiner is None:
            self._refiner = build_refiner(self.config.detector, self.scene, self.config.seed)
            if self._refiner.simulated:
                self.msg.warning("masks from boxes: SIMULATED from the synthetic ground truth (a simulation, not SAM)")
        ref, ms = self._refiner, self.detect_scene
        # what the masks are made from: the images (or the synthetic ground truth), so that
        # images changed in place are refined again even where their boxes are the same
        source = self._key("gt") if ref.simulated else self._key("detect_images")

        def make():
            return refine_scene(ms, det, ref, self.store.detection_cache / "refined" / source[:16],
                                progress=self.progress)

        out = self.store.cached(f"masks from boxes ({what})", path,
                                {"detections": key, "refiner": ref.name, "config": ref.config, "from": source},
                                self._timed("detection", make), lambda: self.store.load_detections(path),
                                lambda d: self.store.save_detections(path, d))
        self._refined[key] = out
        return out

    def _detected(self, what: str, path: Path, prompts: list[str], announce: bool = False) -> Detections:
        """The run detector's detections of ``prompts``, kept at ``path`` and reused while
        the cameras, the images (or ground truth), the detector and the prompts are the same.
        ``announce``: say so before detecting (prompts asked after the run)."""
        det_obj, ms = self.detector(), self.detect_scene

        def make():
            if announce:
                self.msg.info(f"detecting {what} with {det_obj.name}{' (SIMULATED)' if det_obj.simulated else ''} "
                              f"on {len(ms.cameras)} views")
            return detect(ms, det_obj, prompts, self.store.detection_cache_for(self.scene.meta.get("views_key")),
                          what, batch_size=self.config.detector.batch_size, progress=self.progress, log=self.log)

        inputs = {"cameras": self._key("detect_cameras"), "detector": det_obj.name, "config": det_obj.config,
                  "prompts": prompts, "from": self._key("gt") if det_obj.simulated else self._key("detect_images")}
        return self.store.cached(f"detections ({what})", path, inputs, self._timed("detection", make),
                                 lambda: self.store.load_detections(path),
                                 lambda det: self.store.save_detections(path, det))

    def _stats_tag(self) -> str:
        c = self.config
        return ("" if c.vasd.occlusion_aware else "_isolated") + ("" if c.grouping.method == "hdbscan" else f"_{c.grouping.method}")

    def view_stats(self) -> dict[str, ViewStats]:
        """Per level: the valid Gaussians of every group in every view (paper 4.3); kept in
        memory once made or read (new prompts reuse them)."""
        if self._view_stats is not None:
            return self._view_stats
        groups, vcfg, tag = self.groups(), self.config.vasd, self._stats_tag()
        out, todo = {}, {}
        for lv, ids in groups.levels.items():
            st = self.store.stage(f"view statistics ({lv})", self.store.views_path(lv, tag),
                                  {"gaussians": self._key("gaussians"), "cameras": self._key("detect_cameras"),
                                   "groups": array_digest(ids), "opacity": vcfg.opacity_threshold,
                                   "sig": vcfg.significance_threshold, "occlusion_aware": vcfg.occlusion_aware})
            out[lv] = self.store.reuse(st, lambda lv=lv: self.store.load_view_stats(lv, tag))
            if out[lv] is None:
                todo[lv] = st
        # The levels not made yet: together where a view's render serves them all
        # (occlusion-aware significance), else one at a time, each saved when done.
        batches = [list(todo)] if vcfg.occlusion_aware and todo else [[lv] for lv in todo]
        compute = self._timed("vasd_views", compute_levels_view_stats)
        for batch in batches:
            made = compute(self.scene_tensors, self.detect_scene.cameras, {lv: groups.levels[lv] for lv in batch},
                           vcfg, self.progress)
            for lv in batch:
                out[lv] = self.store.keep(todo[lv], made[lv], lambda vs, lv=lv: self.store.save_view_stats(lv, tag, vs))
        self._view_stats = out
        return out

    def vasd_stats(self) -> dict[str, ViewStats]:
        """The view statistics VASD and the answers use: :meth:`view_stats`, with the
        groups split by their Gaussians' label votes when ``config.vasd.repair`` is set
        (beyond the paper; no new renders). Their ``group_ids`` are the groups answered."""
        rc = self.config.vasd.repair
        stats = self.view_stats()
        if rc is None:
            return stats
        if self._repaired_stats is None:
            if self.config.label_assignment.startswith("bbox"):
                raise GaussDetError("group repair needs VASD votes; the bbox baseline assigns whole groups")
            self._repaired_stats = self._timed("group_repair", self._repair)(stats, rc)
        return self._repaired_stats

    def _repair(self, stats: dict[str, ViewStats], rc) -> dict[str, ViewStats]:
        det = self.detections("labels", self.config.labels)
        means = self.scene.gaussians.means
        out = {}
        for lv, vs in stats.items():
            # the parts keep each view's valid Gaussians and significance, so these votes are
            # the repaired stats' too: kept for the view transfer's category centres
            labels = view_labels(vs, det, self.config.vasd.masks, self.config.vasd.label_nms)
            self._label_votes[lv] = votes = gaussian_votes(vs, det, labels=labels)
            out[lv] = repaired_stats(vs, split_groups(vs.group_ids, votes, means, rc, (vs.gid, labels, vs.sig)))
            if out[lv].num_groups != vs.num_groups:  # said when it split something
                self.msg.info(f"group repair (level {lv}): {vs.num_groups} -> {out[lv].num_groups} groups")
        return out

    def vasd(self, stats: dict[str, ViewStats], det: Detections) -> dict[str, VASD]:
        """VASD of ``det``'s prompts per level (paper 4.4), or the bbox baseline."""

        def make():
            how = self.config.label_assignment
            if how in ("bbox", "bbox-overlap"):
                iou = MATCH_IOU if how == "bbox" else 0.0
                return {lv: bbox_baseline(s, det, self._rendered_boxes(lv, s), iou) for lv, s in stats.items()}
            if how == "bbox-footprint":
                return {lv: bbox_baseline(s, det) for lv, s in stats.items()}
            return {lv: vasd_from_stats(s, det, self.config.vasd) for lv, s in stats.items()}

        return self._timed("vasd_labels", make)()

    def _rendered_boxes(self, lv: str, stats: ViewStats) -> np.ndarray:
        """[V, G, 4] boxes of the groups' rendered masks in the statistics' views (the bbox
        baseline's), rendered once and kept in OUT (every variant on the run shares them)."""
        def make():
            cams = [self.detect_scene.camera(n) for n in stats.view_names]
            return rendered_boxes(self.scene_tensors, cams, stats.group_ids, progress=self.progress)

        inputs = {"gaussians": self._key("gaussians"), "cameras": self._key("detect_cameras"),
                  "groups": array_digest(stats.group_ids), "views": list(stats.view_names)}
        return self.store.cached(f"bbox boxes ({lv})", self.store.bbox_boxes_path(lv), inputs,
                                 self._timed("bbox_renders", make),
                                 lambda: self.store.load_bbox_boxes(lv, stats.visibility.shape),
                                 lambda b: self.store.save_bbox_boxes(lv, b))

    def neighbor_index(self) -> NeighborIndex:
        """The 16-NN graph of the Gaussian centres (for the bilateral filter)."""
        means = self.scene.gaussians.means
        return self.store.cached("kNN graph", self.store.knn_path, {"gaussians": self._key("gaussians"), "k": KNN},
                                 self._timed("knn", lambda: NeighborIndex.build(means, KNN)),
                                 lambda: self.store.load_knn(len(means)), self.store.save_knn)

    def label_vasd(self) -> dict[str, VASD]:
        """The label space's VASD (from this run, from OUT, or computed)."""
        if self._label_vasd is None:
            stats = self.vasd_stats()
            det = self.detections("labels", self.config.labels)
            levels = list(stats)
            self._label_vasd = self.store.cached("label VASD", self.store.vasd_path("labels", levels[0]),
                                                 self._label_vasd_inputs(stats, det), lambda: self.vasd(stats, det),
                                                 lambda: self.store.load_vasd("labels", levels),
                                                 lambda v: self.store.save_vasd("labels", v))
        return self._label_vasd

    def save_label_vasd(self, stats: dict[str, ViewStats], det: Detections, vasds: dict[str, VASD]) -> None:
        """Keep the label space's VASD in OUT with the key of what it was made from."""
        st = self.store.stage("label VASD", self.store.vasd_path("labels", next(iter(stats))),
                              self._label_vasd_inputs(stats, det))
        if not st.done():  # the same key: the same VASD is there already
            self.store.keep(st, vasds, lambda v: self.store.save_vasd("labels", v))

    def _label_vasd_inputs(self, stats: dict[str, ViewStats], det: Detections) -> dict:
        # what the saved VASD was made from, so that a pipeline of another VASD setting,
        # label assignment or detections on the same OUT makes its own instead of reading it
        return {"assignment": self.config.label_assignment, "vasd": asdict(self.config.vasd),
                "labels": list(self.config.labels), "detections": detections_key(det),
                "stats": {lv: [array_digest(s.group_ids, s.visibility), list(s.view_names)] for lv, s in stats.items()}}
