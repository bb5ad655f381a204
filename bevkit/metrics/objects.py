"""Forecasting metrics on per-pixel instance ids: FG-ARI and mIoU (DESIGN.md "Forecasting metrics").

Both metrics compare one frame of ground-truth instance ids with one frame of predicted slot ids,
each an integer array of shape (H, W).

Conventions
-----------
* Ground truth: id ``<= 0`` is background, every distinct id ``> 0`` is one object.
* Prediction: every id is an arbitrary segment label. Its value carries no meaning (in particular
  ``0`` is *not* background in a prediction); only which pixels share a label matters.
  :func:`masks_to_ids` produces ``slot index + 1`` so no slot ever gets the id 0.
* Undefined values are ``NaN`` (never 0 or 1), and :func:`summarise` leaves them out of the mean.

``fg_ari(gt, pred)``
    Adjusted Rand index over the ground-truth foreground pixels, equal to
    ``sklearn.metrics.adjusted_rand_score(gt[gt > 0], pred[gt > 0])`` (same pair-counting formula
    as scikit-learn >= 1.4), computed from a contingency table built with ``np.bincount``.

    - no foreground pixel: ``NaN``;
    - both labelings put every foreground pixel in a single cluster (one gt object covered by one
      predicted id, a single foreground pixel, ...): ``1.0`` (sklearn's "full agreement" case);
    - more generally the two labelings partition the foreground identically: ``1.0``;
    - one gt object split over several predicted ids: ``0.0`` (sklearn gives exactly 0 because
      the expected index equals the index; likewise several gt objects merged into one id);
    - otherwise the ARI, which may be negative.

``miou(gt, pred)``
    Hungarian matching (``scipy.optimize.linear_sum_assignment``, maximising total IoU) of every gt
    object to a distinct predicted id; the candidates are *all* ids present in ``pred`` anywhere in
    the frame, including a segment that mostly covers background (its background pixels enlarge
    its union and so lower its IoU). The score is the mean IoU over gt objects; an object left
    without a partner (more objects than predicted ids) counts 0. No gt object: ``NaN``.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["fg_ari", "fg_ari_batch", "masks_to_ids", "miou", "miou_batch", "summarise"]

# Integer ids are counted in a dense np.bincount table when the product of the two id ranges is
# at most this (or 4x the pixel count, if larger); otherwise each array is factorised first, with a
# bincount look-up table for ranges up to this size (or 2x the pixel count) and np.unique beyond.
_DENSE_RANGE = 1 << 16


def _as_numpy(x: Any) -> np.ndarray:
    """numpy view of a numpy array, a torch tensor (any device) or anything array-like."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch.Tensor, without importing torch
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _int_range(x: np.ndarray) -> tuple[int, int] | None:
    """(min, max) of a non-empty integer/bool array whose values fit np.intp, else None."""
    if x.dtype == bool or np.issubdtype(x.dtype, np.integer):
        lo, hi = int(x.min()), int(x.max())
        if hi <= np.iinfo(np.intp).max:
            return lo, hi
    return None


def _factorise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compact codes 0..k-1 of a flat label array, in sorted label order; return (codes, labels)."""
    r = _int_range(x)
    if r is not None and r[1] - r[0] < max(_DENSE_RANGE, 2 * x.size):
        shifted = x.astype(np.intp) - r[0]
        present = np.bincount(shifted, minlength=r[1] - r[0] + 1) > 0
        lut = np.cumsum(present, dtype=np.intp) - 1
        return lut[shifted], np.flatnonzero(present) + r[0]
    labels, codes = np.unique(x, return_inverse=True)
    return codes.reshape(-1).astype(np.intp, copy=False), labels


def _contingency(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Co-occurrence counts of the labels of two flat, non-empty arrays of one length.

    Returns ``(table, a_labels)``: an int64 (ka, kb) table with one row per distinct value of ``a``
    (sorted; ``a_labels`` holds them) and one column per distinct value of ``b``.
    """
    ra, rb = _int_range(a), _int_range(b)
    if ra is not None and rb is not None:
        na, nb = ra[1] - ra[0] + 1, rb[1] - rb[0] + 1
        if na * nb <= max(_DENSE_RANGE, 4 * a.size):
            # Small label ranges: count the shifted id pairs directly, then drop absent labels.
            ai, bi = a.astype(np.intp, copy=False), b.astype(np.intp, copy=False)
            code = (ai - ra[0]) * nb + (bi - rb[0])
            table = np.bincount(code, minlength=na * nb).reshape(na, nb)
            rows = np.flatnonzero(table.any(axis=1))
            cols = table.any(axis=0)
            return table[rows][:, cols].astype(np.int64, copy=False), rows + ra[0]
    ca, a_labels = _factorise(a)
    cb, b_labels = _factorise(b)
    kb = b_labels.size
    table = np.bincount(ca * kb + cb, minlength=a_labels.size * kb)
    return table.reshape(a_labels.size, kb).astype(np.int64, copy=False), a_labels


def _check_pair(gt: Any, pred: Any) -> tuple[np.ndarray, np.ndarray]:
    gt, pred = _as_numpy(gt), _as_numpy(pred)
    if gt.shape != pred.shape:
        raise ValueError(f"gt and pred shapes differ: {gt.shape} vs {pred.shape}")
    return gt.reshape(-1), pred.reshape(-1)


