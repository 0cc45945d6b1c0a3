"""The ``gaussdet`` command line: a thin layer over the package.

Every command builds its configuration once from the arguments and hands it to the
package (``open_scene``, ``Pipeline``, ...). Every user-facing error is one line on
stderr and exit status 2 (see errors.py).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from gaussdet import __version__
from gaussdet.errors import GaussDetError

if TYPE_CHECKING:
    from gaussdet.batch import BatchJob
    from gaussdet.config import DetectorConfig, RunConfig
    from gaussdet.io.scene import SceneConfig

# Parsing and --help import nothing heavy (no torch, numpy, scikit-learn or numba): each
# command imports what it uses when it runs. These two lists are the registry's and the
# synthetic presets' names; tests/test_cli_startup.py checks they stay equal.
DETECTOR_NAMES = ("grounding-dino", "owlv2", "qwen", "qwen-openai", "simulated", "yolo-world")
SYNTH_PRESETS = ("tiny", "small", "medium", "cluttered", "dense")
SEGMENT_FORMATS = ("ply", "compressed-ply", "sog", "spz")  # = gaussdet.io.splats.WRITE_FORMATS (tested)
SPLAT_FILES = ".ply, .compressed.ply, .sog, meta.json, .spz, .splat or .ksplat"
UP_CHOICES = ("auto", "x", "y", "z", "-x", "-y", "-z")  # = gaussdet.views.UP_CHOICES (tested)


class _Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown for every option that has one (not for None or off switches, nor
    where the help already says it); the examples in the epilog kept as written."""

    def _get_help_string(self, action):
        h = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in h:
            return h
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """A usage error is one line too (exit 2), like every other error."""

    def error(self, message):
        self.exit(2, f"gaussdet: error: {message} (see '{self.prog} --help')\n")


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help=f"scene folder (INRIA layout, COLMAP or transforms.json + --ply) or a splat file "
                                 f"({SPLAT_FILES})")
    p.add_argument("--iteration", type=int, help="point_cloud/iteration_N to use (default: highest)")
    p.add_argument("--images", help="image folder (default: SCENE/images)")
    p.add_argument("--ply", help=f"the Gaussians when SCENE is a COLMAP or nerfstudio dataset folder (any splat file: "
                                 f"{SPLAT_FILES})")
    p.add_argument("--cameras", help="cameras to use (cameras.json, transforms.json or a COLMAP model folder): with a "
                                     "bare splat file, or instead of the folder's own")
    p.add_argument("--drop-invalid", action="store_true", help="drop Gaussians with NaN/Inf values instead of failing")
    p.add_argument("--dataparser-transforms", help="nerfstudio dataparser_transforms.json (default: found next to the PLY)")
    p.add_argument("--gsplat-normalize", action="store_true", default=None,
                   help="the PLY is in gsplat's normalised world (automatic for ckpt_*.pt)")
    p.add_argument("--downscale", type=int, default=1, help="use images_<d> and scale the intrinsics by 1/d")


def _scene_config(args) -> SceneConfig:
    from gaussdet.io.scene import SceneConfig

    return SceneConfig(args.scene, iteration=args.iteration, images=args.images, ply=args.ply,
                       dataparser_transforms=args.dataparser_transforms, gsplat_normalize=args.gsplat_normalize,
                       downscale=args.downscale, drop_invalid=args.drop_invalid, cameras=args.cameras)


def _clean(v):
    """Numbers as people read them: floats rounded, no None."""
    if isinstance(v, float):
        return float(f"{v:.4g}")
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


# ---------------------------------------------------------------------------------------
def cmd_info(args) -> int:
    from gaussdet.io.info import scene_info
    from gaussdet.io.scene import open_scene

    scene = open_scene(_scene_config(args))
    info = scene_info(scene)
    names = [c.name for c in scene.cameras]
    info["cameras"] = names[:5] + (["..."] if len(names) > 5 else [])
    warnings = []
    if scene.cameras and not args.no_check:
        from gaussdet.render.alignment import alignment_check  # the renderer: only with cameras

        chk = alignment_check(scene)
        warnings = chk.pop("warnings")
        info["alignment"] = _clean(chk)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    framing = None
    if not scene.cameras:  # what 'gaussdet run' would generate
        from gaussdet.views.generate import GenerateConfig, frame_scene

        gcfg, g = GenerateConfig(), scene.gaussians
        framing = frame_scene(g.means, g.opacities, gcfg, g.scales)
    if args.json:
        if framing is not None:
            info["generated_views"] = {"count": gcfg.count, **framing.to_json()}
        print(json.dumps(info))
        return 0
    for k, v in _clean(info).items():
        if v is None or v == []:
            continue
        if isinstance(v, list):
            v = ", ".join(map(str, v))
        elif isinstance(v, dict):
            v = ", ".join(f"{a} {b}" for a, b in v.items())
        print(f"{k:>18}: {v}")
    if framing is not None:
        from gaussdet.views.generate import describe

        print(f"{'generated views':>18}: {describe(framing, gcfg)}")
        verdict = (f"Gaussians only: 'gaussdet run' generates {gcfg.count} views into OUT/views/ ('gaussdet views "
                   f"SCENE --out V' makes them alone; or give --cameras FILE)")
    elif warnings:
        verdict = "check the warnings above before running GaussDet"
    else:
        verdict = "ready for 'gaussdet run'" if args.no_check or "alignment" in info else "ready"
    print(f"{'verdict':>18}: {verdict}")
    return 0


