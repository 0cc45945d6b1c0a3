import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement
from sklearn.metrics import adjusted_rand_score

from gaussdet.errors import GaussDetError
from gaussdet.grouping import ClusterConfig, FeatureConfig, load_groups
from gaussdet.grouping.build import GroupingConfig, build_groups
from gaussdet.grouping.features import _dedup_against_finer, level_feature, segment_normalize
from gaussdet.grouping.groups import save_groups
from gaussdet.grouping.importers import decode_code_book, import_laga, import_npy, import_opengaussian
from gaussdet.io.scene import load_scene
from gaussdet.masks import load_masks
from gaussdet.masks.classical import classical_masks
from gaussdet.synth.scene import make_scene
from gaussdet.synth.sources import simulated_masks
from gaussdet.synth.write import write_scene


@pytest.fixture(scope="module")
def scene_masks(tmp_path_factory):
    out = tmp_path_factory.mktemp("grp")
    write_scene(make_scene("tiny", seed=7), out, progress=False)
    simulated_masks(out, out / "masks", progress=False)
    return out


def test_segment_normalisation_and_prefixes():
    f = torch.randn(5, 32)
    g = segment_normalize(f, False)
    for a, b in ((0, 16), (16, 24), (24, 32)):
        np.testing.assert_allclose(g[:, a:b].norm(dim=1).numpy(), 1.0, atol=1e-6)
    assert level_feature(f, "l", False).shape == (5, 16) and level_feature(f, "m", False).shape == (5, 24)


def test_dedup_drops_repeated_coarse_masks():
    fine = np.array([0, 0, 1, 1, -1, -1])
    coarse = np.array([0, 0, 1, 1, 1, 1])  # mask 0 equals fine mask 0 -> dropped; mask 1 kept
    np.testing.assert_array_equal(_dedup_against_finer(coarse, fine), [-1, -1, 0, 0, 0, 0])


def test_groups_recover_objects(scene_masks, tmp_path):
    s = load_scene(scene_masks)
    cfg = GroupingConfig(features=FeatureConfig(iterations=150))
    cache = (tmp_path / "features.npz", "key-1")
    g, tm = build_groups(s, scene_masks / "masks", cfg, cache, progress=False)
    gt = np.load(scene_masks / "gt" / "gaussians.npz")["instance_ids"]
    assert set(g.levels) == {"s", "m", "l"}
    save_groups(tmp_path / "groups.npz", g)
    back = load_groups(tmp_path / "groups.npz", len(s.gaussians))
    np.testing.assert_array_equal(back.levels["m"], g.levels["m"])
    assert back.features.shape == (len(s.gaussians), 32) and back.mask_to_cluster["m"].shape[1] == 3
    obj = gt >= 0
    # m groups separate the objects (a loose bound: 150 iterations only)
    assert adjusted_rand_score(gt[obj], g.levels["m"][obj]) > 0.5
    # resuming reuses the saved features (same key), a different key retrains
    g2, _ = build_groups(s, scene_masks / "masks", cfg, cache, progress=False)
    np.testing.assert_array_equal(g2.levels["m"], g.levels["m"])
    assert g2.meta["train_stats"] == {"resumed": True}
    g3, _ = build_groups(s, scene_masks / "masks", cfg, (cache[0], "key-2"), progress=False)
    assert g3.meta["train_stats"] != {"resumed": True}
    gk, _ = build_groups(s, scene_masks / "masks", GroupingConfig(method="kmeans", k=12,
                         features=FeatureConfig(iterations=20), cluster=ClusterConfig()), progress=False)
    assert gk.num_groups("m") == 12


def test_bad_masks(scene_masks, tmp_path):
    s = load_scene(scene_masks)
    (tmp_path / "m").mkdir()
    with pytest.raises(GaussDetError, match="no mask files match"):
        load_masks(tmp_path / "m", s.cameras)
    np.save(tmp_path / "m" / f"{s.cameras[0].name}_s.npy", np.zeros((4, 10, 10), np.float32))
    with pytest.raises(GaussDetError, match="cameras have no mask file"):
        load_masks(tmp_path / "m", s.cameras)
    for c in s.cameras:
        np.save(tmp_path / "m" / f"{c.name}_s.npy", np.zeros((4, 10, 40), np.float32))
    with pytest.raises(GaussDetError, match="does not match camera"):
        load_masks(tmp_path / "m", s.cameras)
    for c in s.cameras:
        np.save(tmp_path / "m" / f"{c.name}_s.npy", np.full((4, 96, 128), -1, np.float32))
    with pytest.raises(GaussDetError, match="level 's' has no masks"):
        build_groups(s, tmp_path / "m", GroupingConfig(features=FeatureConfig(iterations=5)), progress=False)


