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


def _open_scene(args):
    from gaussdet.io.scene import load_scene

    return load_scene(args.scene, iteration=args.iteration, images=args.images, ply=args.ply,
                      drop_invalid=args.drop_invalid)


# ---------------------------------------------------------------------------------------
def cmd_info(args) -> int:
    from gaussdet.io.info import scene_info

    info = scene_info(_open_scene(args))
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


# ---------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gaussdet", description=__doc__.splitlines()[0])
    ap.add_argument("--version", action="version", version=f"gaussdet {__import__('gaussdet').__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="what a scene folder or PLY holds")
    _scene_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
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
