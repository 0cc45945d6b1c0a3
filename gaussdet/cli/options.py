"""The command line's shared pieces: the parser and help format, the option groups that
several commands take (each defined once, each option with one meaning), and the
argument types that refuse a bad value in one usage line.

Nothing here imports torch, numpy, scikit-learn or numba: parsing and ``--help`` stay
light (``benchmarks/startup.py``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from gaussdet.errors import GaussDetError

if TYPE_CHECKING:
    from gaussdet.config import DetectorConfig
    from gaussdet.io.scene import SceneConfig

# These lists are the registry's and the synthetic presets' names; tests/test_cli_startup.py
# checks they stay equal (the CLI does not import those modules to learn them).
DETECTOR_NAMES = ("grounding-dino", "owlv2", "qwen", "qwen-openai", "qwen3", "qwen3-openai", "sam3", "simulated",
                  "simulated-masks", "yolo-world")
SYNTH_PRESETS = ("tiny", "small", "medium", "cluttered", "dense", "calibrated")
SEGMENT_FORMATS = ("ply", "compressed-ply", "sog", "spz")  # = gaussdet.io.splats.WRITE_FORMATS (tested)
MASK_SOURCES = ("sam", "sam2", "classical", "simulated")  # = gaussdet.config.MASK_SOURCES (tested)
LABEL_ASSIGNMENTS = ("vasd", "bbox", "bbox-overlap", "bbox-footprint")  # = gaussdet.config.LABEL_ASSIGNMENTS (tested)
REFINERS = ("off", "sam2", "sam3", "simulated")  # = gaussdet.detect.registry.REFINERS (tested)
SAM_MODELS = ("vit_h", "vit_l", "vit_b")
SPLAT_FILES = ".ply, .compressed.ply, .sog, meta.json, .spz, .splat or .ksplat"
UP_CHOICES = ("auto", "x", "y", "z", "-x", "-y", "-z")  # = gaussdet.views.UP_CHOICES (tested)


class Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown for every option that has one (not for None or off switches, nor
    where the help already says it); the examples in the epilog kept as written."""

    def _get_help_string(self, action):
        h = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in h:
            return h
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """A usage error is one line too (exit 2), like every other error."""

    def error(self, message):
        self.exit(2, f"gaussdet: error: {message} (see '{self.prog} --help')\n")


def command(sub, name: str, help: str, example: str, func, **kw) -> argparse.ArgumentParser:
    """A subcommand that runs ``func(args)``, with its one-line help and an example."""
    p = sub.add_parser(name, help=help, description=help, epilog=f"example:\n  {example}", formatter_class=Help,
                       **kw)
    p.set_defaults(func=func)
    return p


# -- argument types ----------------------------------------------------------------------
def bounded(convert, expected: str, ok, bound: str):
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


view_size = bounded(int, "a number of pixels", lambda n: 16 <= n <= 8192, "image sides must be in 16..8192 pixels, got {x}")
fov = bounded(float, "degrees", lambda f: 10.0 <= f <= 150.0, "the field of view must be in 10..150 degrees, got {v}")
share = bounded(float, "a share from 0 to 1", lambda f: 0.0 <= f <= 1.0, "the share must be in 0..1, got {v}")
# cross-label NMS: an IoU, or 'off' (read as 0)
label_nms = bounded(lambda v: 0.0 if v == "off" else float(v), "an IoU from 0 to 1 or 'off'",
                    lambda f: 0.0 <= f <= 1.0, "the IoU must be in 0..1 (or 'off'), got {v}")
view_count = bounded(int, "a number of views", lambda n: n >= 1, "the number of views must be >= 1, got {x}")
_model_count = bounded(int, "a number of views or 'all'", lambda n: n >= 1,
                       "the number of model views must be >= 1, got {x}")


def model_views(v: str) -> int | None:
    """``--model-views``: a count >= 1, or ``all``."""
    return None if v.strip().lower() == "all" else _model_count(v)


def device(v: str) -> str:
    """``--device``: auto, cpu or cuda[:N] (whether CUDA is there is checked when it is used)."""
    if v in ("auto", "cpu") or v == "cuda" or (v.startswith("cuda:") and v[5:].isdigit()):
        return v
    raise argparse.ArgumentTypeError(f"device must be auto, cpu or cuda[:N], got '{v}'")


# -- option groups -----------------------------------------------------------------------
def scene_options(p: argparse.ArgumentParser) -> None:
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


def scene_config(args) -> SceneConfig:
    from gaussdet.io.scene import SceneConfig

    return SceneConfig(args.scene, iteration=args.iteration, images=args.images, ply=args.ply,
                       dataparser_transforms=args.dataparser_transforms, gsplat_normalize=args.gsplat_normalize,
                       downscale=args.downscale, drop_invalid=args.drop_invalid, cameras=args.cameras)


def seed_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (the same inputs and seed give "
                                                       "the same outputs)")


