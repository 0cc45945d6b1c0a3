import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from gaussdet.errors import GaussDetError
from gaussdet.io.gaussians import MAX_OPACITY_LOGIT, SH_C0, GaussianModel, read_ply, write_ply
from tests.helpers import blob_model


@pytest.mark.parametrize("deg", [0, 1, 2, 3])
def test_ply_round_trip_every_sh_degree(tmp_path, deg):
    m = blob_model(50, seed=deg, sh_degree=deg, extra={"mask": np.zeros(50, np.float32)})
    write_ply(tmp_path / "a.ply", m)
    r = read_ply(tmp_path / "a.ply")
    assert r.sh_degree == deg
    assert len(PlyData.read(str(tmp_path / "a.ply"))["vertex"].properties) == 3 + 3 + 3 + 3 * ((deg + 1) ** 2 - 1) + 8 + 1
    for a in ("means", "log_scales", "quats_raw", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(r, a), getattr(m, a))
    np.testing.assert_array_equal(r.extra["mask"], m.extra["mask"])
    write_ply(tmp_path / "b.ply", r)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_f_rest_is_channel_major(tmp_path):
    # f_rest[c * (K-1) + (k-1)] is channel c, basis k (INRIA save_ply layout).
    n = 2
    props = [(p, "f4") for p in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"]]
    props += [(f"f_rest_{i}", "f4") for i in range(9)]
    props += [(p, "f4") for p in ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]]
    arr = np.zeros(n, props)
    for i in range(9):
        arr[f"f_rest_{i}"] = i
    arr["rot_0"] = 1
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "c.ply"))
    r = read_ply(tmp_path / "c.ply")
    assert r.sh.shape == (2, 4, 3) and r.normals is None
    # channel 0 (R) holds f_rest_0..2 for bases 1..3; channel 1 (G) f_rest_3..5
    np.testing.assert_array_equal(r.sh[0, 1:, 0], [0, 1, 2])
    np.testing.assert_array_equal(r.sh[0, 1:, 1], [3, 4, 5])
    np.testing.assert_array_equal(r.sh[0, 1:, 2], [6, 7, 8])


def test_activations(tmp_path):
    m = GaussianModel.from_activated(np.zeros((1, 3)), [[0.1, 0.2, 0.3]], [[2.0, 0, 0, 0]], [0.25], rgb=[[0.5, 1.0, 0.0]])
    np.testing.assert_allclose(m.opacities, [0.25], rtol=1e-6)
    np.testing.assert_allclose(m.scales, [[0.1, 0.2, 0.3]], rtol=1e-6)
    np.testing.assert_allclose(m.quats, [[1, 0, 0, 0]])
    np.testing.assert_allclose(m.sh[0, 0], [0, 0.5 / SH_C0, -0.5 / SH_C0], rtol=1e-6)
    np.testing.assert_allclose(m.rgb_dc, [[0.5, 1.0, 0.0]], atol=1e-6)


def test_real_donut_ply(fixtures):
    m = read_ply(fixtures / "donut_3dgs" / "fused.ply")
    assert len(m) == 45624 and m.sh_degree == 0 and m.normals is None and m.extra == {}
    assert np.isfinite(m.means).all() and 0 < m.opacities.mean() < 1


def test_laga_and_opengaussian_extra_properties_are_exposed(tmp_path):
    n = 5
    extra = {"mask": np.zeros(n, np.float32)}
    extra.update({f"ins_feat_{c}": np.full(n, i, np.float32) for i, c in enumerate(["r", "g", "b", "r2", "g2", "b2"])})
    extra.update({c: np.full(n, 7, np.uint8) for c in ("red", "green", "blue")})
    write_ply(tmp_path / "x.ply", blob_model(n, extra=extra))
    r = read_ply(tmp_path / "x.ply")
    assert set(r.extra) == set(extra) and r.extra["red"].dtype == np.uint8


def _bad(tmp_path, name, content: bytes):
    p = tmp_path / name
    p.write_bytes(content)
    return p


def test_bad_ply_inputs_name_file_and_problem(tmp_path):
    with pytest.raises(GaussDetError, match=r"not a readable PLY"):
        read_ply(_bad(tmp_path, "junk.ply", b"hello world\n"))
    good = tmp_path / "good.ply"
    write_ply(good, blob_model(100))
    data = good.read_bytes()
    with pytest.raises(GaussDetError, match="trunc.ply.*not a readable PLY"):
        read_ply(_bad(tmp_path, "trunc.ply", data[: len(data) // 2]))
    arr = np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "pts.ply"))
    with pytest.raises(GaussDetError, match="missing properties .*opacity"):
        read_ply(tmp_path / "pts.ply")
    with pytest.raises(GaussDetError, match="file not found"):
        read_ply(tmp_path / "nope.ply")


def test_nan_gaussians_reported_and_dropped_on_request(tmp_path):
    m = blob_model(20)
    m.means[3, 0] = np.nan
    m.log_scales[5, 1] = -np.inf
    m.opacity_logits[7] = np.inf  # fully opaque, as some converters write it: clamped, kept (#42)
    m.opacity_logits[9] = -np.inf  # fully transparent: the same
    write_ply(tmp_path / "n.ply", m)
    with pytest.raises(GaussDetError, match="2 of 20 Gaussians have NaN or Inf values, or a log scale"):
        read_ply(tmp_path / "n.ply")
    kept = read_ply(tmp_path / "n.ply", drop_invalid=True)
    assert len(kept) == 18
    np.testing.assert_allclose(kept.opacity_logits[[5, 7]], [MAX_OPACITY_LOGIT, -MAX_OPACITY_LOGIT], rtol=1e-6)