def _generate_config(args, count=None):
    from gaussdet.views.generate import GenerateConfig

    d = GenerateConfig()
    return GenerateConfig(count=count if count is not None else d.count,
                          size=tuple(args.view_size) if args.view_size else d.size,
                          fov=args.fov if args.fov is not None else d.fov, up=args.up or d.up)


def cmd_views(args) -> int:
    from gaussdet.io.scene import open_scene
    from gaussdet.views.generate import generate_views

    cfg = _generate_config(args, args.count)
    scene = open_scene(_scene_config(args))
    if scene.cameras:
        print(f"note: {args.scene} has {len(scene.cameras)} cameras of its own; generating views from its Gaussians "
              f"anyway")
    _threads(args.threads)
    gv = generate_views(scene.gaussians, cfg, args.out, progress=True)
    cov, fr = gv.selection.coverage, gv.framing
    kept = ", ".join(f"{n} {f}" for f, n in gv.selection.generated["kept_families"].items())
    print(f"wrote {len(gv.cameras)} views ({kept}) of {len(gv.selection.candidates)} candidates -> {args.out} "
          f"(cameras.json, images/, views.json)")
    print(f"  up {fr['up']} ({fr['up_rule']}); opaque Gaussians seen in >= 1 / >= 3 views: "
          f"{cov['chosen_seen_ge1']:.1%} / {cov['chosen_seen_ge3']:.1%} (all candidates: "
          f"{cov['candidates_seen_ge1']:.1%} / {cov['candidates_seen_ge3']:.1%})")
    ply = f" --ply {args.scene}" if Path(args.scene).is_file() else ""
    print(f"next: gaussdet run {args.out}{ply} --out OUT --labels ...")
    return 0


