"""The run's sources, dispatched in one place: the mask source, the detector and the
device. The pipeline, the command line and the Ray workers (``gaussdet.distributed``)
all build them here, and ``gaussdet detect`` and a run detect through :func:`detect`.
"""

from __future__ import annotations

from pathlib import Path

import torch

from gaussdet.config import DetectorConfig, MaskConfig
from gaussdet.detect import Detector, detect_scene, make_detector
from gaussdet.detect.base import dropped_reasons, request_bound_line
from gaussdet.detect.refine import BoxRefiner, make_refiner
from gaussdet.detect.registry import SIMULATED_DETECTORS
from gaussdet.errors import GaussDetError
from gaussdet.io.detections import Detections
from gaussdet.io.scene import Scene
from gaussdet.masks.classical import write_classical_masks
from gaussdet.masks.sam import write_sam_masks
from gaussdet.masks.sam2 import check_sam2, write_sam2_masks
from gaussdet.synth.sources import load_gt, mask_inputs, simulated_masks
from gaussdet.store import digest
from gaussdet.utils.log import Messages

SIMULATED_DETECTOR = "SIMULATED detector from the synthetic ground truth (not a real model)"


def check_mask_source(scene: Scene, cfg: MaskConfig, images: bool = True) -> None:
    """What a mask source needs, checked before any work. ``images=False``: the images
    are made by this run (generated or rendered views), so they are not looked for."""
    if cfg.source == "simulated":
        if scene.root is None:
            raise GaussDetError("simulated masks need a synthetic scene (made by 'gaussdet synth')")
        load_gt(scene.root)
    elif cfg.source == "sam":
        if not cfg.checkpoint:
            raise GaussDetError("SAM needs --checkpoint (e.g. sam_vit_h_4b8939.pth from the segment-anything release)")
        if not Path(cfg.checkpoint).is_file():
            raise GaussDetError("SAM checkpoint not found", cfg.checkpoint)
        if images:
            scene.check_images()
    elif cfg.source == "sam2":
        check_sam2(cfg.checkpoint)
        if images:
            scene.check_images()
    elif cfg.source == "classical":
        if images:
            scene.check_images()


def simulated_masks_key(scene_dir: Path, fingerprints) -> str:
    """The key of a synthetic scene's simulated masks: the ground truth they are made from
    (gt/gaussians.npz, and gt/scene.json's objects and mask noise), not the detectors' noise."""
    return digest({"gaussians": fingerprints.file(Path(scene_dir) / "gt" / "gaussians.npz"),
                   **mask_inputs(scene_dir)})


def write_masks(scene: Scene, cfg: MaskConfig, out_dir, seed: int = 0, progress: bool = True, log=None) -> Path:
    """Make 2D instance masks for every view of ``scene`` with ``cfg.source`` into
    ``out_dir`` (the caller has run :func:`check_mask_source`)."""
    if cfg.source == "simulated":
        Messages(log).warning("masks: simulated SAM-like masks from the synthetic ground truth (a simulation, not SAM)")
        return simulated_masks(scene.root, out_dir, seed=seed, progress=progress, cameras=scene.cameras)
    if cfg.source == "classical":
        return write_classical_masks(scene, out_dir, progress=progress)
    if cfg.source == "sam":
        return write_sam_masks(scene, out_dir, checkpoint=cfg.checkpoint, model_type=cfg.model_type,
                               device=cfg.device, progress=progress)
    if cfg.source == "sam2":
        return write_sam2_masks(scene, out_dir, model=cfg.checkpoint, device=cfg.device, progress=progress)
    raise GaussDetError("no mask source given (sam, sam2, classical or simulated)")


def resolve_device(device: str) -> torch.device:
    """``auto``: the first CUDA device when there is one, else the CPU; ``cuda`` without
    one is a one-line error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise GaussDetError(f"--device {device}: no CUDA device here (torch {torch.__version__}, "
                            f"cuda available: no); use --device cpu or auto")
    return dev


def build_detector(cfg: DetectorConfig, scene: Scene, seed: int = 0) -> Detector:
    """The backend of ``cfg`` (the simulated one reads the synthetic scene's ground truth)."""
    if cfg.name in SIMULATED_DETECTORS:
        return make_detector(cfg.name, scene_dir=scene.root, seed=seed, cameras=scene.cameras)
    return make_detector(cfg.name, **cfg.options())


def build_refiner(cfg: DetectorConfig, scene: Scene, seed: int = 0) -> BoxRefiner | None:
    """The box-to-mask refiner of ``cfg`` (``refine_masks``; the simulated one reads the
    synthetic scene's ground truth), or None when off."""
    if cfg.refine_masks == "off":
        return None
    if cfg.refine_masks == "simulated":
        return make_refiner("simulated", scene_dir=scene.root, seed=seed, cameras=scene.cameras)
    return make_refiner(cfg.refine_masks, model=cfg.refine_model, device=cfg.device)


def detect(scene: Scene, detector: Detector, prompts: list[str], cache: Path, what: str, *,
           batch_size: int | None = None, progress: bool = True, log=None) -> Detections:
    """``detector``'s detections of ``prompts`` on every view of ``scene``, through the
    per-image cache at ``cache`` (resumable). Says what it is about to do: a simulated
    detector is named as such, an endpoint's worst-case time is given, and boxes dropped
    as invalid are counted. ``what`` names the detections in those lines."""
    msg = Messages(log)
    if detector.simulated:
        msg.warning(f"detections ({what}): {SIMULATED_DETECTOR}")
    else:
        scene.check_images()
    bound = request_bound_line(detector, len(scene.cameras), prompts)
    if bound:
        msg.info(f"detections ({what}): {bound}")
    det = detect_scene(scene, detector, prompts, cache, progress=progress, batch_size=batch_size)
    dropped = det.info.get("dropped", {})
    if dropped:
        msg.warning(f"detections ({what}): dropped {sum(dropped.values())} bad boxes ({dropped_reasons(dropped)})")
    return det
