"""Small scene builders shared by tests."""

import contextlib
import json
import threading
from http.server import ThreadingHTTPServer
from pathlib import Path

import numpy as np

from gaussdet.io.cameras import Camera, intrinsics, look_at, write_inria_cameras
from gaussdet.io.gaussians import GaussianModel, write_ply
from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene


def blob_model(n=300, seed=0, sh_degree=0, extra=None) -> GaussianModel:
    rng = np.random.default_rng(seed)
    means = rng.normal(0, 0.3, (n, 3))
    k = (sh_degree + 1) ** 2
    sh = rng.normal(0, 0.3, (n, k, 3)).astype(np.float32)
    return GaussianModel.from_activated(means, rng.uniform(0.02, 0.08, (n, 3)), rng.normal(size=(n, 4)),
                                        rng.uniform(0.3, 0.95, n), sh=sh, extra=extra)


def ring_cameras(n=4, W=64, H=48, radius=2.5) -> list[Camera]:
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), 0.8])
        cams.append(Camera(f"frame_{i + 1:05d}", look_at(eye, np.zeros(3)), intrinsics(60, 60, W / 2, H / 2), W, H,
                           image_name=f"frame_{i + 1:05d}.png"))
    return cams


def write_inria_scene(root: Path, model=None, cams=None, images=True) -> Path:
    from PIL import Image

    model = model or blob_model()
    cams = cams or ring_cameras()
    write_ply(root / "point_cloud" / "iteration_7000" / "point_cloud.ply", model)
    write_inria_cameras(root / "cameras.json", cams)
    if images:
        (root / "images").mkdir(parents=True, exist_ok=True)
        for c in cams:
            Image.fromarray(np.zeros((c.height, c.width, 3), np.uint8)).save(root / "images" / f"{c.name}.png")
    return root


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@contextlib.contextmanager
def serve(handler_cls):
    """A threading HTTP server on 127.0.0.1 (any free port) for the duration of a test;
    yields its OpenAI-style base URL (``http://127.0.0.1:PORT/v1``)."""
    srv = ThreadingHTTPServer(("127.0.0.1", 0), handler_cls)
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}/v1"
    finally:
        srv.shutdown()


def send_body(handler, body: bytes, status: int = 200) -> None:
    """Answer a request of ``handler`` (a BaseHTTPRequestHandler) with ``body``."""
    handler.send_response(status)
    handler.send_header("Content-Type", "application/json")
    handler.send_header("Content-Length", str(len(body)))
    handler.end_headers()
    handler.wfile.write(body)


def tiny_synth_scene(root: Path, seed: int) -> tuple[Path, dict, Path]:
    """A tiny ``gaussdet synth`` scene under ``root/scene``, its ground truth, and
    ``root/ids.npy``: the ground-truth instances as group ids (background one more group),
    so a run can skip training."""
    sc = root / "scene"
    write_scene(make_scene("tiny", seed=seed), sc, progress=False)
    gt = json.loads((sc / "gt" / "scene.json").read_text())
    inst = np.load(sc / "gt" / "gaussians.npz")["instance_ids"]
    np.save(root / "ids.npy", np.where(inst >= 0, inst, inst.max() + 1))
    return sc, gt, root / "ids.npy"