def _bounded(convert, expected: str, ok, bound: str):
    """An argparse type: ``convert(v)`` where ``ok`` holds, else one usage line
    (``bound`` formatted with the value as given, ``v``, and as read, ``x``)."""

    def parse(v: str):
        try:
            x = convert(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got '{v}'") from None
        if not ok(x):
            raise argparse.ArgumentTypeError(bound.format(v=v, x=x))
        return x

    return parse


_view_size = _bounded(int, "a number of pixels", lambda n: 16 <= n <= 8192,
                      "image sides must be in 16..8192 pixels, got {x}")
_fov = _bounded(float, "degrees", lambda f: 10.0 <= f <= 150.0, "the field of view must be in 10..150 degrees, got {v}")
_share = _bounded(float, "a share from 0 to 1", lambda f: 0.0 <= f <= 1.0, "the share must be in 0..1, got {v}")
_count = _bounded(int, "a number of views", lambda n: n >= 1, "the number of views must be >= 1, got {x}")
_model_count = _bounded(int, "a number of views or 'all'", lambda n: n >= 1,
                        "the number of model views must be >= 1, got {x}")


def _generate_opts(p, size_flag: str) -> None:
    p.add_argument(size_flag, dest="view_size", type=_view_size, nargs=2, metavar=("W", "H"),
                   help="size of the generated images (default: 640 480)")
    p.add_argument("--fov", type=_fov, help="horizontal field of view of the generated views, degrees (default: 60)")
    p.add_argument("--up", choices=UP_CHOICES, help="the scene's up axis for the generated views (default: auto, "
                                                    "the flattest direction; see gaussdet.views.generate)")


def cmd_render(args) -> int:
    import torch

    from gaussdet.io.scene import open_scene
    from gaussdet.render.view import render_view, scene_tensors, to_uint8
    from gaussdet.utils.atomic import save_png

    scene = open_scene(_scene_config(args))
    if not scene.cameras:
        raise GaussDetError("scene has no cameras", args.scene)
    cam = scene.camera(args.camera)
    if args.scale != 1.0:
        cam = cam.scaled(args.scale)
    out = render_view(scene_tensors(scene.gaussians), cam, background=tuple(args.background), render_depth=args.depth)
    path = Path(args.out)
    if args.alpha:
        save_png(path, to_uint8(out.alphas))
    elif args.depth:
        d = out.depths / out.alphas.clamp_min(1e-6)
        valid = out.alphas > 0.5
        lo, hi = (float(d[valid].min()), float(d[valid].max())) if bool(valid.any()) else (0.0, 1.0)
        save_png(path, to_uint8(torch.where(valid, 1 - (d - lo) / max(hi - lo, 1e-6), torch.zeros_like(d))))
    else:
        save_png(path, to_uint8(out.colors))
    print(f"wrote {path} ({cam.width}x{cam.height}, camera {cam.name})")
    return 0


def cmd_synth(args) -> int:
    from gaussdet.synth.scene import PRESETS, make_scene
    from gaussdet.synth.write import write_scene

    if args.preset not in PRESETS:
        raise GaussDetError(f"unknown preset '{args.preset}' (choose from {', '.join(PRESETS)})")
    scene = make_scene(args.preset, args.seed)
    write_scene(scene, args.out)
    print(f"wrote synthetic scene '{args.preset}' (seed {args.seed}): {len(scene.gaussians)} Gaussians, "
          f"{len(scene.objects)} objects, {len(scene.cameras)} views -> {args.out}")
    return 0


def cmd_eval(args) -> int:
    from gaussdet import eval as ev

    if args.benchmark == "lerf-ovs":
        res = ev.evaluate_lerf_ovs(args.pred, args.labels, args.scores)
        rows = [(it.get("scene", ""), it["frame"], it["query"], it["iou"]) for it in res["items"]]
        head = ("scene", "frame", "query", "IoU")
        summary = f"mIoU {res['miou']:.4f}  Acc@0.25 {res['acc@0.25']:.4f}  Acc@0.5 {res['acc@0.5']:.4f}"
        if "localization_accuracy" in res:
            summary += f"  localization {res['localization_accuracy']:.4f}"
    elif args.benchmark == "ref-lerf":
        frames = args.frames.split(",") if args.frames else None
        res = ev.evaluate_ref_lerf(args.pred, args.annotations, frames)
        rows = [(it.get("scene", ""), it["frame"], it["sentence"], it["iou"]) for it in res["items"]]
        head = ("scene", "frame", "sentence", "IoU")
        summary = f"mIoU {res['miou']:.4f}  (ReferSplat-compatible, last sentence per object: {res['miou_refersplat']:.4f})"
    else:
        res = ev.evaluate_scannet(args.pred, args.gt, args.classes, args.opacity_from)
        rows = [("", k, v["points"], v["iou"], v["acc"]) for k, v in res["items"].items()]
        head = ("", "class", "points", "IoU", "Acc")
        summary = f"mIoU {res['miou']:.4f}  mAcc {res['macc']:.4f}"
    if args.json:
        print(json.dumps(res))
        return 0
    print("  ".join(h for h, x in zip(head, rows[0] if rows else head) if h and x != ""))
    for r in rows:
        print("  ".join(f"{x:.4f}" if isinstance(x, float) else str(x) for x in r if x != ""))
    for prob in res.get("problems", [])[:20]:
        print(f"warning: {prob}", file=sys.stderr)
    print(summary)
    return 0


def _split(s: str | None) -> list[str]:
    return [x.strip() for x in s.split(";") if x.strip()] if s else []


def _prompts(args) -> list[str]:
    if getattr(args, "prompts_file", None):
        p = Path(args.prompts_file)
        if not p.is_file():
            raise GaussDetError("prompts file not found", p)
        try:
            return [ln.strip() for ln in p.read_text(encoding="utf-8-sig").splitlines() if ln.strip()]
        except UnicodeDecodeError:
            raise GaussDetError("prompts file is not UTF-8 text", p) from None
    return _split(args.prompts)


def cmd_masks(args) -> int:
    from gaussdet.config import MaskConfig
    from gaussdet.io.scene import open_scene
    from gaussdet.masks import load_masks
    from gaussdet.masks.importer import import_language_features
    from gaussdet.pipeline import check_mask_source, write_masks

    scene = open_scene(_scene_config(args))
    out = Path(args.out)
    if args.import_dir:
        n = import_language_features(args.import_dir, out, scene.cameras)
        load_masks(out, scene.cameras, max_side=None)  # validates every file
        print(f"imported {n} mask files from {args.import_dir} -> {out}")
        return 0
    cfg = MaskConfig(source=args.source, checkpoint=args.checkpoint, model_type=args.model_type, device=args.device)
    if args.ray:
        from gaussdet.distributed import write_masks_ray

        check_mask_source(scene, cfg)
        write_masks_ray(scene, cfg, out, args.ray, workers=args.workers, cpus=args.cpus_per_worker)
    else:
        write_masks(scene, cfg, out)
    print(f"wrote masks for {len(scene.cameras)} views -> {out}")
    return 0


def cmd_group(args) -> int:
    from dataclasses import asdict

    from gaussdet.grouping import importers
    from gaussdet.grouping.build import GroupingConfig, build_groups, write_group_ply
    from gaussdet.grouping.cluster import ClusterConfig
    from gaussdet.grouping.features import FeatureConfig
    from gaussdet.grouping.groups import save_groups
    from gaussdet.io.scene import open_scene
    from gaussdet.store import Fingerprints, array_digest, digest

    scene = open_scene(_scene_config(args))
    out = Path(args.out)
    n = len(scene.gaussians)
    if args.import_laga or args.import_opengaussian or args.import_npy:
        if args.import_laga:
            g = importers.import_laga(args.import_laga, n)
        elif args.import_opengaussian:
            g = importers.import_opengaussian(args.import_opengaussian, n)
        else:
            g = importers.import_npy(args.import_npy, n)
    else:
        if not args.masks:
            raise GaussDetError("give --masks DIR (or --import-laga / --import-opengaussian / --import-npy)")
        cfg = GroupingConfig(method=args.method, k=args.k, mask_side=args.mask_side,
                             features=FeatureConfig(iterations=args.iterations, single_level=args.single_level,
                                                    seed=args.seed),
                             cluster=ClusterConfig(group_assignment=args.assignment,
                                                   **({} if args.vote_candidates is None else
                                                      {"vote_candidates": args.vote_candidates})))
        fp = Fingerprints(out / ".gaussdet" / "fingerprints.json")
        gs = scene.gaussians
        key = digest([array_digest(gs.means, gs.log_scales, gs.quats_raw, gs.opacity_logits),
                      fp.folder(args.masks, "*.npy"), asdict(cfg.features), cfg.mask_side])
        g, tm = build_groups(scene, args.masks, cfg, (out / "features.npz", key))
        print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in tm.items()))
    save_groups(out / "groups.npz", g)
    if args.group_ply:
        for lv, ids in g.levels.items():
            write_group_ply(out / f"groups_{lv}.ply", scene.gaussians, ids)
    print(f"wrote {out / 'groups.npz'}: " + ", ".join(f"level {k}: {g.num_groups(k)} groups" for k in g.levels))
    return 0


