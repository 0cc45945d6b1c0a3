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

    n = 400
    rng, W = _random_views(n)
    targets = [{lv: np.where(rng.random(32 * 24) < 0.2, -1, rng.integers(0, 6, 32 * 24)) for lv in "sml"}
               for _ in W[:2]]  # fewer target views than views: the last only back-projects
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


def _random_views(n=400, seed=0):
    from gaussdet.grouping.weights import view_weights
    from gaussdet.io.cameras import Camera, intrinsics, look_at
    from gaussdet.io.gaussians import GaussianModel
    from gaussdet.render import scene_tensors

    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    m = GaussianModel.from_activated(rng.normal(0, 0.4, (n, 3)), rng.uniform(0.03, 0.1, (n, 3)),
                                     q / np.linalg.norm(q, axis=1, keepdims=True), rng.uniform(0.2, 0.9, n),
                                     rgb=np.full((n, 3), 0.5))
    cams = [Camera(f"v{i}", look_at([np.sin(a) * 3, -3 * np.cos(a), 0.5], [0, 0, 0]), intrinsics(30, 30, 16, 12), 32, 24)
            for i, a in enumerate((-0.5, 0.0, 0.5))]
    return rng, view_weights(scene_tensors(m), cams, progress=False)


def test_view_weights_vote_reads_the_label_under_each_centre():
    # out[i, j] += (sum_p W[p, i]) [label[centre_i] == cand[i, j]], against the dense W
    rng, W = _random_views()
    n = W[0].shape[1]
    cand = rng.integers(0, 5, (n, 2))
    for w in W:
        labels = rng.integers(-1, 5, w.shape[0])
        dense = torch.zeros(w.shape[0], n)
        dense[:, w.cols] = w.W.to_dense()
        centre = np.full(n, -1)
        centre[w.cols.numpy()] = w.centres
        lab = np.where(centre >= 0, labels[np.maximum(centre, 0)], -1)
        expect = dense.sum(0).numpy()[:, None] * (lab[:, None] == cand)
        got = w.vote(labels, cand, np.zeros((n, 2)))
        np.testing.assert_allclose(got, expect, rtol=1e-5, atol=1e-6)
        assert got[np.setdiff1d(np.arange(n), w.cols.numpy())].sum() == 0  # unseen Gaussians get nothing
    from gaussdet.grouping.weights import ViewWeights

    with pytest.raises(ValueError, match="centres"):
        ViewWeights(W[0].W.to_sparse_coo().coalesce()).vote(labels, cand, np.zeros((n, 2)))


def test_centre_pixels_are_the_renderers_floored_centres():
    from gaussdet.grouping.weights import centre_pixels
    from gaussdet.io.cameras import Camera, intrinsics, look_at
    from gaussdet.io.gaussians import GaussianModel
    from gaussdet.render import render_view, scene_tensors

    rng = np.random.default_rng(4)
    n = 300
    q = rng.normal(size=(n, 4))
    m = GaussianModel.from_activated(rng.normal(0, 1.0, (n, 3)), rng.uniform(0.03, 0.1, (n, 3)),
                                     q / np.linalg.norm(q, axis=1, keepdims=True), rng.uniform(0.2, 0.9, n),
                                     rgb=np.full((n, 3), 0.5))
    cam = Camera("v", look_at([0.3, -2.5, 0.8], [0, 0, 0]), intrinsics(40, 40, 24, 16), 48, 32)
    r = render_view(scene_tensors(m), cam)
    m2 = r.means2d.numpy().astype(np.float64)
    inside = (m2[:, 0] >= 0) & (m2[:, 0] < 48) & (m2[:, 1] >= 0) & (m2[:, 1] < 32) & (r.radii.numpy()[:, 0] > 0)
    c = centre_pixels(cam, m.means.astype(np.float64))
    expect = np.floor(m2[:, 1]) * 48 + np.floor(m2[:, 0])
    near_edge = (np.abs(m2 - np.round(m2)) < 1e-4).any(1)  # float32 against float64 at a pixel border
    ok = inside & ~near_edge
    assert ok.sum() > 50 and (c[ok] == expect[ok]).all()
    assert (c[(r.radii.numpy()[:, 0] > 0) & ~inside & ~near_edge] == -1).all()


def test_nearest_centres_orders_as_argmax():
    from gaussdet.grouping.cluster import nearest_centres

    rng = np.random.default_rng(1)
    gf = rng.normal(size=(1000, 8)).astype(np.float32)
    c = rng.normal(size=(7, 8)).astype(np.float32)
    c[3] = c[5]  # a tie: the lower index first, as argmax
    sim = gf @ c.T
    np.testing.assert_array_equal(nearest_centres(gf, c, 1, chunk=128)[:, 0], sim.argmax(1))
    two = nearest_centres(gf, c, 2, chunk=100)
    np.testing.assert_array_equal(two[:, 0], sim.argmax(1))
    np.testing.assert_array_equal(sim[np.arange(1000), two[:, 1]], np.sort(sim, 1)[:, -2])
    assert not (two[:, 1] == two[:, 0]).any()


