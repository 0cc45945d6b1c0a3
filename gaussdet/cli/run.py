"""The whole pipeline: ``run`` on one scene and ``batch`` over a manifest of scenes."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from gaussdet.cli.options import (LABEL_ASSIGNMENTS, MASK_SOURCES, REFINERS, SAM_MODELS, SEGMENT_FORMATS, command,
                                  detector_config, detector_options, generate_config, generate_options, label_nms,
                                  model_views, scene_config, scene_options, seed_option, set_threads, share, split,
                                  threads_option)
from gaussdet.cli.stages import vote_candidates_option
from gaussdet.errors import GaussDetError

if TYPE_CHECKING:
    from gaussdet.batch import BatchJob
    from gaussdet.config import RunConfig


def register(sub) -> None:
    p = command(sub, "run", "the whole pipeline on a scene: masks, groups, detections, VASD, answers",
                'gaussdet run output/garden --out out/garden --mask-source sam --checkpoint sam_vit_h_4b8939.pth '
                '--detector qwen --labels "table;vase" --referring "the pot on the left"', cmd_run)
    run_options(p)

    p = command(sub, "batch", "many scenes from a JSON manifest, each one 'gaussdet run' into ROOT/<name> (resumable)",
                "gaussdet batch scenes.json --out runs/ --ray local", cmd_batch)
    p.add_argument("manifest", help='JSON list of {"name", "scene", <run options>}, or {"defaults", "scenes"}')
    p.add_argument("--out", required=True, help="ROOT: one folder per scene, summary.json and summary.md")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run the scenes as Ray tasks: 'local' starts Ray here, else a cluster address "
                        "(ray://HEAD:10001); default: one after another in this process")
    p.add_argument("--retries", type=int, default=1, help="further tries of a scene that fails")
    p.add_argument("--cpus-per-scene", type=float, default=1.0, help="Ray CPUs each CPU scene declares")


def run_options(p: argparse.ArgumentParser) -> None:
    """The options of ``gaussdet run`` (also the keys of a batch manifest's scenes)."""
    scene_options(p)
    detector_options(p)
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--masks", help="folder of <view>_s.npy")
    p.add_argument("--mask-source", choices=MASK_SOURCES, help="make the masks here")
    p.add_argument("--checkpoint", help="SAM checkpoint (--mask-source sam); SAM 2's model folder or hub name "
                   "(--mask-source sam2, default facebook/sam2.1-hiera-large)")
    p.add_argument("--model-type", default="vit_h", choices=SAM_MODELS, help="SAM model")
    p.add_argument("--groups", help="groups.npz, .npy of group ids, or a LaGa / OpenGaussian model folder")
    p.add_argument("--detections", help="COCO detections of the labels")
    p.add_argument("--referring-detections", help="COCO detections whose categories are the sentences")
    p.add_argument("--labels", required=True, help='label space "a;b;c"')
    p.add_argument("--queries", help='queries "a;b" (default: every label)')
    p.add_argument("--referring", help='referring expressions "sentence 1;sentence 2"')
    p.add_argument("--output-views", "--views", dest="views",
                   help="the cameras of the output masks and overlays, comma-separated (default: all)")
    p.add_argument("--model-views", type=model_views, default=None, metavar="N|all",
                   help="views SAM and the detector see, chosen by coverage of the opaque Gaussians (OUT/views.json); "
                        "masks and overlays are still rendered for any --output-views (default: all; a scene "
                        "without cameras: the number of views generated, 48)")
    p.add_argument("--mask-views", type=model_views, default=None, metavar="N",
                   help="views the mask source sees, the best-covering N (default: --model-views's)")
    p.add_argument("--detect-views", type=model_views, default=None, metavar="N",
                   help="views the detector sees, the best-covering N: of the same coverage order as the mask views, "
                        "so the smaller budget's views are the larger's first (default: --model-views's)")
    generate_options(p, "--view-size")
    p.add_argument("--segment-format", default="ply", choices=SEGMENT_FORMATS,
                   help="format of OUT/segments/ (compressed-ply, spz and sog open in web viewers as they are)")
    p.add_argument("--iterations", type=int, default=400, help="instance-feature training iterations")
    p.add_argument("--single-level", action="store_true", help="one 32-d level (ScanNet-style scenes)")
    p.add_argument("--grouping", default="hdbscan", choices=["hdbscan", "kmeans"])
    vote_candidates_option(p)
    p.add_argument("--no-sbr", action="store_true", help="ablation: discard background votes")
    p.add_argument("--topk", type=int, help="ablation: a single K instead of the ensemble (0 = all views)")
    p.add_argument("--assign", default="vasd", choices=LABEL_ASSIGNMENTS,
                   help="bbox: the GaussDet + bbox baseline (the groups' rendered-mask boxes matched to the "
                        "detections at IoU > 0.5); bbox-overlap: at any overlap; bbox-footprint: the valid "
                        "Gaussians' extent as the box")
    p.add_argument("--paper", action="store_true",
                   help="every choice of the paper (isolated significance, no group repair, no referring prior, one "
                        "3D answer per sentence), to reproduce its tables; the options below still override it")
    p.add_argument("--significance", choices=["occlusion-aware", "isolated"],
                   help="significance from the full-scene render or from each group alone (the paper's); "
                        "default: occlusion-aware (isolated with --paper)")
    p.add_argument("--repair", action=argparse.BooleanOptionalAction, default=None,
                   help="split groups whose Gaussians' label votes disagree (default: on; off with --paper)")
    p.add_argument("--repair-coherence", type=share,
                   help="group repair keeps a split part only when this share of its Gaussians have most of their 8 "
                        "nearest voting neighbours on its label (default: 0.6; 0: split on votes alone)")
    p.add_argument("--repair-misread", type=share,
                   help="group repair keeps a split part only when, view by view, it and the rest of its group share "
                        "a label in at most this share of the views, either way (an object misread or missed from "
                        "some viewpoints is all of it there; default: 1, off)")
    p.add_argument("--referring-prior", choices=["gate", "soft", "off"],
                   help="a sentence's groups must score for its head category (default: off: it shuts out the "
                        "object where the detector misreads its category from most views)")
    p.add_argument("--view-neighbors", type=int,
                   help="answer view-dependent sentences ('the leftmost mug') in each view from this many nearest "
                        "views (default: 12; 0 with --paper: one 3D answer)")
    p.add_argument("--view-transfer", action=argparse.BooleanOptionalAction, default=None,
                   help="carry each near view's answer to a view-dependent sentence to the view asked by its rank "
                        "among the head category's groups, left to right (default: off: it does not pay where the "
                        "detectors' errors persist across views)")
    p.add_argument("--presence-threshold", type=share,
                   help="a text is answered 'not here' when no group, at any level, scores this (its label share "
                        "over its largest share, background included; default: the measured operating point, "
                        "docs/benchmarks.md; --paper: 0.5, the selection threshold alone)")
    p.add_argument("--count-objects", action=argparse.BooleanOptionalAction, default=None,
                   help="a sentence that names one object ('the red mug') or n ('the two mugs') selects at most that "
                        "many, the connected parts of its selection with the most score; 'all the mugs' and plurals "
                        "select every one (default: off: it fails the worst-case rule on one seed of the cluttered "
                        "preset)")
    p.add_argument("--label-maps", choices=["boxes", "masks"],
                   help="what a detection paints into its view's label map: its instance mask where the detector gives "
                        "one (SAM 3, a COCO file with segmentation) or always its box (default: boxes; masks did not "
                        "pay on every seed of the simulated benchmark, docs/benchmarks.md)")
    p.add_argument("--label-nms", type=label_nms, metavar="IOU|off",
                   help="where boxes of different labels overlap by more than this IoU, a label map paints only the "
                        "higher-scoring one (a class-agnostic NMS: a detector asked for 'candle' boxes the bottle "
                        "too); images without scores (Qwen2.5-VL) are painted as they are (default: off)")
    p.add_argument("--refine-masks", default="off", choices=REFINERS,
                   help="boxes without masks (a VLM's, a box detector's) become masks: each box prompts SAM 2 or SAM "
                        "3's tracker on its image (Grounded-SAM's recipe; implies --label-maps masks); simulated: the "
                        "synthetic benchmark's instrument")
    p.add_argument("--refine-model", help="the refiner's model folder or hub name (default facebook/sam2.1-hiera-large, "
                                          "facebook/sam3)")
    p.add_argument("--score-norm", default="max", choices=["max", "sum"])
    seed_option(p)
    threads_option(p)


def run_config(args) -> RunConfig:
    """The :class:`RunConfig` of ``gaussdet run``'s arguments (explicit choices over
    ``--paper``: :meth:`RunConfig.chosen`)."""
    from gaussdet.config import MaskConfig, RunConfig
    from gaussdet.grouping.build import GroupingConfig
    from gaussdet.grouping.features import FeatureConfig
    from gaussdet.query.score import QueryConfig
    from gaussdet.vasd.stats import VASDConfig

    ks = (args.topk,) if args.topk is not None else VASDConfig().ks
    cfg = RunConfig(
        labels=tuple(split(args.labels)), queries=tuple(split(args.queries)) if args.queries else None,
        referring=tuple(split(args.referring)), views=tuple(args.views.split(",")) if args.views else None,
        scene=scene_config(args),
        masks=MaskConfig(path=args.masks, source=args.mask_source, checkpoint=args.checkpoint,
                         model_type=args.model_type),
        grouping=GroupingConfig(method=args.grouping, given=args.groups,
                                features=FeatureConfig(iterations=args.iterations, single_level=args.single_level,
                                                       seed=args.seed)),
        detector=detector_config(args, detections=args.detections, referring_detections=args.referring_detections),
        vasd=VASDConfig(sbr=not args.no_sbr, ks=ks),
        query=QueryConfig(score_norm=args.score_norm, topk=args.topk),
        label_assignment=args.assign, seed=args.seed, device=args.device, segment_format=args.segment_format,
        model_views=args.model_views, mask_views=args.mask_views, detect_views=args.detect_views,
        generated_views=generate_config(args))
    cfg = cfg.chosen(args.paper, vote_candidates=args.vote_candidates,
                     occlusion_aware=None if args.significance is None else args.significance == "occlusion-aware",
                     repair=args.repair, repair_coherence=args.repair_coherence, repair_misread=args.repair_misread,
                     referring_prior=args.referring_prior, view_neighbors=args.view_neighbors,
                     view_transfer=args.view_transfer, label_maps=args.label_maps,
                     presence_threshold=args.presence_threshold, count_objects=args.count_objects,
                     label_nms=args.label_nms)
    if args.refine_masks == "off":
        return cfg
    # refined masks are for the label maps: masks unless --label-maps says otherwise (then an error)
    return replace(cfg, detector=replace(cfg.detector, refine_masks=args.refine_masks, refine_model=args.refine_model),
                   vasd=replace(cfg.vasd, label_maps=args.label_maps or "masks"))


def cmd_run(args) -> int:
    from gaussdet.io.scene import open_scene
    from gaussdet.pipeline import Pipeline
    from gaussdet.pipeline.checks import check_sources

    cfg = run_config(args)
    check_sources(cfg)
    set_threads(args.threads)
    res = Pipeline(open_scene(cfg.scene), cfg, args.out).run()
    print(f"answered {len(res.results)} queries -> {args.out} (scores/, segments/, masks/, overlays/)")
    for q, r in res.results.items():
        print(f"  {answer_line(q, r)}")
    print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()))
    return 0