def _detector_config(args, **files) -> DetectorConfig:
    from gaussdet.config import DetectorConfig

    device = None if args.device in (None, "auto") else args.device  # the model's device follows the run's
    return DetectorConfig(name=args.detector, model=args.model, endpoint=args.endpoint, api_key=args.api_key,
                          threshold=args.threshold, text_threshold=args.text_threshold, nms_iou=args.nms_iou,
                          device=device, concurrency=args.concurrency, max_new_tokens=args.max_new_tokens,
                          timeout=args.timeout, retries=args.retries, batch_size=args.batch_size, **files)


def cmd_detect(args) -> int:
    from gaussdet.detect import detect_scene
    from gaussdet.detect.base import dropped_reasons, request_bound_line
    from gaussdet.io.detections import write_coco
    from gaussdet.io.scene import open_scene
    from gaussdet.labelmap import build_label_map, label_map_image
    from gaussdet.pipeline import build_detector, resolve_device
    from gaussdet.utils.atomic import save_png

    prompts = _prompts(args)
    if not prompts:
        raise GaussDetError("no prompts (give --prompts \"a;b;c\" or --prompts-file)")
    if not args.detector:
        raise GaussDetError(f"give --detector ({', '.join(DETECTOR_NAMES)})")
    resolve_device(args.device)  # a missing CUDA device is one line, before any model loads
    dcfg = _detector_config(args)
    scene = open_scene(_scene_config(args))
    cache = Path(args.cache) if args.cache else Path(args.out).with_suffix("").parent / ".gaussdet_detect_cache"
    if args.ray:  # the models load on the workers, not here
        from gaussdet.distributed import detect_scene_ray

        if dcfg.name != "simulated":
            scene.check_images()
        det = detect_scene_ray(scene, dcfg, prompts, cache, args.ray, workers=args.workers,
                               cpus=args.cpus_per_worker, seed=args.seed, batch_size=args.batch_size)
        if det.info.get("simulated"):
            print("SIMULATED detector from the synthetic ground truth (a measuring instrument, not a model)")
    else:
        det_obj = build_detector(dcfg, scene, args.seed)
        det_obj.check_prompts(prompts)
        if det_obj.simulated:
            print("SIMULATED detector from the synthetic ground truth (a measuring instrument, not a model)")
        else:
            scene.check_images()
        bound = request_bound_line(det_obj, len(scene.cameras), prompts)
        if bound:
            print(bound, flush=True)
        det = detect_scene(scene, det_obj, prompts, cache, batch_size=args.batch_size)
    write_coco(args.out, det)
    n = sum(len(d) for d in det.images.values())
    dropped = det.info.get("dropped", {})
    why = f" ({dropped_reasons(dropped)})" if dropped else ""
    print(f"wrote {n} detections on {len(det.images)} images -> {args.out} "
          f"({det.info.get('dropped_boxes', 0)} bad boxes dropped{why})")
    if args.label_maps:
        for cam in scene.cameras:
            lm = build_label_map(det.images[cam.name], cam.width, cam.height)
            img = scene.load_image(cam) if scene.images_dir else None
            save_png(Path(args.label_maps) / f"{cam.name}.png", label_map_image(lm, prompts, img))
        print(f"wrote label-map images -> {args.label_maps}")
    return 0


def run_config(args) -> RunConfig:
    """The :class:`RunConfig` of ``gaussdet run``'s arguments."""
    from dataclasses import replace

    from gaussdet.config import MaskConfig, RunConfig
    from gaussdet.grouping.build import GroupingConfig
    from gaussdet.grouping.features import FeatureConfig
    from gaussdet.query.score import QueryConfig
    from gaussdet.vasd.repair import RepairConfig
    from gaussdet.vasd.stats import VASDConfig

    labels = _split(args.labels)
    ks = (args.topk,) if args.topk is not None else VASDConfig().ks
    cfg = RunConfig(
        labels=tuple(labels), queries=tuple(_split(args.queries)) if args.queries else None,
        referring=tuple(_split(args.referring)), views=tuple(args.views.split(",")) if args.views else None,
        scene=_scene_config(args),
        masks=MaskConfig(path=args.masks, source=args.mask_source, checkpoint=args.checkpoint,
                         model_type=args.model_type),
        grouping=GroupingConfig(method=args.grouping, given=args.groups,
                                features=FeatureConfig(iterations=args.iterations, single_level=args.single_level,
                                                       seed=args.seed)),
        detector=_detector_config(args, detections=args.detections, referring_detections=args.referring_detections),
        vasd=VASDConfig(sbr=not args.no_sbr, ks=ks),
        query=QueryConfig(score_norm=args.score_norm, topk=args.topk),
        label_assignment=args.assign, seed=args.seed, device=args.device, segment_format=args.segment_format,
        model_views=args.model_views, generated_views=_generate_config(args))
    if args.paper:
        cfg = cfg.paper()
    v, q = cfg.vasd, cfg.query  # explicit choices win over the preset
    if args.vote_candidates is not None:
        g = cfg.grouping
        cfg = replace(cfg, grouping=replace(g, cluster=replace(g.cluster, vote_candidates=args.vote_candidates)))
    if args.significance is not None:
        v = replace(v, occlusion_aware=args.significance == "occlusion-aware")
    if args.repair is not None:
        v = replace(v, repair=RepairConfig() if args.repair else None)
    if args.repair_coherence is not None and v.repair is not None:
        v = replace(v, repair=replace(v.repair, min_coherence=args.repair_coherence))
    if args.assign == "bbox":
        v = replace(v, repair=None)  # the bbox baseline assigns whole groups
    if args.referring_prior is not None:
        q = replace(q, referring_prior=args.referring_prior)
    if args.view_neighbors is not None:
        q = replace(q, view_neighbors=args.view_neighbors)
    if args.view_transfer is not None:
        q = replace(q, view_transfer=args.view_transfer)
    return replace(cfg, vasd=v, query=q)


