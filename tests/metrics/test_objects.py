import itertools
import math

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from bevkit.metrics.objects import (fg_ari, fg_ari_batch, masks_to_ids, miou, miou_batch,
                                    paired_difference, summarise)


# -- independent references ------------------------------------------------------------

def _ref_miou(gt: np.ndarray, pred: np.ndarray) -> float:
    """Brute force: boolean masks for IoU, every injective assignment of objects to ids."""
    objs = [g for g in np.unique(gt) if g > 0]
    if not objs:
        return float("nan")
    ids = list(np.unique(pred))
    iou = np.zeros((len(objs), len(ids)))
    for i, g in enumerate(objs):
        for j, p in enumerate(ids):
            a, b = gt == g, pred == p
            iou[i, j] = (a & b).sum() / (a | b).sum()
    # Pad with dummy all-zero columns so objects may stay unmatched when ids run out.
    iou = np.hstack([iou, np.zeros((len(objs), len(objs)))])
    best = max(sum(iou[i, c] for i, c in enumerate(cols))
               for cols in itertools.permutations(range(iou.shape[1]), len(objs)))
    return best / len(objs)


def _random_pair(rng: np.random.Generator, case: int) -> tuple[np.ndarray, np.ndarray]:
    h, w = int(rng.integers(1, 41)), int(rng.integers(1, 41))
    n_gt = int(rng.integers(1, 9))
    gt = rng.integers(0, n_gt + 1, size=(h, w))
    if rng.random() < 0.5:  # blocky objects, closer to real masks than salt-and-pepper
        gt = np.kron(rng.integers(0, n_gt + 1, size=(h // 4 + 1, w // 4 + 1)),
                     np.ones((4, 4), int))[:h, :w]
    kind = case % 5
    if kind == 0:    # independent prediction, more or fewer ids than gt
        pred = rng.integers(0, int(rng.integers(1, 15)), size=(h, w))
    elif kind == 1:  # permuted gt labels (incl. background as a slot)
        perm = rng.permutation(n_gt + 1) + 1
        pred = perm[gt]
    elif kind == 2:  # permuted gt labels with some noise
        pred = (rng.permutation(n_gt + 1) + 3)[gt]
        noise = rng.random((h, w)) < 0.2
        pred[noise] = rng.integers(0, 12, size=int(noise.sum()))
    elif kind == 3:  # merges: fewer ids than objects
        pred = gt // 2 + 5
    else:            # splits: more ids than objects, and arbitrary (negative, huge) label values
        pred = gt * 3 + rng.integers(0, 3, size=(h, w))
        pred = np.array([-7, 10**12, 4, 0, 99, -1, 3, 2**40])[pred % 8] + pred // 8
    return gt, pred


# -- FG-ARI ----------------------------------------------------------------------------

def test_fg_ari_matches_sklearn_on_random_maps():
    rng = np.random.default_rng(0)
    checked = 0
    for case in range(300):
        gt, pred = _random_pair(rng, case)
        fg = gt > 0
        got = fg_ari(gt, pred)
        if not fg.any():
            assert math.isnan(got)
            continue
        want = adjusted_rand_score(gt[fg], pred[fg])
        assert got == pytest.approx(want, abs=1e-12), case
        checked += 1
    assert checked > 250


def test_fg_ari_wide_label_range_and_dtypes():
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 5, size=(30, 30)).astype(np.int16)
    pred = rng.integers(0, 4, size=(30, 30)).astype(np.uint64) * np.uint64(2**62)  # np.unique path
    fg = gt > 0
    assert fg_ari(gt, pred) == pytest.approx(adjusted_rand_score(gt[fg], pred[fg]), abs=1e-12)
    gt8 = np.array([[-128, 127, 127], [5, 5, -3]], dtype=np.int8)
    pred8 = np.array([[127, -128, -128], [0, 0, 1]], dtype=np.int8)
    fg = gt8 > 0
    assert fg_ari(gt8, pred8) == pytest.approx(adjusted_rand_score(gt8[fg], pred8[fg]))


def test_fg_ari_ignores_background_pixels():
    gt = np.array([[0, 0, 1, 1], [0, 0, 2, 2]])
    pred = np.array([[5, 9, 1, 1], [7, 1, 2, 2]])  # background labels are irrelevant
    assert fg_ari(gt, pred) == 1.0


def test_permutation_invariance():
    rng = np.random.default_rng(2)
    for case in range(40):
        gt, pred = _random_pair(rng, case)
        labels, inv = np.unique(pred, return_inverse=True)
        relabel = rng.choice(10**6, size=labels.size, replace=False) - 5000
        pred2 = relabel[inv.reshape(pred.shape)]
        a, b = fg_ari(gt, pred), fg_ari(gt, pred2)
        m, m2 = miou(gt, pred), miou(gt, pred2)
        if np.any(gt > 0):
            assert a == pytest.approx(b, abs=1e-12)
            assert m == pytest.approx(m2, abs=1e-12)
        else:
            assert math.isnan(a) and math.isnan(b) and math.isnan(m) and math.isnan(m2)


def test_perfect_match():
    gt = np.zeros((12, 12), int)
    gt[1:4, 1:5], gt[6:11, 2:4], gt[5:9, 7:12] = 3, 7, 1
    pred = np.array([10, 2, 0, 4, 0, 0, 0, 5])[gt]  # bijective relabel, background -> 10
    assert fg_ari(gt, pred) == 1.0
    assert miou(gt, pred) == 1.0
    assert miou(gt, gt) == 1.0  # pred id 0 is just a label, not background


def test_all_background_is_nan():
    gt = np.zeros((8, 8), int)
    pred = np.arange(64).reshape(8, 8)
    assert math.isnan(fg_ari(gt, pred))
    assert math.isnan(miou(gt, pred))
    assert math.isnan(fg_ari(-np.ones((3, 3), int), np.ones((3, 3), int)))  # gt <= 0 is background


def test_one_object_one_slot():
    gt = np.zeros((10, 10), int)
    gt[2:6, 3:8] = 4
    pred = np.where(gt > 0, 2, 1)
    assert fg_ari(gt, pred) == 1.0
    assert miou(gt, pred) == 1.0
    # one foreground pixel is also "single cluster vs single cluster"
    one = np.zeros((3, 3), int)
    one[1, 1] = 1
    assert fg_ari(one, np.arange(9).reshape(3, 3)) == 1.0


def test_one_object_split_into_two_slots():
    gt = np.zeros((4, 8), int)
    gt[:, :4] = 1                      # 16-pixel object, 16 background pixels
    pred = np.full((4, 8), 3)          # background slot
    pred[:2, :4], pred[2:, :4] = 1, 2  # object split evenly over slots 1 and 2
    # best IoU: 8 / (16 + 8 - 8) = 0.5; the background slot has IoU 0
    assert miou(gt, pred) == 0.5
    want = adjusted_rand_score(gt[gt > 0], pred[gt > 0])
    assert want == 0.0                 # sklearn: one true cluster vs several predicted -> 0
    assert fg_ari(gt, pred) == want
    # If slot 2 also covers the background, its IoU drops to 8 / (16 + 24 - 8) = 0.25.
    pred_bg = np.where(gt > 0, pred, 2)
    assert miou(gt, pred_bg) == 0.5
    assert _ref_miou(gt, pred_bg) == 0.5


def test_merged_objects():
    gt = np.array([[1, 1, 2, 2]])
    pred = np.array([[5, 5, 5, 5]])
    assert fg_ari(gt, pred) == adjusted_rand_score([1, 1, 2, 2], [5, 5, 5, 5]) == 0.0
    assert miou(gt, pred) == 0.25  # one object matched with IoU 0.5, the other unmatched (0)


# -- mIoU ------------------------------------------------------------------------------

def test_miou_matches_brute_force():
    rng = np.random.default_rng(3)
    n = 0
    for case in range(150):
        h, w = int(rng.integers(1, 9)), int(rng.integers(1, 9))
        gt = rng.integers(0, int(rng.integers(1, 5)), size=(h, w))
        pred = rng.integers(0, int(rng.integers(1, 5)), size=(h, w))
        if case % 3 == 0:
            pred = np.where(rng.random((h, w)) < 0.7, gt, pred)  # correlated
        want = _ref_miou(gt, pred)
        got = miou(gt, pred)
        if math.isnan(want):
            assert math.isnan(got)
        else:
            assert got == pytest.approx(want, abs=1e-12), case
            n += 1
    assert n > 100


def test_miou_optimal_not_greedy():
    # obj1 = {0, 4}, obj2 = {2, 3, 5, 6}; id 0 covers all but pixel 2, id 1 is pixel 2.
    # IoU: obj1-id0 2/6, obj1-id1 0, obj2-id0 3/7, obj2-id1 1/4.
    # Greedy (largest IoU first) gives (3/7 + 0) / 2; the optimum is (1/3 + 1/4) / 2.
    gt = np.array([[1, 0, 2, 2, 1, 2, 2]])
    pred = np.array([[0, 0, 1, 0, 0, 0, 0]])
    assert miou(gt, pred) == pytest.approx((1 / 3 + 1 / 4) / 2, abs=1e-12)
    assert _ref_miou(gt, pred) == pytest.approx((1 / 3 + 1 / 4) / 2, abs=1e-12)
    # obj1-5: 2/3, obj1-6: 1/6, obj2-5: 0, obj2-6: 2/4 -> best 2/3 + 1/2
    gt = np.array([[1, 1, 1, 2, 2, 0]])
    pred = np.array([[5, 5, 6, 6, 6, 6]])
    assert miou(gt, pred) == pytest.approx((2 / 3 + 0.5) / 2, abs=1e-12)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        fg_ari(np.zeros((3, 4), int), np.zeros((4, 3), int))
    with pytest.raises(ValueError):
        miou(np.zeros((3, 4), int), np.zeros((4, 3), int))


# -- batches and summaries -------------------------------------------------------------

def test_batch_helpers_and_summarise():
    rng = np.random.default_rng(4)
    gt = rng.integers(0, 4, size=(5, 16, 16))
    pred = rng.integers(0, 6, size=(5, 16, 16))
    gt[2] = 0
    pred[3] = np.where(gt[3] > 0, gt[3], 9)
    a, m = fg_ari_batch(gt, pred), miou_batch(gt, pred)
    assert a.shape == m.shape == (5,)
    for i in range(5):
        if i == 2:
            assert math.isnan(a[i]) and math.isnan(m[i])
        else:
            assert a[i] == fg_ari(gt[i], pred[i])
            assert m[i] == miou(gt[i], pred[i])
    assert a[3] == 1.0 and m[3] == 1.0
    s = summarise(a)
    keep = a[~np.isnan(a)]
    assert s["n"] == 4
    assert s["mean"] == pytest.approx(keep.mean())
    assert s["std"] == pytest.approx(keep.std())
    empty = summarise([float("nan"), float("nan")])
    assert empty["n"] == 0 and math.isnan(empty["mean"]) and math.isnan(empty["std"])
    assert summarise([])["n"] == 0
    with pytest.raises(ValueError):
        fg_ari_batch(gt[0], pred[0])


def test_paired_difference_compares_sample_by_sample_and_skips_unscored_samples():
    rng = np.random.default_rng(6)
    b = rng.uniform(0, 1, 200)  # a wide spread over the samples
    a = b + 0.01 + rng.normal(0, 0.001, 200)  # every sample a little higher
    a[5], b[7] = float("nan"), float("nan")
    d = paired_difference(a, b)
    keep = ~np.isnan(a) & ~np.isnan(b)
    assert d["n"] == 198 and d["mean"] == pytest.approx((a[keep] - b[keep]).mean())
    assert d["se"] == pytest.approx((a[keep] - b[keep]).std(ddof=1) / np.sqrt(198))
    assert d["se"] < 0.001 < summarise(b)["std"] / np.sqrt(198)  # pairing removes the samples' spread
    one = paired_difference([1.0, float("nan")], [0.5, 0.2])
    assert one["n"] == 1 and one["mean"] == 0.5 and math.isnan(one["se"])


# -- masks_to_ids ----------------------------------------------------------------------

def test_masks_to_ids_numpy_shapes_and_values():
    rng = np.random.default_rng(5)
    m = rng.random((2, 3, 7, 1, 8, 9)).astype(np.float32)  # (B, T, K, 1, H, W)
    ids = masks_to_ids(m)
    assert ids.shape == (2, 3, 8, 9)
    assert ids.dtype == np.int64
    np.testing.assert_array_equal(ids, m[:, :, :, 0].argmax(axis=2) + 1)
    assert ids.min() >= 1 and ids.max() <= 7
    ids2 = masks_to_ids(m[:, :, :, 0])  # (B, T, K, H, W)
    np.testing.assert_array_equal(ids, ids2)
    assert masks_to_ids(m[0, 0, :, 0]).shape == (8, 9)  # (K, H, W)
    assert masks_to_ids(m[0, 0]).shape == (8, 9)        # (K, 1, H, W)


def test_masks_to_ids_single_slot_and_explicit_channel():
    m = np.random.default_rng(6).random((4, 1, 5, 6))
    guessed = masks_to_ids(m)                                  # guessed (K=4, 1, H, W)
    assert guessed.shape == (5, 6)
    np.testing.assert_array_equal(guessed, m[:, 0].argmax(axis=0) + 1)
    ids = masks_to_ids(m, channel=False)                       # (N=4, K=1, H, W)
    assert ids.shape == (4, 5, 6) and np.all(ids == 1)
    with pytest.raises(ValueError):
        masks_to_ids(np.zeros((3, 2, 5, 6)), channel=True)
    with pytest.raises(ValueError):
        masks_to_ids(np.zeros((5, 6)))


def test_masks_to_ids_torch():
    torch = pytest.importorskip("torch")
    g = torch.Generator().manual_seed(0)
    m = torch.rand(2, 5, 1, 6, 7, generator=g, requires_grad=True)  # (B, K, 1, H, W)
    ids = masks_to_ids(m)
    assert isinstance(ids, np.ndarray) and ids.shape == (2, 6, 7) and ids.dtype == np.int64
    np.testing.assert_array_equal(ids, m.detach().numpy()[:, :, 0].argmax(axis=1) + 1)
    assert masks_to_ids(m[:, :, 0]).shape == (2, 6, 7)        # (B, K, H, W)
    # torch ids feed straight into the metrics
    gt = torch.from_numpy(ids.copy())
    assert fg_ari(gt, ids) == 1.0 and miou(gt, ids) == 1.0
