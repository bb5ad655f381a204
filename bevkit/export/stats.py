"""Feature statistics in LeRobot's notation (meta/stats.json and each episode's `stats/...`
columns): min, max, mean, std, count and the quantiles q01, q10, q50, q90, q99.

Vectors are reduced over frames (one value per element); images per channel over frames and
pixels, in [0, 1], shaped (C, 1, 1) as LeRobot's normalisation expects. An episode's image
statistics come from at most IMAGE_SAMPLES of its frames, evenly spread (LeRobot samples too).
The dataset's statistics aggregate the episodes': exact for min, max, mean and std; the
quantiles are the frame-weighted mean of the episodes' (what LeRobot's aggregation does).
"""
from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
IMAGE_SAMPLES = 100


def array_stats(x: np.ndarray, axis: tuple[int, ...] | int, keepdims: bool) -> dict[str, np.ndarray]:
    x = x.astype(np.float64)
    out = {"min": x.min(axis=axis, keepdims=keepdims), "max": x.max(axis=axis, keepdims=keepdims),
           "mean": x.mean(axis=axis, keepdims=keepdims), "std": x.std(axis=axis, keepdims=keepdims),
           "count": np.array([x.shape[0]])}
    for key, q in zip(QUANTILE_KEYS, np.quantile(x, QUANTILES, axis=axis, keepdims=keepdims)):
        out[key] = q
    return out


def decode_images(cells: list[dict]) -> np.ndarray:
    """PNG cells {"bytes", "path"} -> (N, H, W, C) uint8."""
    images = []
    for cell in cells:
        img = cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_UNCHANGED)
        images.append(img[..., None] if img.ndim == 2 else img[..., ::-1])
    return np.stack(images)


def episode_stats(table: pa.Table, feats: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """Every numeric and image feature's statistics over one episode's table."""
    out = {}
    n = table.num_rows
    for key, ft in feats.items():
        if ft["dtype"] == "string":
            continue
        column = table.column(key)
        if ft["dtype"] == "image":
            picks = np.unique(np.linspace(0, n - 1, min(n, IMAGE_SAMPLES)).round().astype(int))
            images = decode_images(column.take(pa.array(picks)).to_pylist()) / 255.0  # (N, H, W, C)
            stats = array_stats(images.transpose(0, 3, 1, 2), axis=(0, 2, 3), keepdims=True)
            stats["count"] = np.array([len(picks)])
            out[key] = {k: v.reshape(-1, 1, 1) if k != "count" else v for k, v in stats.items()}
        else:
            values = column.combine_chunks()
            x = np.asarray(values.flatten()).reshape(n, -1) if pa.types.is_fixed_size_list(values.type) \
                else np.asarray(values).reshape(n, 1)
            out[key] = array_stats(x, axis=0, keepdims=False)
    return out


def aggregate(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """The dataset's statistics from its episodes' (see the module's note on the quantiles)."""
    out = {}
    for key in per_episode[0]:
        s = [e[key] for e in per_episode]
        n = np.array([float(e["count"][0]) for e in s])
        w = (n / n.sum()).reshape((-1,) + (1,) * s[0]["mean"].ndim)
        mean = (w * np.stack([e["mean"] for e in s])).sum(axis=0)
        var = (w * np.stack([e["std"] ** 2 + (e["mean"] - mean) ** 2 for e in s])).sum(axis=0)
        agg = {"min": np.min([e["min"] for e in s], axis=0), "max": np.max([e["max"] for e in s], axis=0),
               "mean": mean, "std": np.sqrt(var), "count": np.array([int(n.sum())])}
        for q in QUANTILE_KEYS:
            agg[q] = (w * np.stack([e[q] for e in s])).sum(axis=0)
        out[key] = agg
    return out


def jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()}


__all__ = ["IMAGE_SAMPLES", "QUANTILES", "QUANTILE_KEYS", "aggregate", "array_stats", "episode_stats", "jsonable"]