def _model_views(v: str) -> int | None:
    """``--model-views``: a count >= 1, or ``all``."""
    return None if v.strip().lower() == "all" else _model_count(v)


def cmd_run(args) -> int:
    from gaussdet.io.scene import open_scene
    from gaussdet.pipeline import Pipeline

    cfg = run_config(args)
    _check_run(cfg)
    _threads(args.threads)
    res = Pipeline(open_scene(cfg.scene), cfg, args.out).run()
    print(f"answered {len(res.results)} queries -> {args.out} (scores/, segments/, masks/, overlays/)")
    for q, r in res.results.items():
        print(f"  {q}: {int(r.selected.sum())} Gaussians selected")
    print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()))
    return 0


class _ManifestParser(argparse.ArgumentParser):
    """``gaussdet run``'s options for a manifest scene: a usage error is raised, not printed."""

    def error(self, message):
        raise GaussDetError(message)


def _threads(n: int | None) -> None:
    from gaussdet.utils.threads import set_threads

    if n is not None and n < 1:
        raise GaussDetError(f"--threads must be >= 1, got {n}")
    set_threads(n)


def _check_run(cfg: RunConfig) -> None:
    if not cfg.masks.path and not cfg.masks.source and not cfg.grouping.given:
        raise GaussDetError("give --masks DIR, --mask-source sam|classical|simulated, or --groups FILE")


def batch_jobs(manifest: str | Path, root: str | Path) -> list[BatchJob]:
    """The jobs of a manifest: each scene's options parsed exactly as ``gaussdet run``'s
    (an unknown key or a bad value is one line naming the manifest and the scene)."""
    from gaussdet.batch import BatchJob, load_manifest

    rp = _ManifestParser(prog="gaussdet run", add_help=False, allow_abbrev=False)
    _run_options(rp)
    known = {o[2:].replace("-", "_") for a in rp._actions for o in a.option_strings}
    jobs = []
    for s in load_manifest(manifest):
        bad = sorted(set(s.options) - known - {"scene"})
        if bad:
            raise GaussDetError(f"scene '{s.name}': '{bad[0]}' is not an option of gaussdet run", manifest)
        try:
            ns = rp.parse_args(s.run_argv(Path(root) / s.name)[1:])
            cfg = run_config(ns)
            _check_run(cfg)
            if ns.threads is not None and ns.threads < 1:
                raise GaussDetError(f"threads must be >= 1, got {ns.threads}")
        except GaussDetError as e:
            raise GaussDetError(f"scene '{s.name}': {e}", manifest) from None
        jobs.append(BatchJob(s, cfg, ns.threads))
    return jobs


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


def cmd_query(args) -> int:
    from gaussdet.pipeline import Pipeline

    if args.remove and (not args.out_file or len(args.text) != 1):
        raise GaussDetError("--remove takes one query and --out FILE (the scene without that selection)")
    if args.out_file and not args.remove:
        raise GaussDetError("--out FILE is the output of --remove")
    if args.masks_out and not args.cameras:
        raise GaussDetError("--masks-out is the folder of --cameras' masks")
    if args.remove:
        from gaussdet.io.splats import format_for_path

        format_for_path(args.out_file)  # refuse a name without a format before any work

    pipe = Pipeline.open(args.out, query_overrides={"select_threshold": args.threshold} if args.threshold is not None
                         else None, device=args.device)
    results = {}
    for text in args.text:
        t = time.perf_counter()
        r = pipe.answer(text)
        dt = time.perf_counter() - t
        results[text] = r
        pipe.store.save_scores(text, r.scores)
        print(f"{text}: {int(r.selected.sum())} Gaussians selected ({dt * 1000:.0f} ms)")
    if args.segments:
        fmt = args.segment_format or pipe.config.segment_format
        for q, r in results.items():
            pipe.store.save_segment(q, pipe.scene.gaussians.subset(r.selected), fmt)
    if args.remove:
        from gaussdet.io.splats import write_gaussians

        r = results[args.text[0]]
        path = write_gaussians(args.out_file, pipe.scene.gaussians.subset(~r.selected))
        print(f"wrote {len(pipe.scene.gaussians) - int(r.selected.sum())} Gaussians (without '{args.text[0]}') -> {path}")
    if args.cameras:
        cams = pipe.cameras_from(args.cameras, None if args.views in (None, "all") else args.views.split(","))
        root = Path(args.masks_out) if args.masks_out else None
        pipe.render_masks(results, cams, root)
        print(f"masks at {len(cams)} cameras of {args.cameras} -> {root or pipe.store.out / 'masks'}")
    elif args.views:
        views = [c.name for c in pipe.scene.cameras] if args.views == "all" else args.views.split(",")
        pipe.render_masks(results, views)
    return 0


def cmd_view(args) -> int:
    from gaussdet.viewer import GaussDetViewer  # viser is an optional extra

    GaussDetViewer(args.out, host=args.host, port=args.port, max_splats=args.max_splats,
                   device=args.device).serve_forever()
    return 0


def cmd_demo(args) -> int:
    from gaussdet.demo import run_demo

    run_demo(args.out, preset=args.preset, seed=args.seed)
    return 0


