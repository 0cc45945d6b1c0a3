"""One stage at a time: ``masks``, ``group`` and ``detect``, each writing the files a
run would (LangSplat masks, groups.npz, COCO detections) through the same code."""

from __future__ import annotations

from pathlib import Path

from gaussdet.cli.options import (DETECTOR_NAMES, MASK_SOURCES, SAM_MODELS, command, detector_config,
                                  detector_options, device_option, prompts, ray_options, scene_config, scene_options,
                                  seed_option)
from gaussdet.errors import GaussDetError


def register(sub) -> None:
    p = command(sub, "masks", "2D instance masks (LangSplat _s.npy) for every view",
                "gaussdet masks output/garden --source sam --checkpoint sam_vit_h_4b8939.pth --out masks/", cmd_masks)
    scene_options(p)
    p.add_argument("--out", required=True, help="output folder of <view>_s.npy")
    p.add_argument("--source", default="classical", choices=MASK_SOURCES)
    p.add_argument("--import", dest="import_dir", help="an existing language_features/ folder (LangSplat/LaGa/OpenGaussian)")
    p.add_argument("--checkpoint", help="SAM checkpoint file (sam_vit_h_4b8939.pth); SAM 2's model folder or hub "
                   "name (--source sam2, default facebook/sam2.1-hiera-large)")
    p.add_argument("--model-type", default="vit_h", choices=SAM_MODELS)
    device_option(p)
    ray_options(p)

    p = command(sub, "group", "instance groups (groups.npz) from masks, or imported",
                "gaussdet group output/garden --masks masks/ --out groups/", cmd_group)
    scene_options(p)
    p.add_argument("--out", required=True, help="output folder (groups.npz)")
    p.add_argument("--masks", help="folder of <view>_s.npy")
    p.add_argument("--iterations", type=int, default=400, help="instance-feature training iterations")
    p.add_argument("--mask-side", type=int, default=120, help="longest side of the training mask resolution")
    p.add_argument("--single-level", action="store_true", help="one 32-d level (ScanNet-style scenes)")
    p.add_argument("--method", default="hdbscan", choices=["hdbscan", "kmeans"])
    p.add_argument("--k", type=int, default=64, help="clusters for --method kmeans")
    p.add_argument("--assignment", default="rendered", choices=["rendered", "feature"],
                   help="which Gaussian feature meets the cluster centres (feature = LaGa's)")
    vote_candidates_option(p)
    p.add_argument("--import-laga", help="LaGa model folder")
    p.add_argument("--import-opengaussian", help="OpenGaussian model folder")
    p.add_argument("--import-npy", help="a .npy of group ids")
    p.add_argument("--group-ply", dest="group_ply", action="store_true", help="also write the scene coloured by group")
    seed_option(p)

    p = command(sub, "detect", "run a 2D detector over every view (cached, resumable)",
                'gaussdet detect output/garden --detector qwen-openai --endpoint http://localhost:8000/v1 '
                '--prompts "vase;table" --out dets.json', cmd_detect)
    scene_options(p)
    detector_options(p)
    p.add_argument("--prompts", help='"a;b;c"')
    p.add_argument("--prompts-file", help="one prompt per line")
    p.add_argument("--out", required=True, help="COCO-style JSON")
    p.add_argument("--cache", help="cache folder (default: next to --out)")
    p.add_argument("--label-maps", help="also write coloured label maps over the images to this folder")
    seed_option(p)
    ray_options(p)


def vote_candidates_option(p) -> None:
    p.add_argument("--vote-candidates", type=int,
                   help="a Gaussian's nearest cluster centres its masks choose between (default: 2; 1: the nearest "
                        "centre, LaGa's rule and --paper's)")


def cmd_masks(args) -> int:
    from gaussdet.config import MaskConfig
    from gaussdet.io.scene import open_scene
    from gaussdet.masks import load_masks
    from gaussdet.masks.importer import import_language_features
    from gaussdet.sources import check_mask_source, write_masks

    scene = open_scene(scene_config(args))
    out = Path(args.out)
    if args.import_dir:
        n = import_language_features(args.import_dir, out, scene.cameras)
        load_masks(out, scene.cameras, max_side=None)  # validates every file
        print(f"imported {n} mask files from {args.import_dir} -> {out}")
        return 0
    cfg = MaskConfig(source=args.source, checkpoint=args.checkpoint, model_type=args.model_type,
                     device=None if args.device == "auto" else args.device)
    check_mask_source(scene, cfg)
    if args.ray:
        from gaussdet.distributed import write_masks_ray

        write_masks_ray(scene, cfg, out, args.ray, workers=args.workers, cpus=args.cpus_per_worker)
    else:
        write_masks(scene, cfg, out)
    print(f"wrote masks for {len(scene.cameras)} views -> {out}")
    return 0


