import numpy as np
import pytest

from gaussdet.errors import ConfigError
from gaussdet.io.detections import Detections, ImageDetections
from gaussdet.vasd.repair import RepairConfig, gaussian_votes, misread_share, repaired_stats, split_groups
from gaussdet.vasd.stats import ViewStats
from gaussdet.vasd.vasd import vasd_from_stats


def _merged_scene():
    """Group 0 merges two objects side by side (x < 0: an apple, x > 0: a book) and group 1
    is one clean apple; two views, boxes around each object's projected centres."""
    rng = np.random.default_rng(0)
    n_a, n_b, n_c = 60, 40, 30
    means = np.concatenate([rng.uniform([-2, 0, 0], [-1, 1, 1], (n_a, 3)), rng.uniform([1, 0, 0], [2, 1, 1], (n_b, 3)),
                            rng.uniform([5, 0, 0], [6, 1, 1], (n_c, 3))])
    ids = np.array([0] * (n_a + n_b) + [1] * n_c, np.int32)
    W, H = 100, 20
    px = np.clip(((means[:, 0] + 3) * 10).astype(np.int32), 0, W - 1)  # x -> column
    py = np.full(len(means), 10, np.int32)
    gid = [np.arange(len(means), dtype=np.int32)] * 2
    stats = ViewStats("m", ["v0", "v1"], [(W, H)] * 2, ids, gid, [px] * 2, [py] * 2,
                      [np.full(len(means), 0.8, np.float32)] * 2, np.ones((2, 2), np.float32),
                      np.full((2, 2, 4), np.nan, np.float32))
    boxes = np.array([[0, 0, 25, 20], [35, 0, 55, 20], [75, 0, 95, 20]], np.float32)  # apple, book, apple
    img = ImageDetections(boxes, np.array([0, 1, 0]), np.ones(3, np.float32), W, H)
    det = Detections(["apple", "book"], {"v0": img, "v1": img})
    return stats, det, means, n_a, n_b


def test_a_merged_group_splits_by_its_votes_and_keeps_clean_groups():
    stats, det, means, n_a, n_b = _merged_scene()
    votes = gaussian_votes(stats, det)
    assert votes.shape == (len(means), 3) and np.allclose(votes.sum(1), 1.6)
    new = split_groups(stats.group_ids, votes, means)
    assert len(np.unique(new[: n_a])) == 1 and len(np.unique(new[n_a : n_a + n_b])) == 1
    assert new[0] != new[n_a]  # the apple and the book are apart
    assert len(np.unique(new)) == 3
    rs = repaired_stats(stats, new)
    v = vasd_from_stats(rs, det)
    apple, book = new[0], new[n_a]
    assert v.ensemble[apple].argmax() == 1 and v.ensemble[book].argmax() == 2
    # before the repair the merged group is mixed: 60 % apple, 40 % book
    v0 = vasd_from_stats(stats, det)
    np.testing.assert_allclose(v0.ensemble[0, 1:], [0.6, 0.4], atol=1e-6)


def test_small_minorities_and_silent_gaussians_do_not_split():
    stats, det, means, n_a, n_b = _merged_scene()
    votes = gaussian_votes(stats, det)
    new = split_groups(stats.group_ids, votes, means, RepairConfig(min_fraction=0.45))
    assert len(np.unique(new)) == 2  # the book holds 40 % < 45 %: no split
    votes[n_a:n_a + n_b] = 0  # the book never voted: its Gaussians follow their nearest voter
    assert len(np.unique(split_groups(stats.group_ids, votes, means))) == 2


def test_repair_config_is_checked():
    with pytest.raises(ConfigError):
        RepairConfig(min_fraction=0.8)
    with pytest.raises(ConfigError):
        RepairConfig(min_size=0)


def test_guards_against_noise_keep_real_merges_and_refuse_scattered_splits():
    """#26: a merged pair of objects (two solid regions, clear votes) still splits under both
    guards; one object whose Gaussians' votes are torn or scattered between two labels
    splits by the plain rule (votes alone) and not under the guard meant for that case."""
    stats, det, means, n_a, n_b = _merged_scene()
    votes = gaussian_votes(stats, det)
    for rc in (RepairConfig(), RepairConfig(min_share=0.6), RepairConfig(min_coherence=0.8)):
        assert len(np.unique(split_groups(stats.group_ids, votes, means, rc))) == 3
    rng = np.random.default_rng(1)
    n = 200
    x = rng.uniform(0, 1, (n, 3))
    ids = np.zeros(n, np.int64)
    torn = np.zeros((n, 3))
    a = rng.random(n) < 0.6
    torn[:, 1] = np.where(a, 0.55, 0.45)  # each Gaussian votes about half and half
    torn[:, 2] = 1 - torn[:, 1]
    plain = RepairConfig(min_coherence=0.0)
    assert len(np.unique(split_groups(ids, torn, x, plain))) == 2
    assert len(np.unique(split_groups(ids, torn, x, RepairConfig(min_share=0.6, min_coherence=0.0)))) == 1
    scattered = np.zeros((n, 3))
    scattered[np.arange(n), np.where(a, 1, 2)] = 1.0  # clear votes, but salt and pepper in space
    assert len(np.unique(split_groups(ids, scattered, x, plain))) == 2
    assert len(np.unique(split_groups(ids, scattered, x))) == 1  # the default guard (0.6)
    assert len(np.unique(split_groups(ids, scattered, x, RepairConfig(min_coherence=0.8)))) == 1
    with pytest.raises(ConfigError):
        RepairConfig(min_share=1.5)