# ---------------------------------------------------------------------------------------
def _det_opts(p):
    p.add_argument("--detector", choices=DETECTOR_NAMES, help="the 2D detector backend")
    p.add_argument("--model", help="weights: a local path or a hub name (default: the backend's)")
    p.add_argument("--endpoint", help="OpenAI-compatible server URL (qwen-openai)")
    p.add_argument("--api-key", help="bearer token for --endpoint (or $GAUSSDET_API_KEY; never saved)")
    p.add_argument("--threshold", type=float, help="score threshold (default: the backend's)")
    p.add_argument("--text-threshold", type=float, help="Grounding DINO text threshold (default: 0.25)")
    p.add_argument("--nms-iou", type=float, help="class-wise NMS IoU (default: the backend's)")
    p.add_argument("--device", default="auto",
                   help="where to compute: auto (CUDA when present), cpu or cuda[:N]; the detector model too")
    p.add_argument("--concurrency", type=int, help="qwen-openai: requests in flight (default: 8)")
    p.add_argument("--max-new-tokens", type=int, help="Qwen2.5-VL reply length (default: 512)")
    p.add_argument("--timeout", type=float, default=60.0, help="qwen-openai: seconds per request")
    p.add_argument("--retries", type=int, default=2,
                   help="qwen-openai: further tries on connection errors, 429 and 5xx (with backoff)")
    p.add_argument("--batch-size", type=int, help="images handed to the detector at once (default: the backend's)")