def answer_line(text: str, r) -> str:
    """One line for one answer: what it selects, or why it selects nothing."""
    return f"{text}: {r.reason}" if r.reason else f"{text}: {int(r.selected.sum())} Gaussians selected"


class _ManifestParser(argparse.ArgumentParser):
    """``gaussdet run``'s options for a manifest scene: a usage error is raised, not printed."""

    def error(self, message):
        raise GaussDetError(message)


def batch_jobs(manifest: str | Path, root: str | Path) -> list[BatchJob]:
    """The jobs of a manifest, each scene's options parsed as ``gaussdet run``'s
    (:func:`gaussdet.batch.load_jobs`)."""
    from gaussdet.batch import load_jobs

    rp = _ManifestParser(prog="gaussdet run", add_help=False, allow_abbrev=False)
    run_options(rp)
    return load_jobs(manifest, root, rp, run_config)


def cmd_batch(args) -> int:
    from gaussdet.batch import import_ray, run_batch

    jobs = batch_jobs(args.manifest, args.out)
    if args.ray:
        import_ray()  # a missing extra is one line, before any scene runs
    summary = run_batch(jobs, args.out, args.ray, retries=args.retries, cpus_per_scene=args.cpus_per_scene)
    failed = [r for r in summary["scenes"] if r["status"] == "failed"]
    for r in summary["scenes"]:
        sel = ", ".join(f"{q} {n}" for q, n in r.get("selected", {}).items())
        print(f"  {r['name']}: {r['status']} ({r.get('seconds', 0):.1f} s)" + (f"  {sel}" if sel else "")
              + (f"  {r['error']}" if r.get("error") else ""))
    for k, v in summary["mean"].items():
        print(f"  mean {k}: {v['mean']:.4f} over {v['scenes']} scenes")
    print(f"summary -> {Path(args.out) / 'summary.json'} and summary.md")
    if failed:
        print(f"gaussdet: error: {len(failed)} of {len(jobs)} scenes failed: "
              + ", ".join(r["name"] for r in failed), file=sys.stderr)
        return 2
    return 0