def test_classical_masks_levels():
    img = np.zeros((40, 60, 3), np.uint8)
    img[:, 30:] = 200
    img[10:20, 5:15] = [255, 0, 0]
    layers = classical_masks(img, min_size=10)
    assert len(layers) == 4 and all(layers[i] for i in range(4))
    assert len(layers[1]) >= len(layers[3])  # s at least as fine as l


def test_importers(tmp_path):
    import math

    n = 10
    # LaGa
    d = tmp_path / "laga" / "point_cloud" / "iteration_31000"
    d.mkdir(parents=True)
    scores = [torch.randn(n, k) for k in (7, 5, 3)]
    torch.save(scores, d / "multi_lvl_seg_scores.pth")
    arr = np.zeros(n, [(f"f_{i}", "f4") for i in range(32)])
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(d / "contrastive_feature_point_cloud.ply"))
    g = import_laga(tmp_path / "laga", n)
    np.testing.assert_array_equal(g.levels["m"], scores[1].argmax(1).numpy())
    assert g.features.shape == (n, 32)
    # OpenGaussian cluster_lang.npz (k1*k2 = unassigned)
    og = tmp_path / "og"
    og.mkdir()
    leaf = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    np.savez(og / "cluster_lang.npz", leaf_feat=np.zeros((9, 512)), leaf_ind=leaf)
    assert import_opengaussian(og, n).levels["0"].tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, -1]
    # OpenGaussian code book: MSB-first, ceil(log2(n)) bits
    ids = np.array([3, 0, 15, 7, 1, 9, 2, 2, 5, 12])
    nbits = math.ceil(math.log2(n))
    bits = ((ids[:, None] >> np.arange(nbits - 1, -1, -1)) & 1).astype(np.uint8).reshape(-1)
    (tmp_path / "cb.bin").write_bytes(np.packbits(bits).tobytes())
    np.testing.assert_array_equal(decode_code_book(tmp_path / "cb.bin", n), ids)
    np.save(tmp_path / "g.npy", ids)
    assert import_npy(tmp_path / "g.npy", n).levels["0"].tolist() == ids.tolist()
    with pytest.raises(GaussDetError, match="groups cover 10 Gaussians but the scene has 11"):
        import_npy(tmp_path / "g.npy", 11)


def test_one_render_a_view_serves_every_level():
    # All levels at once give each level's prototypes and back-projected features as if
    # it were computed alone (a level reads a prefix of the same rendered features).
    from gaussdet.grouping.cluster import level_views
    from gaussdet.grouping.features import view_weights
    from gaussdet.io.cameras import Camera, intrinsics, look_at
    from gaussdet.io.gaussians import GaussianModel
    from gaussdet.render import scene_tensors

    rng = np.random.default_rng(0)
    n = 400
    q = rng.normal(size=(n, 4))
    m = GaussianModel.from_activated(rng.normal(0, 0.4, (n, 3)), rng.uniform(0.03, 0.1, (n, 3)),
                                     q / np.linalg.norm(q, axis=1, keepdims=True), rng.uniform(0.2, 0.9, n),
                                     rgb=np.full((n, 3), 0.5))
    cams = [Camera(f"v{i}", look_at([np.sin(a) * 3, -3 * np.cos(a), 0.5], [0, 0, 0]), intrinsics(30, 30, 16, 12), 32, 24)
            for i, a in enumerate((-0.5, 0.0, 0.5))]
    W = view_weights(scene_tensors(m), cams, progress=False)
    targets = [{lv: np.where(rng.random(32 * 24) < 0.2, -1, rng.integers(0, 6, 32 * 24)) for lv in "sml"}
               for _ in cams[:2]]  # fewer target views than views: the last only back-projects
    f = torch.randn(n, 32, generator=torch.Generator().manual_seed(0))
    views, back = level_views(f, W, targets, list("sml"), False)
    for lv in "sml":
        one, one_back = level_views(f, W, targets, [lv], False)
        np.testing.assert_array_equal(views[lv][0], one[lv][0])
        np.testing.assert_array_equal(views[lv][1], one[lv][1])
        assert torch.equal(back[lv], one_back[lv])
        assert views[lv][0].shape[1] == {"s": 32, "m": 24, "l": 16}[lv] and set(views[lv][1][:, 0]) == {0, 1}
    _, none = level_views(f, W, targets, ["s"], False, rendered=False)
    assert none is None