def _run_options(p: argparse.ArgumentParser) -> None:
    """The options of ``gaussdet run`` (also the keys of a batch manifest's scenes)."""
    _scene_args(p)
    _det_opts(p)
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--masks", help="folder of <view>_s.npy")
    p.add_argument("--mask-source", choices=["sam", "classical", "simulated"], help="make the masks here")
    p.add_argument("--checkpoint", help="SAM checkpoint (with --mask-source sam)")
    p.add_argument("--model-type", default="vit_h", choices=["vit_h", "vit_l", "vit_b"], help="SAM model")
    p.add_argument("--groups", help="groups.npz, .npy of group ids, or a LaGa / OpenGaussian model folder")
    p.add_argument("--detections", help="COCO detections of the labels")
    p.add_argument("--referring-detections", help="COCO detections whose categories are the sentences")
    p.add_argument("--labels", required=True, help='label space "a;b;c"')
    p.add_argument("--queries", help='queries "a;b" (default: every label)')
    p.add_argument("--referring", help='referring expressions "sentence 1;sentence 2"')
    p.add_argument("--views", help="views for the mask PNGs, comma-separated (default: all)")
    p.add_argument("--model-views", type=_model_views, default=None, metavar="N|all",
                   help="views SAM and the detector see, chosen by coverage of the opaque Gaussians (OUT/views.json); "
                        "masks and overlays are still rendered for any --views (default: all; a scene without "
                        "cameras: the number of views generated, 48)")
    _generate_opts(p, "--view-size")
    p.add_argument("--segment-format", default="ply", choices=SEGMENT_FORMATS,
                   help="format of OUT/segments/ (compressed-ply, spz and sog open in web viewers as they are)")
    p.add_argument("--iterations", type=int, default=400, help="instance-feature training iterations")
    p.add_argument("--single-level", action="store_true", help="one 32-d level (ScanNet-style scenes)")
    p.add_argument("--grouping", default="hdbscan", choices=["hdbscan", "kmeans"])
    p.add_argument("--vote-candidates", type=int,
                   help="a Gaussian's nearest cluster centres its masks choose between (default: 2; 1 with --paper: "
                        "the nearest centre, LaGa's rule)")
    p.add_argument("--no-sbr", action="store_true", help="ablation: discard background votes")
    p.add_argument("--topk", type=int, help="ablation: a single K instead of the ensemble (0 = all views)")
    p.add_argument("--assign", default="vasd", choices=["vasd", "bbox"], help="bbox: the GaussDet + bbox baseline")
    p.add_argument("--paper", action="store_true",
                   help="every choice of the paper (isolated significance, no group repair, no referring prior, one "
                        "3D answer per sentence), to reproduce its tables; the options below still override it")
    p.add_argument("--significance", choices=["occlusion-aware", "isolated"],
                   help="significance from the full-scene render or from each group alone (the paper's); "
                        "default: occlusion-aware (isolated with --paper)")
    p.add_argument("--repair", action=argparse.BooleanOptionalAction, default=None,
                   help="split groups whose Gaussians' label votes disagree (default: on; off with --paper)")
    p.add_argument("--repair-coherence", type=_share,
                   help="group repair keeps a split part only when this share of its Gaussians have most of their 8 "
                        "nearest voting neighbours on its label (default: 0.6; 0: split on votes alone)")
    p.add_argument("--referring-prior", choices=["gate", "soft", "off"],
                   help="a sentence's groups must score for its head category (default: gate; off with --paper)")
    p.add_argument("--view-neighbors", type=int,
                   help="answer view-dependent sentences ('the leftmost mug') in each view from this many nearest "
                        "views (default: 12; 0 with --paper: one 3D answer)")
    p.add_argument("--view-transfer", action=argparse.BooleanOptionalAction, default=None,
                   help="carry each near view's answer to a view-dependent sentence to the view asked by its rank "
                        "among the head category's groups, left to right (default: on; off with --paper)")
    p.add_argument("--score-norm", default="max", choices=["max", "sum"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="CPU threads (default: one per core); the same inputs, seed and "
                                               "thread count give the same bits")


def _ray_opts(p):
    p.add_argument("--ray", metavar="ADDRESS", help="spread the images over a Ray actor pool: 'local' starts Ray "
                                                    "here, else a cluster address (ray://HEAD:10001)")
    p.add_argument("--workers", type=int, default=2, help="with --ray: actors, each loading the model once")
    p.add_argument("--cpus-per-worker", type=float, default=1.0,
                   help="with --ray: CPUs each actor declares (a CUDA --device declares one GPU instead)")


def _sub(sub, name, help, example, **kw):
    return sub.add_parser(name, help=help, description=help, epilog=f"example:\n  {example}", formatter_class=_Help,
                          **kw)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="gaussdet", description=__doc__.splitlines()[0], formatter_class=_Help,
                                 epilog="start with:\n  gaussdet demo\n  gaussdet info output/garden")
    ap.add_argument("--version", action="version", version=f"gaussdet {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = _sub(sub, "info", "what a scene folder or PLY holds, and whether cameras and Gaussians line up",
             "gaussdet info output/garden")
    _scene_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-check", action="store_true", help="skip the camera/Gaussian alignment check")
    p.set_defaults(func=cmd_info)

    p = _sub(sub, "render", "render one camera of a scene to PNG",
             "gaussdet render output/garden --camera DSC07956 --out view.png")
    _scene_args(p)
    p.add_argument("--camera", required=True, help="camera (image) name")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--alpha", action="store_true", help="write the alpha (coverage) map instead of RGB")
    p.add_argument("--depth", action="store_true", help="write a normalised depth map instead of RGB")
    p.add_argument("--scale", type=float, default=1.0, help="resolution factor (0.5 = half size)")
    p.add_argument("--background", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("R", "G", "B"))
    p.set_defaults(func=cmd_render)

    p = _sub(sub, "views", "cameras and images for a splat without cameras: a scene folder for 'gaussdet run'",
             "gaussdet views fused.ply --out fused_views --count 48")
    _scene_args(p)
    p.add_argument("--out", required=True, help="folder for cameras.json, images/ and views.json")
    p.add_argument("--count", type=_count, default=48, help="views to keep (what SAM and the detector will see)")
    _generate_opts(p, "--size")
    p.add_argument("--threads", type=int, help="CPU threads (default: one per core)")
    p.set_defaults(func=cmd_views)

    p = _sub(sub, "synth", "make a synthetic benchmark scene with ground truth",
             "gaussdet synth scenes/small --preset small --seed 0")
    p.add_argument("out", help="output folder")
    p.add_argument("--preset", default="small", choices=list(SYNTH_PRESETS))
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_synth)

    p = _sub(sub, "masks", "2D instance masks (LangSplat _s.npy) for every view",
             "gaussdet masks output/garden --source sam --checkpoint sam_vit_h_4b8939.pth --out masks/")
    _scene_args(p)
    p.add_argument("--out", required=True, help="output folder of <view>_s.npy")
    p.add_argument("--source", default="classical", choices=["sam", "classical", "simulated"])
    p.add_argument("--import", dest="import_dir", help="an existing language_features/ folder (LangSplat/LaGa/OpenGaussian)")
    p.add_argument("--checkpoint", help="SAM checkpoint file (sam_vit_h_4b8939.pth)")
    p.add_argument("--model-type", default="vit_h", choices=["vit_h", "vit_l", "vit_b"])
    p.add_argument("--device", default=None, help="torch device for SAM (default: cuda if available)")
    _ray_opts(p)
    p.set_defaults(func=cmd_masks)

    p = _sub(sub, "group", "instance groups (groups.npz) from masks, or imported",
             "gaussdet group output/garden --masks masks/ --out groups/")
    _scene_args(p)
    p.add_argument("--out", required=True, help="output folder (groups.npz)")
    p.add_argument("--masks", help="folder of <view>_s.npy")
    p.add_argument("--iterations", type=int, default=400, help="instance-feature training iterations")
    p.add_argument("--mask-side", type=int, default=120, help="longest side of the training mask resolution")
    p.add_argument("--single-level", action="store_true", help="one 32-d level (ScanNet-style scenes)")
    p.add_argument("--method", default="hdbscan", choices=["hdbscan", "kmeans"])
    p.add_argument("--k", type=int, default=64, help="clusters for --method kmeans")
    p.add_argument("--assignment", default="rendered", choices=["rendered", "feature"],
                   help="which Gaussian feature meets the cluster centres (feature = LaGa's)")
    p.add_argument("--vote-candidates", type=int,
                   help="a Gaussian's nearest cluster centres its masks choose between (default: 2; 1: the nearest "
                        "centre, LaGa's rule)")
    p.add_argument("--import-laga", help="LaGa model folder")
    p.add_argument("--import-opengaussian", help="OpenGaussian model folder")
    p.add_argument("--import-npy", help="a .npy of group ids")
    p.add_argument("--group-ply", dest="group_ply", action="store_true", help="also write the scene coloured by group")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_group)

    p = _sub(sub, "detect", "run a 2D detector over every view (cached, resumable)",
             'gaussdet detect output/garden --detector qwen-openai --endpoint http://localhost:8000/v1 '
             '--prompts "vase;table" --out dets.json')
    _scene_args(p)
    _det_opts(p)
    p.add_argument("--prompts", help='"a;b;c"')
    p.add_argument("--prompts-file", help="one prompt per line")
    p.add_argument("--out", required=True, help="COCO-style JSON")
    p.add_argument("--cache", help="cache folder (default: next to --out)")
    p.add_argument("--label-maps", help="also write coloured label maps over the images to this folder")
    p.add_argument("--seed", type=int, default=0)
    _ray_opts(p)
    p.set_defaults(func=cmd_detect)

    p = _sub(sub, "run", "the whole pipeline on a scene: masks, groups, detections, VASD, answers",
             'gaussdet run output/garden --out out/garden --mask-source sam --checkpoint sam_vit_h_4b8939.pth '
             '--detector qwen --labels "table;vase" --referring "the pot on the left"')
    _run_options(p)
    p.set_defaults(func=cmd_run)

    p = _sub(sub, "batch", "many scenes from a JSON manifest, each one 'gaussdet run' into ROOT/<name> (resumable)",
             "gaussdet batch scenes.json --out runs/ --ray local")
    p.add_argument("manifest", help='JSON list of {"name", "scene", <run options>}, or {"defaults", "scenes"}')
    p.add_argument("--out", required=True, help="ROOT: one folder per scene, summary.json and summary.md")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run the scenes as Ray tasks: 'local' starts Ray here, else a cluster address "
                        "(ray://HEAD:10001); default: one after another in this process")
    p.add_argument("--retries", type=int, default=1, help="further tries of a scene that fails")
    p.add_argument("--cpus-per-scene", type=float, default=1.0, help="Ray CPUs each CPU scene declares")
    p.set_defaults(func=cmd_batch)

    p = _sub(sub, "query", "ask a processed OUT folder (labels, referring sentences, new prompts)",
             'gaussdet query out/garden "vase" "the small pot" --segments --views DSC07956')
    p.add_argument("out", help="a folder processed by 'gaussdet run'")
    p.add_argument("text", nargs="+", help="queries")
    p.add_argument("--threshold", type=float, help="selection threshold on the filtered score (default: 0.5)")
    p.add_argument("--segments", action="store_true", help="write segments/<query>.<format>")
    p.add_argument("--segment-format", choices=SEGMENT_FORMATS, help="for --segments (default: the run's)")
    p.add_argument("--remove", action="store_true",
                   help="write the scene WITHOUT the selection to --out-file (one query): the 'delete the vase' edit")
    p.add_argument("--out-file", "--out", dest="out_file", metavar="FILE",
                   help="with --remove: the file to write, its format from the name (.ply, .compressed.ply, .spz, "
                        ".sog)")
    p.add_argument("--device", help="auto, cpu or cuda[:N] (default: the run's)")
    p.add_argument("--views", help="render masks for these views (comma-separated, or 'all')")
    p.add_argument("--cameras", help="render the masks at the cameras of this file (cameras.json, transforms.json or "
                                     "a COLMAP model: novel views, a bare splat's original captures) into "
                                     "--masks-out; with --views, those of its cameras (default: all)")
    p.add_argument("--masks-out", help="with --cameras: the folder of <view>/<query>.png (default: OUT/masks)")
    p.set_defaults(func=cmd_query)

    p = _sub(sub, "view", "browser viewer: type a query, see the Gaussians it selects", "gaussdet view out/garden")
    p.add_argument("out", help="a folder processed by 'gaussdet run'")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (loopback only by default)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-splats", type=int, default=1_000_000, help="subsample above this many Gaussians")
    p.add_argument("--device", help="auto, cpu or cuda[:N] (default: the run's)")
    p.set_defaults(func=cmd_view)

    p = _sub(sub, "eval", "score predictions with the LeRF-OVS, Ref-LeRF or ScanNet protocol",
             "gaussdet eval lerf-ovs --pred out/garden/masks --labels lerf_ovs/label/figurines")
    esub = p.add_subparsers(dest="benchmark", required=True)
    e = esub.add_parser("lerf-ovs", help="binary masks PRED/<frame>/<query>.png vs LeRF-OVS label files",
                        formatter_class=_Help)
    e.add_argument("--pred", required=True)
    e.add_argument("--labels", required=True, help="folder of frame_*.json (or of scene folders)")
    e.add_argument("--scores", help="score maps SCORES/<frame>/<query>.npy for localization accuracy")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)
    e = esub.add_parser("ref-lerf", help="binary masks PRED/<frame>/<sentence>.png vs Ref-LeRF annotations",
                        formatter_class=_Help)
    e.add_argument("--pred", required=True)
    e.add_argument("--annotations", required=True, help="scene folder with json/ and gt_mask/")
    e.add_argument("--frames", help="comma-separated frames to score (default: all annotated)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)
    e = esub.add_parser("scannet", help="per-point class predictions vs a ScanNet labels PLY", formatter_class=_Help)
    e.add_argument("--pred", required=True, help=".npy int array, classes 1..C in list order, 0 = none")
    e.add_argument("--gt", required=True, help="SCENE_vh_clean_2.labels.ply")
    e.add_argument("--classes", default="19", help="19, 15, 10 or a class-list file")
    e.add_argument("--opacity-from", help="Gaussian PLY: points with opacity < 0.1 are ignored")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)

    p = _sub(sub, "demo", "the whole pipeline on a built-in synthetic scene, with a report", "gaussdet demo")
    p.add_argument("--out", default="gaussdet-demo", help="output folder")
    p.add_argument("--preset", default="small", choices=list(SYNTH_PRESETS))
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from gaussdet.utils.log import cli_handler

    cli_handler()  # the package's messages on stdout, warnings prefixed, as the CLI has always shown them
    if hasattr(signal, "SIGXFSZ"):  # a file-size limit: the write fails with EFBIG and is reported
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        return int(args.func(args) or 0)
    except GaussDetError as e:
        print(f"gaussdet: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gaussdet: interrupted (finished artifacts are kept; run again to resume)", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
