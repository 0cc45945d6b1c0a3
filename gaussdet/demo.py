"""``gaussdet demo``: the whole pipeline on a built-in synthetic scene."""

from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm


def run_demo(out: str | Path, preset: str = "small", seed: int = 0) -> Path:
    from gaussdet.contact import contact_sheet
    from gaussdet.render.view import render_view, scene_tensors, to_uint8
    from gaussdet.synth.scene import make_scene
    from gaussdet.utils.atomic import save_png

    out = Path(out)
    t0 = time.perf_counter()
    print(f"gaussdet demo: building synthetic scene '{preset}' (seed {seed})")
    scene = make_scene(preset, seed)
    st = scene_tensors(scene.gaussians)
    imgs = []
    for cam in tqdm(scene.cameras, desc="rendering views", unit="view"):
        img = to_uint8(render_view(st, cam).colors)
        save_png(out / "views" / f"{cam.name}.png", img)
        imgs.append(img)
    save_png(out / "contact_sheet.png", contact_sheet(imgs, [c.name for c in scene.cameras]))
    print(f"wrote {len(imgs)} views and {out / 'contact_sheet.png'} in {time.perf_counter() - t0:.1f} s")
    return out