def test_cross_guard_keeps_a_misread_object_whole_and_splits_merged_objects():
    """An object misread from some views: the Gaussians on one side vote mostly for a
    look-alike, but still carry a large share of the object's own label (the views that
    read it right); two merged objects barely vote for each other. The object against
    background (a piece of table) is never judged by the cross share."""
    stats, det, means, n_a, n_b = _merged_scene()
    votes = gaussian_votes(stats, det)
    assert len(np.unique(split_groups(stats.group_ids, votes, means, RepairConfig(max_cross=0.3)))) == 3
    rng = np.random.default_rng(2)
    n = 200
    x = rng.uniform(0, 1, (n, 3))
    side = x[:, 0] > 0.6  # a solid region: the coherence guard lets it through
    misread = np.zeros((n, 3))
    misread[:, 1] = np.where(side, 0.4, 0.8)  # its own label from the views that read it right
    misread[:, 2] = np.where(side, 0.6, 0.2)
    ids = np.zeros(n, np.int64)
    assert len(np.unique(split_groups(ids, misread, x))) == 2
    assert len(np.unique(split_groups(ids, misread, x, RepairConfig(max_cross=0.3)))) == 1
    table = misread.copy()
    table[side] = [0.6, 0.4, 0.0]  # background-dominant side, votes for the object too
    assert len(np.unique(split_groups(ids, table, x, RepairConfig(max_cross=0.3)))) == 2
    with pytest.raises(ConfigError):
        RepairConfig(max_cross=1.5)


@pytest.mark.parametrize("wrong", [2, 0])
def test_misread_guard_judges_the_parts_view_by_view(wrong):
    """Two labels on one group. Misread (wrong = 2) or missed (wrong = 0, background): a side
    seen only from the viewpoints that misread the object (``wrong`` for all of it there,
    label 1 from the others); merged (another object, or the table): each side gets its own
    label in every view. Summed votes split both; the views tell them apart."""
    rng = np.random.default_rng(3)
    n, V = 200, 12
    x = rng.uniform(0, 1, (n, 3))
    side = x[:, 0] > 0.6

    def views(misread):
        gid, lab = [], []
        for v in range(V):
            if misread:  # views 0-3 see the side and misread everything; 4-11 read it right, side hidden
                g = np.arange(n) if v < 4 else np.nonzero(~side)[0]
                lab.append(np.full(len(g), wrong if v < 4 else 1, np.int64))
            else:  # the side is another object (or the table), its label in every view
                g = np.arange(n)
                lab.append(np.where(side, wrong, 1).astype(np.int64))
            gid.append(g)
        return gid, lab, [np.ones(len(g)) for g in gid]

    ids = np.zeros(n, np.int64)
    cfg = RepairConfig(max_misread=0.5)
    for misread, parts in ((True, 1), (False, 2)):
        gid, lab, sig = views(misread)
        votes = np.zeros((n, 3))
        for g, lb, w in zip(gid, lab, sig):
            np.add.at(votes, (g, lb), w)
        assert misread_share(np.zeros(n, np.int64), votes, gid, lab, sig)[0, wrong] == (1.0 if misread else 0.0)
        assert len(np.unique(split_groups(ids, votes, x))) == 2  # unguarded: both split
        assert len(np.unique(split_groups(ids, votes, x, cfg, (gid, lab, sig)))) == parts
    with pytest.raises(ConfigError):
        split_groups(ids, votes, x, cfg)  # the guard needs the views
    with pytest.raises(ConfigError):
        RepairConfig(max_misread=-0.1)


def test_misread_guard_judges_both_ways():
    """A side that takes the largest part's label wherever that label is read (views 0-4,
    its box covering the side too) and another label only where it is not (views 5-11:
    an object under it, boxed when this one is missed): no view in which the side holds its
    label sees the rest vote it, so one way alone keeps it; the way back finds the side
    voting the largest part's label in 5 of the 8 views that read it."""
    rng = np.random.default_rng(4)
    n = 200
    x = rng.uniform(0, 1, (n, 3))
    side = x[:, 0] > 0.6
    gid, lab = [], []
    for v in range(12):
        gid.append(np.arange(n))
        rest = 1 if v < 8 else 0
        lab.append(np.where(side, 1 if v < 5 else 2, rest).astype(np.int64))
    sig = [np.ones(n) for _ in gid]
    votes = np.zeros((n, 3))
    for g, lb, w in zip(gid, lab, sig):
        np.add.at(votes, (g, lb), w)
    ids = np.zeros(n, np.int64)
    assert misread_share(ids, votes, gid, lab, sig)[0, 2] == pytest.approx(5 / 8)
    assert len(np.unique(split_groups(ids, votes, x))) == 2  # unguarded: split
    assert len(np.unique(split_groups(ids, votes, x, RepairConfig(max_misread=0.6), (gid, lab, sig)))) == 1
    assert len(np.unique(split_groups(ids, votes, x, RepairConfig(max_misread=0.7), (gid, lab, sig)))) == 2
