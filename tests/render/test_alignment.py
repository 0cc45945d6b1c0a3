"""The alignment check warns on real misalignment only."""

import numpy as np
import pytest

from gaussdet.io.gaussians import GaussianModel
from gaussdet.io.scene import Scene, open_scene
from gaussdet.render.alignment import alignment_check
from gaussdet.synth.scene import make_scene
from gaussdet.synth.write import write_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("align")
    write_scene(make_scene("tiny", seed=5), d, progress=False)
    return open_scene(d)


def _moved(scene, R=np.eye(3), s=1.0):
    g = scene.gaussians
    c = g.means.mean(0)
    means = (g.means - c) @ R.T * s + c
    moved = GaussianModel(means.astype(np.float32), (g.log_scales + np.log(s)).astype(np.float32), g.quats_raw,
                          g.opacity_logits, g.sh)
    return Scene(moved, scene.cameras, scene.root, None, scene.images_dir)


def test_own_synthetic_scene_is_not_flagged(scene):
    chk = alignment_check(scene)
    assert chk["warnings"] == [], chk
    assert chk["image_agreement"] > 0.9


@pytest.mark.parametrize("how", ["rotated", "scaled up", "scaled down"])
def test_misaligned_worlds_are_flagged(scene, how):
    a = np.pi / 2
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]) if how == "rotated" else np.eye(3)
    s = {"rotated": 1.0, "scaled up": 8.0, "scaled down": 0.05}[how]
    chk = alignment_check(_moved(scene, R, s))
    assert chk["warnings"], chk
    assert any(w in " ".join(chk["warnings"]) for w in ("world frame", "scale", "do not look like the images"))