def cmd_group(args) -> int:
    from gaussdet.grouping import importers
    from gaussdet.grouping.build import GroupingConfig, build_groups, write_group_ply
    from gaussdet.grouping.cluster import ClusterConfig
    from gaussdet.grouping.features import FeatureConfig
    from gaussdet.grouping.groups import save_groups
    from gaussdet.io.scene import open_scene
    from gaussdet.store import Fingerprints, cameras_key, features_key, gaussians_key

    scene = open_scene(scene_config(args))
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
        key = features_key(gaussians_key(scene, fp), cameras_key(scene.cameras), fp.folder(args.masks, "*.npy"), cfg)
        g, tm = build_groups(scene, args.masks, cfg, (out / "features.npz", key))
        fp.flush()
        print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in tm.items()))
    save_groups(out / "groups.npz", g)
    if args.group_ply:
        for lv, ids in g.levels.items():
            write_group_ply(out / f"groups_{lv}.ply", scene.gaussians, ids)
    print(f"wrote {out / 'groups.npz'}: " + ", ".join(f"level {k}: {g.num_groups(k)} groups" for k in g.levels))
    return 0


def cmd_detect(args) -> int:
    from gaussdet.detect.base import dropped_reasons
    from gaussdet.detect.registry import SIMULATED_DETECTORS, check_requirements
    from gaussdet.io.detections import write_coco
    from gaussdet.io.scene import open_scene
    from gaussdet.labelmap import build_label_map, label_map_image
    from gaussdet.sources import SIMULATED_DETECTOR, build_detector, detect, resolve_device
    from gaussdet.utils.atomic import save_png
    from gaussdet.utils.log import Messages

    texts = prompts(args)
    if not texts:
        raise GaussDetError("no prompts (give --prompts \"a;b;c\" or --prompts-file)")
    if not args.detector:
        raise GaussDetError(f"give --detector ({', '.join(DETECTOR_NAMES)})")
    resolve_device(args.device)  # a missing CUDA device is one line, before any model loads
    dcfg = detector_config(args)
    scene = open_scene(scene_config(args))
    cache = Path(args.cache) if args.cache else Path(args.out).with_suffix("").parent / ".gaussdet_detect_cache"
    if args.ray:  # the models load on the workers, not here
        from gaussdet.distributed import detect_scene_ray

        if dcfg.name not in SIMULATED_DETECTORS:  # they read the ground truth, not the images
            scene.check_images()
        det = detect_scene_ray(scene, dcfg, texts, cache, args.ray, workers=args.workers,
                               cpus=args.cpus_per_worker, seed=args.seed, batch_size=args.batch_size)
        if det.info.get("simulated"):
            Messages().warning(f"detections (prompts): {SIMULATED_DETECTOR}")
    else:
        check_requirements(dcfg.name)
        det_obj = build_detector(dcfg, scene, args.seed)
        det_obj.check_prompts(texts)
        det = detect(scene, det_obj, texts, cache, "prompts", batch_size=args.batch_size)
    write_coco(args.out, det)
    n = sum(len(d) for d in det.images.values())
    dropped = det.info.get("dropped", {})
    why = f" ({dropped_reasons(dropped)})" if dropped else ""
    print(f"wrote {n} detections on {len(det.images)} images -> {args.out} "
          f"({det.info.get('dropped_boxes', 0)} bad boxes dropped{why})")
    if args.label_maps:
        for cam in scene.cameras:
            lm = build_label_map(det.images[cam.name], cam.width, cam.height)  # as a run paints them by default
            img = scene.load_image(cam) if scene.images_dir else None
            save_png(Path(args.label_maps) / f"{cam.name}.png", label_map_image(lm, texts, img))
        print(f"wrote label-map images -> {args.label_maps}")
    return 0
