"""Scene-grouped splits: near-identical views stay together, folds and held-out parts are
whole groups, log frames are held out in stretches; and, where the real ARAL photos are
present, that the feature matching groups views of one spot and separates spots."""

from __future__ import annotations

import cv2
import numpy as np

from fieldeval.detection.data import Sample
from fieldeval.detection.scenes import group_folds, homography_inliers, scene_groups, split_by_group
from fieldeval.detection.train import validation_split


def textured(seed: int, shift=(0, 0), size=(240, 320)) -> np.ndarray:
    """A random blob texture (a 'scene'); ``shift`` moves the view over it."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.integers(0, 255, (size[0] + 80, size[1] + 80, 3), dtype=np.uint8), (0, 0), 2)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    dy, dx = 40 + shift[0], 40 + shift[1]
    return np.ascontiguousarray(big[dy:dy + size[0], dx:dx + size[1]])


def img_sample(img, name, group=""):
    return Sample(name, img, np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros(0, bool), img.shape[1], img.shape[0],
                  group=group)


def test_shifted_views_of_one_scene_group_together():
    views = [textured(1), textured(2), textured(1, (10, -15)), textured(3), textured(2, (-20, 5)),
             textured(1, (25, 20))]
    inl = homography_inliers(views)
    assert inl[0, 2] >= 25 and inl[0, 5] >= 25 and inl[1, 4] >= 25
    assert inl[0, 1] < 25 and inl[0, 3] < 25 and inl[1, 3] < 25
    g = scene_groups([img_sample(v, str(i)) for i, v in enumerate(views)])
    assert g.tolist() == [0, 1, 0, 2, 1, 0]


def test_held_out_parts_and_folds_are_whole_groups():
    groups = np.repeat(np.arange(12), [30, 12, 9, 8, 8, 6, 5, 3, 2, 2, 1, 1])
    keep, held = split_by_group(groups, 0.25, seed=0)
    assert set(groups[keep]).isdisjoint(groups[held])
    assert len(keep) + len(held) == len(groups)
    assert 0.2 * len(groups) <= len(held) <= 0.32 * len(groups)
    assert 0 not in set(groups[held])                  # 30 > half the target: stays in training
    assert (split_by_group(groups, 0.25, seed=0)[1] == held).all()
    folds = group_folds(groups, 3, seed=0)
    for g in np.unique(groups):
        assert len(set(folds[groups == g])) == 1
    sizes = np.bincount(folds)
    assert sizes.max() - sizes.min() <= 8


def test_groups_showing_a_rare_condition_go_to_different_folds():
    # three groups show several plants at all (group 1 in half of its images): one per fold
    groups = np.repeat(np.arange(8), [30, 6, 20, 10, 9, 8, 1, 2])
    strata = np.zeros(len(groups), int)
    strata[groups == 2] = 1
    strata[np.flatnonzero(groups == 1)[:3]] = 1
    strata[groups == 6] = 1
    folds = group_folds(groups, 3, seed=0, strata=strata)
    assert sorted(folds[groups == g][0] for g in (1, 2, 6)) == [0, 1, 2]


def test_log_frames_are_held_out_in_stretches():
    samples = [img_sample(np.zeros((4, 4, 3), np.uint8), f"{g}#{i}", group=g) for g in ("a.mcap", "b.mcap")
               for i in range(50)]
    train, val, how = validation_split(samples, 0.2, seed=0)
    assert sorted(train + val) == list(range(100)) and len(val) == 20
    for g in (0, 50):                                  # per log: two stretches of five frames
        v = [i - g for i in val if g <= i < g + 50]
        assert len(v) == 10 and all(k % 5 == 0 for k in v[::5]) and np.all(np.diff(v[:5]) == 1)
    assert validation_split(samples, 0.2, seed=0)[1] == val


def test_real_photos_group_by_spot(aral_tobacco):
    """Spots checked by eye: 2501/2503/2505 one spot (shadow over grass), 2502 another
    (a large blue-green plant), 2686/2700 the yellow plant on grass."""
    from fieldeval.detection.data import read_image

    names = ["2501", "2503", "2505", "2502", "2686", "2700", "2524"]
    s = [img_sample(read_image(aral_tobacco / "images" / f"tobacco_{n}.jpg"), n) for n in names]
    g = scene_groups(s)
    assert g[0] == g[1] == g[2] and g[4] == g[5] and g[3] == g[6]
    assert len({g[0], g[3], g[4]}) == 3


def test_large_sets_verify_only_candidate_pairs():
    from fieldeval.detection.scenes import candidate_pairs

    views = [textured(k % 7, (k // 7, 0), size=(48, 64)) for k in range(21)]
    assert len(candidate_pairs(views)) == 21 * 20 // 2
    pairs = set(candidate_pairs(views, all_pairs_up_to=10, neighbours=2, order_window=1))
    assert len(pairs) < 21 * 20 // 2
    for k in range(14):                               # the nearest thumbnail of a view is its own scene
        assert (k, k + 7) in pairs or (k + 7, k) in pairs
