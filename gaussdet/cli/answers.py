"""Commands on a processed OUT folder and on results: ``query``, ``view``, ``eval`` and
``demo``."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from gaussdet.cli.options import SEGMENT_FORMATS, SYNTH_PRESETS, Help, command, device_option, seed_option, share
from gaussdet.cli.run import answer_line
from gaussdet.errors import GaussDetError


def register(sub) -> None:
    p = command(sub, "query", "ask a processed OUT folder (labels, referring sentences, new prompts)",
                'gaussdet query out/garden "vase" "the small pot" --segments --output-views DSC07956', cmd_query)
    p.add_argument("out", help="a folder processed by 'gaussdet run'")
    p.add_argument("text", nargs="+", help="queries")
    p.add_argument("--threshold", type=share, help="selection threshold on the filtered score (default: 0.5)")
    p.add_argument("--segments", action="store_true", help="write segments/<query>.<format>")
    p.add_argument("--segment-format", choices=SEGMENT_FORMATS, help="for --segments (default: the run's)")
    p.add_argument("--remove", action="store_true",
                   help="write the scene WITHOUT the selection to --out-file (one query): the 'delete the vase' edit")
    p.add_argument("--out-file", "--out", dest="out_file", metavar="FILE",
                   help="with --remove: the file to write, its format from the name (.ply, .compressed.ply, .spz, "
                        ".sog)")
    device_option(p, of_run=True)
    p.add_argument("--output-views", "--views", dest="views",
                   help="render masks for these of the run's cameras (comma-separated, or 'all')")
    p.add_argument("--cameras", help="render the masks at the cameras of this file (cameras.json, transforms.json or "
                                     "a COLMAP model: novel views, a bare splat's original captures) into "
                                     "--masks-out; with --output-views, those of its cameras (default: all)")
    p.add_argument("--masks-out", help="with --cameras: the folder of <view>/<query>.png (default: OUT/masks)")

    p = command(sub, "view", "browser viewer: type a query, see the Gaussians it selects", "gaussdet view out/garden",
                cmd_view)
    p.add_argument("out", help="a folder processed by 'gaussdet run'")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (loopback only by default)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-splats", type=int, default=1_000_000, help="subsample above this many Gaussians")
    device_option(p, of_run=True)

    p = command(sub, "eval", "score predictions with the LeRF-OVS, Ref-LeRF or ScanNet protocol",
                "gaussdet eval lerf-ovs --pred out/garden/masks --labels lerf_ovs/label/figurines", cmd_eval)
    esub = p.add_subparsers(dest="benchmark", required=True)
    for name, help, pred in (("lerf-ovs", "binary masks PRED/<frame>/<query>.png vs LeRF-OVS label files", None),
                             ("ref-lerf", "binary masks PRED/<frame>/<sentence>.png vs Ref-LeRF annotations", None),
                             ("scannet", "per-point class predictions vs a ScanNet labels PLY",
                              ".npy int array, classes 1..C in list order, 0 = none")):
        e = esub.add_parser(name, help=help, formatter_class=Help)
        e.add_argument("--pred", required=True, help=pred)
        if name == "lerf-ovs":
            e.add_argument("--labels", required=True, help="folder of frame_*.json (or of scene folders)")
            e.add_argument("--scores", help="score maps SCORES/<frame>/<query>.npy for localization accuracy")
        elif name == "ref-lerf":
            e.add_argument("--annotations", required=True, help="scene folder with json/ and gt_mask/")
            e.add_argument("--frames", help="comma-separated frames to score (default: all annotated)")
        else:
            e.add_argument("--gt", required=True, help="SCENE_vh_clean_2.labels.ply")
            e.add_argument("--classes", default="19", help="19, 15, 10 or a class-list file")
            e.add_argument("--opacity-from", help="Gaussian PLY: points with opacity < 0.1 are ignored")
        e.add_argument("--json", action="store_true")
        e.set_defaults(func=cmd_eval)

    p = command(sub, "demo", "the whole pipeline on a built-in synthetic scene, with a report", "gaussdet demo",
                cmd_demo)
    p.add_argument("--out", default="gaussdet-demo", help="output folder")
    p.add_argument("--preset", default="small", choices=list(SYNTH_PRESETS))
    seed_option(p)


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
        print(answer_line(text, r) + ("" if r.reason else f" ({dt * 1000:.0f} ms)"))
    if args.segments:
        fmt = args.segment_format or pipe.config.segment_format
        for q, r in results.items():
            pipe.store.save_segment(q, pipe.scene.gaussians.subset(r.selected), fmt)
    if args.remove:
        from gaussdet.io.splats import write_gaussians

        pipe.check_not_an_input(args.out_file)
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


def cmd_demo(args) -> int:
    from gaussdet.demo import run_demo

    run_demo(args.out, preset=args.preset, seed=args.seed)
    return 0