def _frame_tables(gt: Any, pred: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(whole-frame contingency table, its gt-object rows) of one frame; None without foreground.
    Label 0 collects all background pixels (gt <= 0); its row is the one dropped."""
    gt, pred = _check_pair(gt, pred)
    fg = gt > 0
    if not fg.any():
        return None
    table, labels = _contingency(gt if gt.min() >= 0 else np.where(fg, gt, 0), pred)
    return table, (table[1:] if labels[0] == 0 else table)


def fg_ari(gt: np.ndarray, pred: np.ndarray) -> float:
    """Foreground adjusted Rand index of one frame; see the module docstring for edge cases."""
    tables = _frame_tables(gt, pred)
    if tables is None:
        return float("nan")
    # Columns of ids seen only on background are all zero in the object rows and change no sum.
    table = tables[1]
    n = int(table.sum())
    # Ordered-pair counts (i != j), as in sklearn.metrics.cluster.pair_confusion_matrix.
    sum_sq = int(np.square(table).sum())
    rows_sq = int(np.square(table.sum(axis=1)).sum())
    cols_sq = int(np.square(table.sum(axis=0)).sum())
    tp = sum_sq - n                    # same gt object, same predicted id
    fp = cols_sq - sum_sq              # different gt objects, same predicted id
    fn = rows_sq - sum_sq              # same gt object, different predicted ids
    tn = n * n - rows_sq - cols_sq + sum_sq
    # Python ints: exact, and no int64 overflow on large frames.
    if fn == 0 and fp == 0:
        return 1.0
    return 2.0 * (tp * tn - fn * fp) / ((tp + fn) * (fn + tn) + (tp + fp) * (fp + tn))


def miou(gt: np.ndarray, pred: np.ndarray) -> float:
    """Mean IoU of gt objects after Hungarian matching to predicted ids (see module docstring)."""
    tables = _frame_tables(gt, pred)
    if tables is None:
        return float("nan")
    table, inter = tables
    gt_area = inter.sum(axis=1)
    pred_area = table.sum(axis=0)
    iou = inter / (gt_area[:, None] + pred_area[None, :] - inter)
    rows, cols = linear_sum_assignment(iou, maximize=True)
    return float(iou[rows, cols].sum() / iou.shape[0])


def _batch(fn, gt: Any, pred: Any) -> np.ndarray:
    gt, pred = _as_numpy(gt), _as_numpy(pred)
    if gt.shape != pred.shape or gt.ndim < 3:
        raise ValueError(f"expected two (N, H, W) arrays of one shape: {gt.shape}, {pred.shape}")
    gt = gt.reshape(gt.shape[0], -1)
    pred = pred.reshape(pred.shape[0], -1)
    return np.array([fn(g, p) for g, p in zip(gt, pred)], dtype=np.float64).reshape(len(gt))


def fg_ari_batch(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """:func:`fg_ari` of each frame of (N, H, W) gt and pred; (N,) float64, NaN where undefined."""
    return _batch(fg_ari, gt, pred)


def miou_batch(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """:func:`miou` of each frame of (N, H, W) gt and pred; (N,) float64, NaN where undefined."""
    return _batch(miou, gt, pred)


def summarise(values: Any) -> dict[str, float | int]:
    """``{"mean", "std", "n"}`` of the non-NaN values (population std, ddof=0).

    ``n`` is the number of values kept; with none kept, mean and std are NaN.
    """
    v = _as_numpy(values).astype(np.float64).reshape(-1)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def paired_difference(a: Any, b: Any) -> dict[str, float | int]:
    """``{"mean", "se", "n"}`` of ``a - b`` over the samples where both are scored (not NaN):
    two rows on the same samples compared sample by sample, with the standard error of the mean
    difference (ddof=1), which is far smaller than either row's spread over the samples."""
    d = _as_numpy(a).astype(np.float64).reshape(-1) - _as_numpy(b).astype(np.float64).reshape(-1)
    d = d[~np.isnan(d)]
    if d.size < 2:
        return {"mean": float(d.mean()) if d.size else float("nan"), "se": float("nan"), "n": int(d.size)}
    return {"mean": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(d.size)), "n": int(d.size)}


def masks_to_ids(masks: Any, channel: bool | None = None) -> np.ndarray:
    """Per-pixel slot ids from soft slot masks: ``argmax`` over the slot axis, plus 1.

    ``masks`` is (..., K, 1, H, W) or (..., K, H, W), a numpy array or a torch tensor (any device,
    gradients ignored). Returns an int64 numpy array (..., H, W) with values in 1..K: the id is the
    slot index + 1, so 0 never appears and never means background. The ids are arbitrary labels
    (slot order is not tied to any object), which is all FG-ARI and mIoU need. Ties go to the lowest
    slot index.

    ``channel`` says whether axis -3 is a singleton mask channel. ``None`` (default) guesses: yes
    when the input has at least 4 dims and axis -3 has size 1. The guess is wrong for a
    (N, K=1, H, W) input meaning N frames of one slot; pass ``channel=False`` there.
    """
    m = _as_numpy(masks)
    if channel is None:
        channel = m.ndim >= 4 and m.shape[-3] == 1
    if channel:
        if m.ndim < 4 or m.shape[-3] != 1:
            raise ValueError(f"expected (..., K, 1, H, W) masks, got shape {m.shape}")
        m = m[..., 0, :, :]
    if m.ndim < 3:
        raise ValueError(f"expected (..., K, H, W) masks, got shape {m.shape}")
    if m.shape[-3] == 0:
        raise ValueError("masks have no slot (K == 0)")
    return np.argmax(m, axis=-3).astype(np.int64) + 1
