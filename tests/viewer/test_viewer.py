"""The viewer in a real browser: headless Chromium (SwiftShader WebGL) driven by Playwright.

Needs ``viser`` and ``playwright`` (pip) and Debian's ``chromium``; ``.ci/run`` installs
them. Run alone with ``python -m pytest tests/viewer``.
"""

import json
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from gaussdet.errors import GaussDetError

viser = pytest.importorskip("viser", reason="the viewer extra is not installed (pip install 'gaussdet[viewer]')")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    from gaussdet.synth.scene import make_scene
    from gaussdet.synth.write import write_scene

    root = tmp_path_factory.mktemp("viewer")
    write_scene(make_scene("tiny", seed=5), root / "scene", progress=False)
    gt = json.loads((root / "scene" / "gt" / "scene.json").read_text())
    r = subprocess.run([sys.executable, "-m", "gaussdet", "run", str(root / "scene"), "--out", str(root / "out"),
                        "--mask-source", "simulated", "--detector", "simulated", "--labels",
                        ";".join(gt["object_categories"]), "--iterations", "60", "--views", gt["eval_frames"][0]],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return root / "out", gt


def expected_mask(v, width, height):
    """Where the selection projects in the browser: camera 0's pose (the viewer starts
    there), the page's viewport, the same vertical field of view."""
    import torch

    from gaussdet.io.cameras import Camera, intrinsics
    from gaussdet.render.view import render_view

    c0 = v.scene.cameras[0]
    f = c0.K[1, 1] * height / c0.height
    cam = Camera("browser", c0.viewmat, intrinsics(f, f, width / 2, height / 2), width, height)
    sel = torch.as_tensor(v.selection()[:, None].astype(np.float32))
    m = render_view(v.pipe.scene_tensors, cam, features=sel).colors[..., 0].numpy() >= 0.5
    from scipy.ndimage import binary_erosion

    return binary_erosion(m, iterations=3), ~binary_erosion(~m, iterations=6)


def load(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(float)


def test_bad_input(processed, tmp_path):
    from gaussdet.viewer import GaussDetViewer

    with pytest.raises(GaussDetError, match="no run.json"):
        GaussDetViewer(tmp_path, port=free_port())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(GaussDetError, match="is in use"):
            GaussDetViewer(processed[0], port=s.getsockname()[1])
    r = subprocess.run([sys.executable, "-m", "gaussdet", "view", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "no run.json" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium: apt-get install chromium (the README says how)")
def test_query_in_a_real_browser(processed, tmp_path):
    playwright = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
    from gaussdet.viewer import GaussDetViewer

    out, gt = processed
    port = free_port()
    v = GaussDetViewer(out, port=port, log=lambda *a: None)
    # a category none of whose objects is red already, so the red tint is visible
    query = next(c for c in gt["object_categories"]
                 if all(o["color"] not in ("red", "orange", "pink") for o in gt["objects"] if o["category"] == c))
    try:
        with playwright.sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--no-first-run", "--disable-component-update", "--disable-sync"])
            pg = b.new_page(viewport={"width": 1000, "height": 700})
            pg.goto(f"http://127.0.0.1:{port}", wait_until="domcontentloaded")
            pg.get_by_text("Gaussians").first.wait_for(timeout=30000)
            time.sleep(5)  # splats streamed and drawn
            pg.screenshot(path=str(tmp_path / "before.png"))
            box = pg.locator("xpath=//label[normalize-space()='Query']/following::input[1]")
            box.fill(query)
            pg.get_by_role("button", name="Ask").click()
            t = time.time()
            while v.result is None and time.time() - t < 30:
                time.sleep(0.2)
            assert v.result is not None and v.result.query == query
            n_sel = int(v.selection().sum())
            assert n_sel > 0  # server side: the query selected Gaussians
            pg.get_by_text("Gaussians selected").wait_for(timeout=15000)
            time.sleep(4)
            pg.screenshot(path=str(tmp_path / "after.png"))
            before, after = load(tmp_path / "before.png"), load(tmp_path / "after.png")
            inside, grown = expected_mask(v, 1000, 700)
            inside[:, 640:] = grown[:, 640:] = False  # the GUI panel covers the right side
            assert inside.sum() > 30
            redness = lambda a: a[..., 0] - np.maximum(a[..., 1], a[..., 2])  # noqa: E731
            assert redness(after)[inside].mean() > redness(before)[inside].mean() + 30  # tinted
            out = ~grown
            out[:, 640:] = False
            assert after[out].mean() < 0.7 * before[out].mean()  # the rest dimmed
            # a query no group supports: a clear message in the page, no crash
            box.fill("purple elephant")
            pg.get_by_role("button", name="Ask").click()
            pg.get_by_text("No answer").wait_for(timeout=30000)
            b.close()
        path = v.export_selection()
        assert path is None or path.is_file()
    finally:
        v.stop()