def device_option(p: argparse.ArgumentParser, of_run: bool = False) -> None:
    """``--device``: where this command computes (rendering, VASD and the models it loads).
    ``of_run``: the command works on a processed OUT, whose run's device is the default."""
    p.add_argument("--device", type=device, default=None if of_run else "auto",
                   help="where to compute: auto (CUDA when present), cpu or cuda[:N]" +
                        ("; default: the run's" if of_run else "; the models too"))


def threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, help="CPU threads (default: one per core); the same inputs, seed and "
                                               "thread count give the same bits")


def set_threads(n: int | None) -> None:
    from gaussdet.utils.threads import set_threads as apply

    if n is not None and n < 1:
        raise GaussDetError(f"--threads must be >= 1, got {n}")
    apply(n)


def generate_options(p: argparse.ArgumentParser, size_flag: str) -> None:
    p.add_argument(size_flag, dest="view_size", type=view_size, nargs=2, metavar=("W", "H"),
                   help="size of the generated images (default: 640 480)")
    p.add_argument("--fov", type=fov, help="horizontal field of view of the generated views, degrees (default: 60)")
    p.add_argument("--up", choices=UP_CHOICES, help="the scene's up axis for the generated views (default: auto, "
                                                    "the flattest direction; see gaussdet.views.generate)")


def generate_config(args, count=None):
    from gaussdet.views.generate import GenerateConfig

    d = GenerateConfig()
    return GenerateConfig(count=count if count is not None else d.count,
                          size=tuple(args.view_size) if args.view_size else d.size,
                          fov=args.fov if args.fov is not None else d.fov, up=args.up or d.up)


def detector_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--detector", choices=DETECTOR_NAMES, help="the 2D detector backend")
    p.add_argument("--model", help="weights: a local path or a hub name (default: the backend's)")
    p.add_argument("--endpoint", help="OpenAI-compatible server URL (qwen-openai, qwen3-openai)")
    p.add_argument("--api-key", help="bearer token for --endpoint (or $GAUSSDET_API_KEY; never saved)")
    p.add_argument("--threshold", type=float, help="score threshold (default: the backend's)")
    p.add_argument("--text-threshold", type=float, help="Grounding DINO text threshold (default: 0.25)")
    p.add_argument("--nms-iou", type=float, help="class-wise NMS IoU (default: the backend's)")
    device_option(p)
    p.add_argument("--concurrency", type=int, help="qwen(3)-openai: requests in flight (default: 8)")
    p.add_argument("--max-new-tokens", type=int, help="Qwen-VL reply length (default: 512)")
    p.add_argument("--timeout", type=float, default=60.0, help="qwen(3)-openai: seconds per request")
    p.add_argument("--retries", type=int, default=2,
                   help="qwen(3)-openai: further tries on connection errors, 429 and 5xx (with backoff)")
    p.add_argument("--batch-size", type=int, help="images handed to the detector at once (default: the backend's)")


def detector_config(args, **files) -> DetectorConfig:
    from gaussdet.config import DetectorConfig

    dev = None if args.device in (None, "auto") else args.device  # the model's device follows the run's
    return DetectorConfig(name=args.detector, model=args.model, endpoint=args.endpoint, api_key=args.api_key,
                          threshold=args.threshold, text_threshold=args.text_threshold, nms_iou=args.nms_iou,
                          device=dev, concurrency=args.concurrency, max_new_tokens=args.max_new_tokens,
                          timeout=args.timeout, retries=args.retries, batch_size=args.batch_size, **files)


def ray_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ray", metavar="ADDRESS", help="spread the images over a Ray actor pool: 'local' starts Ray "
                                                    "here, else a cluster address (ray://HEAD:10001)")
    p.add_argument("--workers", type=int, default=2, help="with --ray: actors, each loading the model once")
    p.add_argument("--cpus-per-worker", type=float, default=1.0,
                   help="with --ray: CPUs each actor declares (a CUDA --device declares one GPU instead)")


# -- small shared helpers ----------------------------------------------------------------
def split(s: str | None) -> list[str]:
    """``"a;b;c"`` -> ``["a", "b", "c"]`` (empty entries dropped)."""
    return [x.strip() for x in s.split(";") if x.strip()] if s else []


def prompts(args) -> list[str]:
    """``--prompts "a;b"`` or ``--prompts-file`` (one prompt a line)."""
    if getattr(args, "prompts_file", None):
        p = Path(args.prompts_file)
        if not p.is_file():
            raise GaussDetError("prompts file not found", p)
        try:
            return [ln.strip() for ln in p.read_text(encoding="utf-8-sig").splitlines() if ln.strip()]
        except UnicodeDecodeError:
            raise GaussDetError("prompts file is not UTF-8 text", p) from None
    return split(args.prompts)


def clean(v):
    """Numbers as people read them: floats rounded, no None."""
    if isinstance(v, float):
        return float(f"{v:.4g}")
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    if isinstance(v, dict):
        return {k: clean(x) for k, x in v.items()}
    return v
