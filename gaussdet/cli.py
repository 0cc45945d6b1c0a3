"""The ``gaussdet`` command line: a thin layer over the package.

Every user-facing error is one line on stderr and exit status 2 (see errors.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gaussdet.errors import GaussDetError


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="scene folder (INRIA layout, COLMAP or transforms.json + --ply) or a .ply file")
    p.add_argument("--iteration", type=int, help="point_cloud/iteration_N to use (default: highest)")
    p.add_argument("--images", help="image folder (default: SCENE/images)")
    p.add_argument("--ply", help="Gaussians PLY when SCENE is a COLMAP or nerfstudio dataset folder")
    p.add_argument("--drop-invalid", action="store_true", help="drop Gaussians with NaN/Inf values instead of failing")
    p.add_argument("--dataparser-transforms", help="nerfstudio dataparser_transforms.json (default: found next to the PLY)")
    p.add_argument("--gsplat-normalize", action="store_true", default=None,
                   help="the PLY is in gsplat's normalised world (automatic for ckpt_*.pt)")
    p.add_argument("--downscale", type=int, default=1, help="use images_<d> and scale the intrinsics by 1/d")


def _open_scene(args):
    from gaussdet.io.scene import load_scene

    scene = load_scene(args.scene, iteration=args.iteration, images=args.images, ply=args.ply,
                       drop_invalid=args.drop_invalid, dataparser_transforms=args.dataparser_transforms,
                       gsplat_normalize=args.gsplat_normalize, downscale=args.downscale)
    return scene


# ---------------------------------------------------------------------------------------
def cmd_info(args) -> int:
    from gaussdet.io.info import scene_info

    from gaussdet.io.trainers import alignment_check

    scene = _open_scene(args)
    info = scene_info(scene)
    if scene.cameras and not args.no_check:
        chk = alignment_check(scene)
        info["alignment"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in chk.items()}
        for w in chk["warnings"]:
            print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(info))
    else:
        for k, v in info.items():
            print(f"{k:>18}: {v}")
    return 0


def cmd_render(args) -> int:
    import torch

    from gaussdet.render.view import render_view, scene_tensors, to_uint8
    from gaussdet.utils.atomic import save_png

    scene = _open_scene(args)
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
        return [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
    return _split(args.prompts)


def cmd_masks(args) -> int:
    scene = _open_scene(args)
    out = Path(args.out)
    if args.import_dir:
        from gaussdet.masks import load_masks
        from gaussdet.masks.importer import import_language_features

        n = import_language_features(args.import_dir, out, scene.cameras)
        load_masks(out, scene.cameras, max_side=None)  # validates every file
        print(f"imported {n} mask files from {args.import_dir} -> {out}")
        return 0
    if args.source == "classical":
        from gaussdet.masks.classical import write_classical_masks

        scene.check_images()
        write_classical_masks(scene, out)
    elif args.source == "sam":
        from gaussdet.masks.sam import write_sam_masks

        scene.check_images()
        write_sam_masks(scene, out, checkpoint=args.checkpoint, model_type=args.model_type, device=args.device)
    elif args.source == "simulated":
        from gaussdet.synth.sources import simulated_masks

        print("simulated SAM-like masks from the synthetic ground truth (a simulation, not SAM)")
        simulated_masks(args.scene, out)
    print(f"wrote masks for {len(scene.cameras)} views -> {out}")
    return 0


def cmd_group(args) -> int:
    from gaussdet.grouping import importers
    from gaussdet.grouping.groups import save_groups

    scene = _open_scene(args)
    out = Path(args.out)
    n = len(scene.gaussians)
    if args.import_laga or args.import_opengaussian or args.import_npy:
        if args.import_laga:
            g = importers.import_laga(args.import_laga, n)
        elif args.import_opengaussian:
            g = importers.import_opengaussian(args.import_opengaussian, n)
        else:
            g = importers.import_npy(args.import_npy, n)
        save_groups(out / "groups.npz", g)
    else:
        from gaussdet.grouping.cluster import GroupConfig
        from gaussdet.grouping.features import FeatureConfig
        from gaussdet.grouping.pipeline import build_groups

        if not args.masks:
            raise GaussDetError("give --masks DIR (or --import-laga / --import-opengaussian / --import-npy)")
        g, tm = build_groups(scene, args.masks, out, FeatureConfig(iterations=args.iterations,
                             single_level=args.single_level, seed=args.seed), GroupConfig(assignment=args.assignment),
                             args.mask_side, args.method, args.k, write_ply=args.group_ply)
        print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in tm.items()))
    if args.group_ply and (args.import_laga or args.import_opengaussian or args.import_npy):
        from gaussdet.grouping.pipeline import write_group_ply

        for lv, ids in g.levels.items():
            write_group_ply(out / f"groups_{lv}.ply", scene.gaussians, ids)
    print(f"wrote {out / 'groups.npz'}: " + ", ".join(f"level {k}: {g.num_groups(k)} groups" for k in g.levels))
    return 0


def _detector_opts(args) -> dict:
    opts = {}
    for k in ("model", "endpoint", "api_key", "threshold", "text_threshold", "nms_iou", "device", "concurrency",
              "max_new_tokens"):
        v = getattr(args, k, None)
        if v is not None:
            opts[k] = v
    return opts


def cmd_detect(args) -> int:
    from gaussdet.detect import detect_scene, make_detector
    from gaussdet.io.detections import write_coco

    scene = _open_scene(args)
    prompts = _prompts(args)
    if not prompts:
        raise GaussDetError("no prompts (give --prompts \"a;b;c\" or --prompts-file)")
    opts = _detector_opts(args)
    if args.detector == "simulated":
        opts = {"scene_dir": args.scene, "seed": args.seed}
    det_obj = make_detector(args.detector, **opts)
    if det_obj.simulated:
        print("SIMULATED detector from the synthetic ground truth (a measuring instrument, not a model)")
    if not det_obj.simulated:
        scene.check_images()
    cache = Path(args.cache) if args.cache else Path(args.out).with_suffix("").parent / ".gaussdet_detect_cache"
    det = detect_scene(scene, det_obj, prompts, cache)
    write_coco(args.out, det)
    n = sum(len(d) for d in det.images.values())
    print(f"wrote {n} detections on {len(det.images)} images -> {args.out} "
          f"({det.info.get('dropped_boxes', 0)} bad boxes dropped)")
    if args.label_maps:
        from gaussdet.labelmap import build_label_map, label_map_image
        from gaussdet.utils.atomic import save_png

        for cam in scene.cameras:
            lm = build_label_map(det.images[cam.name], cam.width, cam.height)
            img = scene.load_image(cam) if scene.images_dir else None
            save_png(Path(args.label_maps) / f"{cam.name}.png", label_map_image(lm, prompts, img))
        print(f"wrote label-map images -> {args.label_maps}")
    return 0


def _run_config(args):
    from gaussdet.pipeline import RunConfig

    labels = _split(args.labels)
    vasd = {"sbr": not args.no_sbr, "occlusion_aware": args.occlusion_aware}
    if args.topk is not None:
        vasd["ks"] = [args.topk]
    query = {"score_norm": args.score_norm}
    if args.topk is not None:
        query["topk"] = args.topk
    opts = {"detector": _detector_opts(args)}
    if args.mask_source == "sam":
        opts["sam"] = {"checkpoint": args.checkpoint, "model_type": args.model_type}
    return RunConfig(
        scene=args.scene, labels=labels, dataparser_transforms=args.dataparser_transforms,
        gsplat_normalize=args.gsplat_normalize, downscale=args.downscale, queries=_split(args.queries) if args.queries else list(labels),
        referring=_split(args.referring), images=args.images, iteration=args.iteration, ply=args.ply,
        masks=args.masks, mask_source=args.mask_source, groups=args.groups, grouping=args.grouping,
        single_level=args.single_level, group_iterations=args.iterations, detector=args.detector,
        detector_options=opts, detections=args.detections, referring_detections=args.referring_detections,
        views=args.views.split(",") if args.views else None, vasd=vasd, query=query, assign=args.assign,
        seed=args.seed)


def cmd_run(args) -> int:
    from gaussdet.pipeline import Pipeline

    cfg = _run_config(args)
    if not cfg.masks and not cfg.mask_source and not cfg.groups:
        raise GaussDetError("give --masks DIR, --mask-source sam|classical|simulated, or --groups FILE")
    res = Pipeline(cfg, args.out).run()
    n = len(res["results"])
    print(f"answered {n} queries -> {args.out} (scores/, segments/, masks/, overlays/)")
    for q, r in res["results"].items():
        print(f"  {q}: {int(r.selected.sum())} Gaussians selected")
    print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in res["timings"].items()))
    return 0


def cmd_query(args) -> int:
    import time

    from gaussdet.eval.common import query_filename
    from gaussdet.query.engine import QueryEngine
    from gaussdet.utils.atomic import save_npy

    eng = QueryEngine(args.out, {"select_threshold": args.threshold} if args.threshold is not None else None)
    results = {}
    for text in args.text:
        t = time.perf_counter()
        r = eng.answer(text)
        dt = time.perf_counter() - t
        results[text] = r
        save_npy(Path(args.out) / "scores" / f"{query_filename(text)}.npy", r.scores)
        print(f"{text}: {int(r.selected.sum())} Gaussians selected ({dt * 1000:.0f} ms)")
    if args.segments or args.views:
        pipe = eng.pipeline()
        if args.segments:
            from gaussdet.io.gaussians import write_ply

            for q, r in results.items():
                write_ply(Path(args.out) / "segments" / f"{query_filename(q)}.ply", pipe.scene.gaussians.subset(r.selected))
        if args.views:
            from gaussdet.pipeline import render_query_masks

            views = [c.name for c in pipe.scene.cameras] if args.views == "all" else args.views.split(",")
            render_query_masks(pipe, results, views, Path(args.out) / "masks", Path(args.out) / "overlays")
    return 0


def cmd_view(args) -> int:
    from gaussdet.viewer import GaussDetViewer

    GaussDetViewer(args.out, host=args.host, port=args.port, max_splats=args.max_splats).serve_forever()
    return 0


def cmd_demo(args) -> int:
    from gaussdet.demo import run_demo

    run_demo(args.out, preset=args.preset, seed=args.seed)
    return 0


# ---------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gaussdet", description=__doc__.splitlines()[0])
    ap.add_argument("--version", action="version", version=f"gaussdet {__import__('gaussdet').__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="what a scene folder or PLY holds")
    _scene_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-check", action="store_true", help="skip the camera/Gaussian alignment check")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("render", help="render one camera of a scene to PNG")
    _scene_args(p)
    p.add_argument("--camera", required=True, help="camera (image) name")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--alpha", action="store_true", help="write the alpha (coverage) map instead of RGB")
    p.add_argument("--depth", action="store_true", help="write a normalised depth map instead of RGB")
    p.add_argument("--scale", type=float, default=1.0, help="resolution factor (0.5 = half size)")
    p.add_argument("--background", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("R", "G", "B"))
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("synth", help="make a synthetic benchmark scene with ground truth")
    p.add_argument("out", help="output folder")
    p.add_argument("--preset", default="small", help="tiny | small (default) | medium | cluttered")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("masks", help="2D instance masks (_s.npy) for every view")
    _scene_args(p)
    p.add_argument("--out", required=True)
    p.add_argument("--source", default="classical", choices=["sam", "classical", "simulated"])
    p.add_argument("--import", dest="import_dir", help="an existing language_features/ folder (LangSplat/LaGa/OpenGaussian)")
    p.add_argument("--checkpoint", help="SAM checkpoint file (sam_vit_h_4b8939.pth)")
    p.add_argument("--model-type", default="vit_h")
    p.add_argument("--device", default=None)
    p.set_defaults(func=cmd_masks)

    p = sub.add_parser("group", help="instance groups (groups.npz) from masks, or imported")
    _scene_args(p)
    p.add_argument("--out", required=True, help="output folder (groups.npz)")
    p.add_argument("--masks", help="folder of <view>_s.npy")
    p.add_argument("--iterations", type=int, default=400)
    p.add_argument("--mask-side", type=int, default=120, help="longest side of the training mask resolution")
    p.add_argument("--single-level", action="store_true", help="one 32-d level (ScanNet-style scenes)")
    p.add_argument("--method", default="hdbscan", choices=["hdbscan", "kmeans"])
    p.add_argument("--k", type=int, default=64, help="clusters for --method kmeans")
    p.add_argument("--assignment", default="rendered", choices=["rendered", "feature"])
    p.add_argument("--import-laga", help="LaGa model folder")
    p.add_argument("--import-opengaussian", help="OpenGaussian model folder")
    p.add_argument("--import-npy", help="a .npy of group ids")
    p.add_argument("--group-ply", dest="group_ply", action="store_true", help="also write the scene coloured by group")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_group)

    def det_opts(p):
        p.add_argument("--detector", help="qwen, qwen-openai, owlv2, grounding-dino, yolo-world, simulated")
        p.add_argument("--model", help="weights: a local path or a hub name")
        p.add_argument("--endpoint", help="OpenAI-compatible server URL (qwen-openai)")
        p.add_argument("--api-key")
        p.add_argument("--threshold", type=float)
        p.add_argument("--text-threshold", type=float)
        p.add_argument("--nms-iou", type=float)
        p.add_argument("--device")
        p.add_argument("--concurrency", type=int)
        p.add_argument("--max-new-tokens", type=int)

    p = sub.add_parser("detect", help="run a 2D detector over every view (cached, resumable)")
    _scene_args(p)
    det_opts(p)
    p.add_argument("--prompts", help='"a;b;c"')
    p.add_argument("--prompts-file")
    p.add_argument("--out", required=True, help="COCO-style JSON")
    p.add_argument("--cache", help="cache folder (default: next to --out)")
    p.add_argument("--label-maps", help="also write coloured label maps over the images to this folder")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("run", help="the whole pipeline on a scene: masks, groups, detections, VASD, answers")
    _scene_args(p)
    det_opts(p)
    p.add_argument("--out", required=True)
    p.add_argument("--masks")
    p.add_argument("--mask-source", choices=["sam", "classical", "simulated"])
    p.add_argument("--checkpoint", help="SAM checkpoint (with --mask-source sam)")
    p.add_argument("--model-type", default="vit_h")
    p.add_argument("--groups", help="groups.npz or .npy of group ids")
    p.add_argument("--detections", help="COCO detections of the labels")
    p.add_argument("--referring-detections", help="COCO detections whose categories are the sentences")
    p.add_argument("--labels", required=True, help='label space "a;b;c"')
    p.add_argument("--queries", help='queries "a;b" (default: every label)')
    p.add_argument("--referring", help='referring expressions "sentence 1;sentence 2"')
    p.add_argument("--views", help="views for the mask PNGs (default: all)")
    p.add_argument("--iterations", type=int, default=400, help="instance-feature training iterations")
    p.add_argument("--single-level", action="store_true")
    p.add_argument("--grouping", default="hdbscan", choices=["hdbscan", "kmeans"])
    p.add_argument("--no-sbr", action="store_true", help="ablation: discard background votes")
    p.add_argument("--topk", type=int, help="ablation: a single K instead of the ensemble (0 = all views)")
    p.add_argument("--assign", default="vasd", choices=["vasd", "bbox"], help="bbox: the GaussDet + bbox baseline")
    p.add_argument("--occlusion-aware", action="store_true", help="significance from the full-scene render")
    p.add_argument("--score-norm", default="max", choices=["max", "sum"])
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("query", help="ask a processed OUT folder")
    p.add_argument("out")
    p.add_argument("text", nargs="+")
    p.add_argument("--threshold", type=float, help="selection threshold on the filtered score (default 0.5)")
    p.add_argument("--segments", action="store_true", help="write segments/<query>.ply")
    p.add_argument("--views", help="render masks for these views (comma-separated, or 'all')")
    p.set_defaults(func=cmd_query)

    p = sub.add_parser("view", help="browser viewer: type a query, see the Gaussians it selects")
    p.add_argument("out", help="a folder processed by 'gaussdet run'")
    p.add_argument("--host", default="127.0.0.1", help="default: loopback only")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-splats", type=int, default=1_000_000, help="subsample above this many Gaussians")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("eval", help="score predictions with the LeRF-OVS, Ref-LeRF or ScanNet protocol")
    esub = p.add_subparsers(dest="benchmark", required=True)
    e = esub.add_parser("lerf-ovs", help="binary masks PRED/<frame>/<query>.png vs LeRF-OVS label files")
    e.add_argument("--pred", required=True)
    e.add_argument("--labels", required=True, help="folder of frame_*.json (or of scene folders)")
    e.add_argument("--scores", help="score maps SCORES/<frame>/<query>.npy for localization accuracy")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)
    e = esub.add_parser("ref-lerf", help="binary masks PRED/<frame>/<sentence>.png vs Ref-LeRF annotations")
    e.add_argument("--pred", required=True)
    e.add_argument("--annotations", required=True, help="scene folder with json/ and gt_mask/")
    e.add_argument("--frames", help="comma-separated frames to score (default: all annotated)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)
    e = esub.add_parser("scannet", help="per-point class predictions vs a ScanNet labels PLY")
    e.add_argument("--pred", required=True, help=".npy int array, classes 1..C in list order, 0 = none")
    e.add_argument("--gt", required=True, help="SCENE_vh_clean_2.labels.ply")
    e.add_argument("--classes", default="19", help="19, 15, 10 or a class-list file")
    e.add_argument("--opacity-from", help="Gaussian PLY: points with opacity < 0.1 are ignored")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)

    p = sub.add_parser("demo", help="the whole pipeline on a built-in synthetic scene, with a report")
    p.add_argument("--out", default="gaussdet-demo", help="output folder (default: ./gaussdet-demo)")
    p.add_argument("--preset", default="small")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