def test_masks_choose_between_the_two_nearest_centres():
    # A Gaussian nearer centre A in feature but blending only into masks clustered as B goes
    # to B with two candidates, stays with A with one; Gaussians seen in no clustered mask
    # keep the nearest.
    from gaussdet.grouping.cluster import mask_votes

    rng, W = _random_views()
    n = W[0].shape[1]
    hw = W[0].shape[0]
    targets = [{"m": np.where(np.arange(hw) < hw // 2, 0, 1)} for _ in W]  # two masks a view
    index = np.array([[v, k] for v in range(len(W)) for k in (0, 1)])
    labels = np.array([1, 0] * len(W))  # mask 0 -> cluster 1, mask 1 -> cluster 0
    cand = np.tile([0, 1], (n, 1))
    votes = mask_votes(W, targets, "m", index, labels, cand)
    expect = np.zeros((n, 2))
    for w, t in zip(W, targets):
        w.vote(np.where(t["m"] == 0, 1, 0), cand, expect)
    np.testing.assert_allclose(votes, expect)
    # noise masks (-1) vote for nobody
    assert mask_votes(W, targets, "m", index, np.full(len(index), -1), cand).sum() == 0
    # fewer target views than views: only those vote
    one = mask_votes(W, targets[:1], "m", index[:2], labels[:2], cand)
    np.testing.assert_allclose(one, W[0].vote(np.where(targets[0]["m"] == 0, 1, 0), cand, np.zeros((n, 2))))


def test_group_gaussians_one_candidate_is_the_nearest_centre(scene_masks):
    from gaussdet.grouping.build import prepare_targets
    from gaussdet.grouping.cluster import group_gaussians, level_views
    from gaussdet.grouping.weights import view_weights
    from gaussdet.render import scene_tensors

    s = load_scene(scene_masks)
    ms = load_masks(scene_masks / "masks", s.cameras, max_side=60)
    cams = [c.scaled(ms.width / c.width) for c in s.cameras]
    W = view_weights(scene_tensors(s.gaussians), cams, progress=False)
    # features that cluster: one random direction per object (and one for the rest), plus noise
    gt = np.load(scene_masks / "gt" / "gaussians.npz")["instance_ids"]
    gen = torch.Generator().manual_seed(3)
    f = torch.randn(int(gt.max()) + 2, 32, generator=gen)[torch.as_tensor(gt + 1)]
    f = f + 0.3 * torch.randn(f.shape, generator=gen)
    tg, lv = prepare_targets(ms, s.cameras, FeatureConfig(), dedup=False)
    near = group_gaussians(f, W, tg, lv, False, ClusterConfig(vote_candidates=1), progress=False)
    voted = group_gaussians(f, W, tg, lv, False, ClusterConfig(), progress=False)
    _, back = level_views(f, W, tg, lv, False)
    moves = 0
    for level in lv:
        gf = back[level].numpy()
        np.testing.assert_array_equal(near.levels[level], np.argmax(gf @ near.centers[level].T, 1))
        np.testing.assert_array_equal(voted.centers[level], near.centers[level])
        sim = gf @ near.centers[level].T
        second = np.sort(sim, 1)[:, -2] if sim.shape[1] > 1 else sim[:, 0]
        moved = voted.levels[level] != near.levels[level]
        moves += int(moved.sum())
        # a Gaussian only ever moves to its second-nearest centre
        np.testing.assert_array_equal(sim[np.flatnonzero(moved), voted.levels[level][moved]], second[moved])
    assert moves > 0  # the masks did overrule the features somewhere
    assert near.meta["vote_candidates"] == 1 and voted.meta["vote_candidates"] == 2
    with pytest.raises(Exception, match="vote_candidates"):
        ClusterConfig(vote_candidates=0)


def test_views_without_masks_feed_the_rendered_assignment(scene_masks, tmp_path):
    """A budget's left-out cameras (no masks there) still feed each Gaussian's rendered
    feature: the features and the clustered masks are the model views' alone, and the groups
    come closer to the objects."""
    from dataclasses import replace

    from gaussdet.eval.groups import group_quality

    s = load_scene(scene_masks)
    model, rest = s.cameras[::2], s.cameras[1::2]
    masks = tmp_path / "m"
    masks.mkdir()
    for c in model:  # only the model views have mask files
        (masks / f"{c.name}_s.npy").write_bytes((scene_masks / "masks" / f"{c.name}_s.npy").read_bytes())
    sm = replace(s, cameras=model)
    cfg = GroupingConfig(features=FeatureConfig(iterations=150))
    alone, _ = build_groups(sm, masks, cfg, progress=False)
    more, _ = build_groups(sm, masks, cfg, progress=False, extra_cameras=rest)
    np.testing.assert_array_equal(more.features, alone.features)
    for lv in ("s", "m", "l"):
        np.testing.assert_array_equal(more.mask_to_cluster[lv], alone.mask_to_cluster[lv])
    assert alone.meta["feature_views"] == len(model) and more.meta["feature_views"] == len(s.cameras)
    gt = np.load(scene_masks / "gt" / "gaussians.npz")["instance_ids"]
    q = {k: np.mean([group_quality(g.levels[lv], gt)["mean_object_best_match_iou"] for lv in ("s", "m", "l")])
         for k, g in (("alone", alone), ("more", more))}
    assert q["more"] > q["alone"]
    with pytest.raises(Exception, match="feature_views"):
        GroupingConfig(feature_views="some")
