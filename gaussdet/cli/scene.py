"""Commands on a scene itself: ``info``, ``render``, ``views`` and ``synth``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gaussdet.cli.options import (SYNTH_PRESETS, clean, command, generate_config, generate_options, scene_config,
                                  scene_options, seed_option, set_threads, threads_option, view_count)
from gaussdet.errors import GaussDetError, about


def register(sub) -> None:
    p = command(sub, "info", "what a scene folder or PLY holds, and whether cameras and Gaussians line up",
                "gaussdet info output/garden", cmd_info)
    scene_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-check", action="store_true", help="skip the camera/Gaussian alignment check")

    p = command(sub, "render", "render one camera of a scene to PNG",
                "gaussdet render output/garden --camera DSC07956 --out view.png", cmd_render)
    scene_options(p)
    p.add_argument("--camera", required=True, help="camera (image) name")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--alpha", action="store_true", help="write the alpha (coverage) map instead of RGB")
    p.add_argument("--depth", action="store_true", help="write a normalised depth map instead of RGB")
    p.add_argument("--scale", type=float, default=1.0, help="resolution factor (0.5 = half size)")
    p.add_argument("--background", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("R", "G", "B"))

    p = command(sub, "views", "cameras and images for a splat without cameras: a scene folder for 'gaussdet run'",
                "gaussdet views fused.ply --out fused_views --count 48", cmd_views)
    scene_options(p)
    p.add_argument("--out", required=True, help="folder for cameras.json, images/ and views.json")
    p.add_argument("--count", type=view_count, default=48, help="views to keep (what SAM and the detector will see)")
    generate_options(p, "--size")
    threads_option(p)

    p = command(sub, "synth", "make a synthetic benchmark scene with ground truth",
                "gaussdet synth scenes/small --preset small --seed 0", cmd_synth)
    p.add_argument("out", help="output folder")
    p.add_argument("--preset", default="small", choices=list(SYNTH_PRESETS))
    p.add_argument("--errors", choices=["correlated", "independent"],
                   help="the simulated detectors' errors: correlated (the same misses, confusions and misread "
                        "sentences from similar viewpoints, as a real model's) or independent (drawn afresh in "
                        "every view); default: independent, as the presets are measured")
    seed_option(p)


def cmd_info(args) -> int:
    from gaussdet.io.info import scene_info
    from gaussdet.io.scene import open_scene

    scene = open_scene(scene_config(args))
    info = scene_info(scene)
    names = [c.name for c in scene.cameras]
    info["cameras"] = names[:5] + (["..."] if len(names) > 5 else [])
    warnings = []
    if scene.cameras and not args.no_check:
        from gaussdet.render.alignment import alignment_check  # the renderer: only with cameras

        chk = alignment_check(scene)
        warnings = chk.pop("warnings")
        info["alignment"] = clean(chk)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    framing = no_views = None
    if not scene.cameras:  # what 'gaussdet run' would generate
        from gaussdet.views.generate import GenerateConfig, frame_scene

        gcfg, g = GenerateConfig(), scene.gaussians
        try:
            framing = frame_scene(g.means, g.opacities, gcfg, g.scales)
        except GaussDetError as e:  # info describes the file; only a run would fail
            no_views = str(e)
    if args.json:
        if framing is not None:
            info["generated_views"] = {"count": gcfg.count, **framing.to_json()}
        elif no_views:
            info["generated_views"] = {"count": 0, "why": no_views}
        print(json.dumps(info))
        return 0
    for k, v in clean(info).items():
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
    elif no_views:
        print(f"{'generated views':>18}: none ({no_views})")
        verdict = "no views can be generated of these Gaussians; give --cameras FILE to use cameras of your own"
    elif warnings:
        verdict = "check the warnings above before running GaussDet"
    else:
        verdict = "ready for 'gaussdet run'" if args.no_check or "alignment" in info else "ready"
    print(f"{'verdict':>18}: {verdict}")
    return 0


def cmd_views(args) -> int:
    from gaussdet.io.scene import open_scene
    from gaussdet.views.generate import generate_views

    cfg = generate_config(args, args.count)
    out = Path(args.out)
    if out.exists() and not out.is_dir():  # before any render
        raise GaussDetError("the output folder is an existing file, not a folder", out)
    scene = open_scene(scene_config(args))
    if scene.cameras:
        print(f"note: {args.scene} has {len(scene.cameras)} cameras of its own; generating views from its Gaussians "
              f"anyway")
    set_threads(args.threads)
    with about(scene.ply_path):
        gv = generate_views(scene.gaussians, cfg, out, progress=True)
    cov, fr = gv.selection.coverage, gv.framing
    kept = ", ".join(f"{n} {f}" for f, n in gv.selection.generated["kept_families"].items())
    print(f"wrote {len(gv.cameras)} views ({kept}) of {len(gv.selection.candidates)} candidates -> {args.out} "
          f"(cameras.json, images/, views.json)")
    print(f"  up {fr['up']} ({fr['up_rule']}); of the {cov['seen_by_candidates']} opaque Gaussians the candidates "
          f"see (of {cov['opaque_gaussians']}), the views see {cov['chosen_seen_ge1']:.1%} in >= 1 and "
          f"{cov['chosen_seen_ge3']:.1%} in >= 3 (all candidates: {cov['candidates_seen_ge1']:.1%} / "
          f"{cov['candidates_seen_ge3']:.1%})")
    ply = f" --ply {args.scene}" if Path(args.scene).is_file() else ""
    print(f"next: gaussdet run {args.out}{ply} --out OUT --labels ...")
    return 0


def cmd_render(args) -> int:
    import torch

    from gaussdet.io.scene import open_scene
    from gaussdet.render.view import render_view, scene_tensors, to_uint8
    from gaussdet.utils.atomic import save_png

    scene = open_scene(scene_config(args))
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
    scene = make_scene(args.preset, args.seed, errors=args.errors)
    write_scene(scene, args.out)
    errs = "correlated" if scene.meta.get("errors") else "independent"
    print(f"wrote synthetic scene '{args.preset}' (seed {args.seed}, {errs} detector errors): "
          f"{len(scene.gaussians)} Gaussians, {len(scene.objects)} objects, {len(scene.cameras)} views -> {args.out}")
    return 0
