import json

import numpy as np
import pytest
import torch

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import GaussianModel, write_ply
from gaussdet.io.scene import load_scene
from gaussdet.io.trainers import camera_similarity, principal_axes
from gaussdet.render.alignment import alignment_check
from gaussdet.render.view import render_view, scene_tensors
from gaussdet.synth.shapes import rotmat_to_quat
from tests.helpers import blob_model, ring_cameras, write_inria_scene

GL = np.diag([1.0, -1.0, -1.0, 1.0])


def quat_mul(a, b):
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], 1)


def transformed(model: GaussianModel, R, t, s) -> GaussianModel:
    """The same Gaussians in the frame x' = s (R x + t) (SH degree 0: colours unchanged)."""
    qR = rotmat_to_quat(R[None])
    q = quat_mul(np.repeat(qR, len(model), 0), model.quats.astype(np.float64))
    return GaussianModel.from_activated(s * (model.means @ R.T + t), model.scales * s, q, model.opacities,
                                        sh=model.sh.copy())


def rot(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.fixture
def reference(tmp_path):
    model, cams = blob_model(250, seed=3), ring_cameras(5, 64, 48)
    ref = [render_view(scene_tensors(model), c).colors.numpy() for c in cams]
    return model, cams, ref


def test_nerfstudio_dataparser_frame(tmp_path, reference):
    model, cams, ref = reference
    R, t, s = rot(1), np.array([0.3, -0.2, 0.5]), 0.37
    write_ply(tmp_path / "splat.ply", transformed(model, R, t, s))  # ns-export writes the dataparser frame
    frames = [{"file_path": f"images/{c.name}.png", "transform_matrix": (np.linalg.inv(c.viewmat) @ GL).tolist()}
              for c in cams]
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 60.0, "fl_y": 60.0, "cx": 32.0, "cy": 24.0,
                                                          "w": 64, "h": 48, "frames": frames}))
    (tmp_path / "dataparser_transforms.json").write_text(json.dumps({"transform": np.hstack([R, t[:, None]]).tolist(),
                                                                     "scale": s}))
    sc = load_scene(tmp_path, ply=tmp_path / "splat.ply")
    assert "nerfstudio" in sc.meta["frame"]
    st = scene_tensors(sc.gaussians)
    for c, r in zip(sc.cameras, ref):
        np.testing.assert_allclose(render_view(st, c).colors.numpy(), r, atol=2e-4)
    # without the dataparser transform the cameras are in the wrong frame: the check says so
    (tmp_path / "dataparser_transforms.json").rename(tmp_path / "dp.json")
    bad = load_scene(tmp_path, ply=tmp_path / "splat.ply")
    assert any("world frame" in w or "scale" in w for w in alignment_check(bad)["warnings"])
    (tmp_path / "broken.json").write_text('{"transform": 3}')
    with pytest.raises(GaussDetError, match="broken.json"):
        load_scene(tmp_path, ply=tmp_path / "splat.ply", dataparser_transforms=tmp_path / "broken.json")


def _colmap(folder, cams, points):
    from gaussdet.synth.shapes import rotmat_to_quat

    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text("1 PINHOLE 64 48 60 60 32 24\n")
    lines = []
    for i, c in enumerate(cams):
        q = rotmat_to_quat(c.viewmat[None, :3, :3])[0]
        t = c.viewmat[:3, 3]
        nums = " ".join(f"{float(x):.17g}" for x in [*q, *t])
        lines.append(f"{i + 1} {nums} 1 {c.name}.png\n")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("".join(f"{i + 1} {p[0]:.17g} {p[1]:.17g} {p[2]:.17g} 128 128 128 0.1\n"
                                                 for i, p in enumerate(points)))


