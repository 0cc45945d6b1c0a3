"""GaussDet and its ablations on one processed scene, scored with the official protocols.

``gaussdet``: the run's configuration (the defaults: the best measured setting);
``paper``: every choice of the paper (:meth:`RunConfig.paper`).

The paper's ablations (section 6 and supplementary D) are taken from the paper's
setting: ``no-sbr`` (background votes discarded), ``single-label`` (each label's VASD from
its own boxes alone: the query and the background), ``topk-<K>`` (one K instead of the
ensemble), ``bbox`` (the "GaussDet + bbox" baseline; ``bbox-overlap``: matched at any
overlap; ``bbox-footprint``: with the valid Gaussians' extent as the group's box), ``kmeans``
(OpenGaussian-style k-means groups), ``sum-norm`` (sum-normalised group scores), the
bilateral filter's ``no-filter`` and ``sigma-<f>`` (spatial sigma f times the median 16-NN distance); and
each choice beyond the paper alone on top of it: ``votes`` (the masks choose between a
Gaussian's two nearest centres), ``occlusion-aware``, ``repair``, ``prior-gate`` /
``prior-soft``, ``views-<M>``, ``label-masks`` (label maps paint the detections'
instance masks where a mask detector gives them), ``refine-masks`` (and every box without
a mask made one by a promptable segmenter: the simulated refiner on simulated detections,
SAM 2 otherwise), ``count-objects`` (a sentence keeps as many objects as it names).

Each beyond-the-paper choice removed from a run that has it: ``no-votes``, ``no-occlusion``,
``no-repair``, ``no-prior``, ``no-views``, ``no-label-masks`` (boxes), ``no-count-objects``,
``no-transfer`` (view-dependent votes from the near views as they are, not carried by rank;
``transfer`` turns it on, as the defaults have it off); ``presence-<t>``: "not here" below a
dominant share of t instead of the default's; ``repair-<guard>-<value>`` (``share``, ``cross``, ``misread``,
``coherence``, ``fraction``): group repair with that guard of :class:`RepairConfig` set.
``a+b``: both, in turn (``gaussdet+prior-gate``: the defaults with the referring prior,
which they leave off).

Every variant is a :class:`RunConfig` derived from the base run's (:func:`variant_config`)
and answered by a :class:`Pipeline` on the same OUT, so shared stages are reused.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from gaussdet.config import RunConfig
from gaussdet.detect.registry import SIMULATED_DETECTORS
from gaussdet.errors import GaussDetError
from gaussdet.eval.lerf_ovs import evaluate_lerf_ovs
from gaussdet.eval.ref_lerf import evaluate_ref_lerf
from gaussdet.pipeline import Pipeline
from gaussdet.vasd.repair import RepairConfig

DEFAULT_VARIANTS = ("gaussdet", "paper", "no-sbr", "topk-20", "topk-0", "bbox", "kmeans", "occlusion-aware", "repair",
                    "sum-norm")
FILTER_VARIANTS = ("no-filter", "sigma-0.5", "sigma-2", "sigma-4")
# The synthetic benchmark's full table: the defaults, the paper, each choice beyond the
# paper alone on it, each default removed, and the two choices off by default added.
BENCHMARK_VARIANTS = ("gaussdet", "paper", "votes", "occlusion-aware", "repair", "prior-gate", "views-12",
                      "paper+views-12+transfer", "count-objects", "paper+presence-0.95", "no-votes", "no-occlusion",
                      "no-repair", "no-views", "no-count-objects", "presence-0.5", "gaussdet+prior-gate", "transfer")
PAPER_ABLATIONS = ("no-sbr", "single-label", "topk-", "bbox", "kmeans", "sum-norm", "no-filter", "sigma-", "votes",
                   "occlusion-aware", "repair", "prior-", "views-", "label-masks", "refine-masks", "count-objects",
                   "label-nms")
# Label maps from masks against boxes (a mask detector: simulated-masks, SAM 3).
# refine-masks: the boxes without masks (the sentences') refined to masks as well.
LABEL_MAP_VARIANTS = ("gaussdet", "paper", "label-masks", "gaussdet+label-masks", "refine-masks",
                      "gaussdet+refine-masks")


def variant_config(cfg: RunConfig, name: str, kmeans_k: int = 64) -> RunConfig:
    """The configuration of variant ``name`` of the run ``cfg`` (see the module docstring)."""
    if "+" in name:  # the parts in turn, e.g. paper+repair
        for part in name.split("+"):
            cfg = _one(cfg, part, kmeans_k, compose=True)
        return cfg
    return _one(cfg, name, kmeans_k, compose=False)


def _one(cfg: RunConfig, name: str, kmeans_k: int, compose: bool) -> RunConfig:
    if not compose and name.startswith(PAPER_ABLATIONS):
        cfg = cfg.paper()  # a paper ablation departs from the paper's setting
    q, v, g = cfg.query, cfg.vasd, cfg.grouping
    if name == "gaussdet":
        return cfg
    if name == "paper":
        return cfg.paper()
    if name == "no-sbr":
        return replace(cfg, vasd=replace(v, sbr=False))
    if name.startswith("topk-"):
        return replace(cfg, query=replace(q, topk=int(name[5:])))
    if name in ("bbox", "bbox-overlap", "bbox-footprint"):
        return replace(cfg, label_assignment=name, vasd=replace(v, repair=None))
    if name == "single-label":
        return replace(cfg, vasd=replace(v, label_space="single"))
    if name == "sum-norm":
        return replace(cfg, query=replace(q, score_norm="sum"))
    if name == "no-filter":
        return replace(cfg, query=replace(q, bilateral=False))
    if name.startswith("sigma-"):
        return replace(cfg, query=replace(q, sigma_spatial_scale=float(name[6:])))
    if name in ("votes", "no-votes"):
        return replace(cfg, grouping=replace(g, cluster=replace(g.cluster, vote_candidates=2 if name == "votes" else 1)))
    if name == "occlusion-aware":
        return replace(cfg, vasd=replace(v, occlusion_aware=True))
    if name == "kmeans":
        return replace(cfg, grouping=replace(g, method="kmeans", k=kmeans_k))
    if name == "repair":
        return replace(cfg, vasd=replace(v, repair=RepairConfig()))
    if name.startswith("prior-"):  # prior-gate, prior-soft
        return replace(cfg, query=replace(q, referring_prior=name[6:]))
    if name.startswith("views-"):  # views-12: view-dependent sentences from the 12 nearest views
        return replace(cfg, query=replace(q, view_neighbors=int(name[6:])))
    if name == "no-occlusion":
        return replace(cfg, vasd=replace(v, occlusion_aware=False))
    if name.startswith("repair-"):  # repair-cross-0.3: repair with one guard's value
        key, _, val = name[7:].rpartition("-")
        fields = {"share": "min_share", "cross": "max_cross", "coherence": "min_coherence", "fraction": "min_fraction",
                  "misread": "max_misread"}
        if key in fields:
            rc = replace(v.repair or RepairConfig(), **{fields[key]: float(val)})
            return replace(cfg, vasd=replace(v, repair=rc))
    if name == "no-repair":
        return replace(cfg, vasd=replace(v, repair=None))
    if name == "no-prior":
        return replace(cfg, query=replace(q, referring_prior="off"))
    if name == "no-views":
        return replace(cfg, query=replace(q, view_neighbors=0))
    if name in ("label-masks", "no-label-masks"):  # boxes: nothing refined to masks either
        d = cfg.detector if name == "label-masks" else replace(cfg.detector, refine_masks="off")
        return replace(cfg, detector=d, vasd=replace(v, label_maps="masks" if name == "label-masks" else "boxes"))
    if name in ("refine-masks", "no-refine-masks"):  # boxes refined to masks (the simulated refiner on
        refiner = "simulated" if cfg.detector.name in SIMULATED_DETECTORS else "sam2"  # simulated detections)
        return replace(cfg, detector=replace(cfg.detector, refine_masks=refiner if name == "refine-masks" else "off"),
                       vasd=replace(v, label_maps="masks") if name == "refine-masks" else v)
    if name.startswith("presence-"):  # presence-0.5: "not here" below that share instead of the default's
        return replace(cfg, query=replace(q, presence_threshold=float(name[9:])))
    if name in ("count-objects", "no-count-objects"):
        return replace(cfg, query=replace(q, count_objects=name == "count-objects"))
    if name.startswith("label-nms"):  # label-nms, label-nms-0.7: cross-label NMS at that IoU (default 0.5)
        return replace(cfg, vasd=replace(v, label_nms=float(name[10:] or 0.5)))
    if name == "transfer":
        return replace(cfg, query=replace(q, view_transfer=True))
    if name == "no-transfer":
        return replace(cfg, query=replace(q, view_transfer=False))
    raise GaussDetError(f"unknown ablation variant '{name}'")


def run_variants(pipe: Pipeline, views: list[str], out_root: str | Path, lerf_labels: str | Path | None,
                 ref_annotations: str | Path | None, variants=DEFAULT_VARIANTS, kmeans_k: int | None = None) -> dict:
    """Answer every variant's queries on ``pipe``'s OUT, render their masks at ``views``
    (camera names, or :class:`Camera` objects from anywhere) under
    ``out_root/<variant>/masks`` and score them. Returns variant -> numbers."""
    out_root = Path(out_root)
    groups = pipe.groups()
    k = kmeans_k or max(8, 2 * max(groups.num_groups(lv) for lv in groups.levels))
    report = {}
    for name in variants:
        t = time.perf_counter()
        p = Pipeline(pipe.scene, variant_config(pipe.config, name, k), pipe.store, progress=pipe.progress,
                     log=pipe.log, record=False)
        results = p.answer_queries(save_vasd=False)
        mdir = out_root / name / "masks"
        p.render_masks(results, views, mdir, overlays=False)  # the variant's own (view-dependent) answers
        entry = {"seconds": round(time.perf_counter() - t, 2)}
        if lerf_labels is not None:
            entry["lerf_ovs_miou"] = evaluate_lerf_ovs(mdir, lerf_labels)["miou"]
        if ref_annotations is not None and pipe.config.referring:
            r = evaluate_ref_lerf(mdir, ref_annotations, frames=[getattr(v, "name", v) for v in views])
            entry["ref_lerf_miou"] = r["miou"]
            entry["ref_lerf_miou_refersplat"] = r["miou_refersplat"]
        report[name] = entry
        pipe.msg.info(f"variant {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in entry.items()))
    return report
