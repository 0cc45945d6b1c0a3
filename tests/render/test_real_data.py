import numpy as np
import torch

from gaussdet.io.cameras import Camera, intrinsics, look_at
from gaussdet.io.gaussians import read_ply
from gaussdet.io.gsplat_npz import load_gsplat_test_npz
from gaussdet.render import isolated_group_weights, render_view, scene_tensors
from gaussdet.render.view import camera_tensors


def test_garden_renders_with_sensible_coverage(fixtures):
    g, cams = load_gsplat_test_npz(fixtures / "gsplat_garden" / "test_garden.npz", seed=0)
    assert len(g) == 111785 and (cams[0].width, cams[0].height) == (648, 420)
    st = scene_tensors(g)
    out = render_view(st, cams[0])
    alpha = out.alphas.numpy()
    assert 0.5 < alpha.mean() < 0.98  # the garden fills most of the view
    vis = (out.radii > 0).all(1).sum().item()
    assert 50_000 < vis < 80_000  # gsplat's torch projection reports 70,992 visible for camera 0
    img = out.colors.numpy()
    # Colours are the points' colours composited: the mean is close to the visible mean colour.
    assert np.abs(img[alpha > 0.9].mean(0) / alpha[alpha > 0.9].mean() - g.rgb_dc.mean(0)).max() < 0.15
    # Significance: accumulated weight sums to the total alpha.
    assert abs(out.sum_weight.sum().item() - alpha.sum()) / alpha.sum() < 1e-3
    vm, K = camera_tensors(cams[0])
    gw = isolated_group_weights(st.means, st.quats, st.scales, st.opacities,
                                torch.zeros(len(g), dtype=torch.long), vm, K, 648, 420)
    # One group = the whole scene: isolated weights equal the plain ones.
    np.testing.assert_allclose(gw.max_weight.numpy(), out.max_weight.numpy(), atol=2e-5)


def test_real_donut_renders_from_orbit(fixtures):
    g = read_ply(fixtures / "donut_3dgs" / "fused.ply")
    st = scene_tensors(g)
    c = g.means.mean(0)
    radius = 3.0 * np.abs(g.means - c).max()
    covs = []
    for a in np.linspace(0, 2 * np.pi, 4, endpoint=False):
        eye = c + radius * np.array([np.cos(a), np.sin(a), 0.6])
        cam = Camera("orbit", look_at(eye, c), intrinsics(120, 120, 80, 60), 160, 120)
        out = render_view(st, cam)
        covs.append(float((out.alphas > 0.5).float().mean()))
        assert out.colors.max() > 0.3  # a visible, coloured donut
    assert all(0.05 < cv < 0.9 for cv in covs), covs