def test_gsplat_checkpoint_normalised_frame(tmp_path, reference):
    model, cams, ref = reference
    _colmap(tmp_path / "data" / "sparse" / "0", cams, model.means[::5].astype(np.float64))
    # the frame gsplat trains in, from its definition (cameras, then the COLMAP points)
    sc0 = load_scene(tmp_path / "data", ply=_ply(tmp_path, model), gsplat_normalize=True)
    A = np.asarray(sc0.meta["normalization"])
    sR = A[:3, :3]
    s = np.cbrt(np.linalg.det(sR))
    g = transformed(model, sR / s, A[:3, 3] / s, s)
    splats = {"means": torch.tensor(g.means), "scales": torch.tensor(g.log_scales), "quats": torch.tensor(g.quats_raw),
              "opacities": torch.tensor(g.opacity_logits), "sh0": torch.tensor(g.sh[:, :1]),
              "shN": torch.zeros(len(g), 0, 3)}
    (tmp_path / "data" / "ckpts").mkdir()
    torch.save({"step": 6999, "splats": splats}, tmp_path / "data" / "ckpts" / "ckpt_6999_rank0.pt")
    sc = load_scene(tmp_path / "data")  # finds the checkpoint, normalises the COLMAP cameras
    assert "gsplat" in sc.meta["frame"] and len(sc.gaussians) == len(model)
    st = scene_tensors(sc.gaussians)
    for c, r in zip(sc.cameras, ref):
        np.testing.assert_allclose(render_view(st, c).colors.numpy(), r, atol=2e-4)
    # the definition's last step: the COLMAP points' principal axes are the coordinate axes
    p = model.means[::5] @ A[:3, :3].T + A[:3, 3]
    cov = np.cov(p - np.median(p, 0), rowvar=False)
    assert np.abs(cov - np.diag(np.diag(cov))).max() < 1e-6 * np.abs(cov).max() * 1e3
    assert np.all(np.diff(np.diag(cov)) <= 1e-9)
    (tmp_path / "data" / "ckpts" / "ckpt_7000_rank0.pt").write_bytes(b"garbage")
    with pytest.raises(GaussDetError, match="not a gsplat checkpoint"):
        load_scene(tmp_path / "data")


def _ply(tmp_path, model):
    write_ply(tmp_path / "orig.ply", model)
    return tmp_path / "orig.ply"


def test_camera_similarity_maps_up_and_scale():
    cams = ring_cameras(8, radius=5.0)
    c2w = np.stack([np.linalg.inv(c.viewmat) for c in cams])
    T = camera_similarity(c2w)
    moved = T[:3, :3] @ c2w[:, :3, 3].T + T[:3, 3:4]
    np.testing.assert_allclose(np.median(np.linalg.norm(moved, axis=0)), 1.0, atol=1e-9)
    P = np.random.default_rng(0).normal(size=(500, 3)) * [3, 2, 1]
    T2 = principal_axes(P)
    q = P @ T2[:3, :3].T + T2[:3, 3]
    assert np.linalg.det(T2[:3, :3]) > 0 and np.var(q[:, 0]) > np.var(q[:, 1]) > np.var(q[:, 2])


def test_laga_and_opengaussian_folders_open_as_scenes(tmp_path):
    m = blob_model(60, extra={"mask": np.zeros(60, np.float32)})
    root = write_inria_scene(tmp_path / "laga", m)
    (root / "point_cloud" / "iteration_7000" / "point_cloud.ply").rename(
        root / "point_cloud" / "iteration_7000" / "scene_point_cloud.ply")
    s = load_scene(root)
    assert "mask" in s.gaussians.extra and s.ply_path.name == "scene_point_cloud.ply"
    ins = {f"ins_feat_{c}": np.zeros(60, np.float32) for c in ("r", "g", "b", "r2", "g2", "b2")}
    s2 = load_scene(write_inria_scene(tmp_path / "og", blob_model(60, extra=ins)))
    assert s2.gaussians.extra_block("ins_feat_") is None and len(s2.gaussians.extra) == 6
