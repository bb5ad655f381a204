"""Per-attribute, per-dimension k-means bins (scikit-learn), with a vectorised encode /
decode and the quantisation error measured on the data they were fitted on."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bevkit.stores.io import atomic_write_json, read_json
from bevkit.stores.read import decoding
from bevkit.stores.schema import SchemaError, schema_tag

SCHEMA = "tokenizers"

# attribute -> (frame columns, one per dimension); waypoints pool the 4 waypoints per axis.
ATTRIBUTE_COLUMNS: dict[str, tuple[tuple[str, ...], ...]] = {
    "speed": (("ego_speed",),),
    "light": (("light_hazard",),),
    "waypoints": (("wp1_x", "wp2_x", "wp3_x", "wp4_x"), ("wp1_y", "wp2_y", "wp3_y", "wp4_y")),
    "target_point": (("target_x",), ("target_y",)),
}
DEFAULT_BINS = {"speed": 14, "light": 2, "waypoints": 24, "target_point": 16}
# the route inputs whose mean / std the tokenizer file records beside the bins (`normalisation`)
ROUTE_COLUMNS = [f"route{k}_{n}" for k in (1, 2) for n in ("x", "y", "yaw", "id", "width", "length")]
CATEGORICAL = {"light": np.array([0.0, 1.0])}  # a 0/1 flag: its two "clusters" are the values


class TooFewValues(ValueError):
    """Not enough data (or distinct values) for the bins asked for."""


@dataclass
class AxisBins:
    """Sorted centroids of one dimension; a value's bin is its nearest centroid."""

    centroids: np.ndarray  # (k,) sorted

    def __post_init__(self) -> None:
        self.centroids = np.asarray(self.centroids, dtype=np.float64)
        if self.centroids.ndim != 1 or not len(self.centroids) or np.any(np.diff(self.centroids) <= 0):
            raise ValueError("centroids must be a non-empty, strictly increasing 1-d array")
        self._edges = (self.centroids[1:] + self.centroids[:-1]) / 2  # nearest centroid = between midpoints

    def encode(self, values: np.ndarray) -> np.ndarray:
        return np.searchsorted(self._edges, np.asarray(values, dtype=np.float64)).astype(np.int64)

    def decode(self, ids: np.ndarray) -> np.ndarray:
        return self.centroids[np.asarray(ids)]


MAX_FIT_VALUES = 100_000  # k-means in 1-d needs no more; the error is measured on all values


def fit_axis(values: np.ndarray, k: int, seed: int) -> AxisBins:
    from sklearn.cluster import KMeans

    values = np.asarray(values, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    distinct = np.unique(values)
    if len(values) < k or len(distinct) < k:
        raise TooFewValues(f"{len(values)} values with {len(distinct)} distinct ones cannot fill {k} bins")
    if len(values) > MAX_FIT_VALUES:
        values = np.random.default_rng(seed).choice(values, MAX_FIT_VALUES, replace=False)
    km = KMeans(n_clusters=k, n_init=4, random_state=seed).fit(values[:, None])
    centroids = np.unique(np.sort(km.cluster_centers_.ravel()))
    return AxisBins(centroids)


@dataclass
class Tokenizer:
    """One attribute: a bin set per dimension."""

    name: str
    axes: list[AxisBins]
    error: dict = field(default_factory=dict)  # per axis: mean / max absolute error on the fit data

    @property
    def bins(self) -> list[int]:
        return [len(a.centroids) for a in self.axes]

    def encode(self, values: np.ndarray) -> np.ndarray:
        """(..., D) values -> (..., D) bin ids (D = number of axes; D = 1 may be squeezed)."""
        values = np.asarray(values, dtype=np.float64)
        if len(self.axes) == 1 and (values.ndim == 0 or values.shape[-1] != 1):
            return self.axes[0].encode(values)
        return np.stack([a.encode(values[..., i]) for i, a in enumerate(self.axes)], axis=-1)

    def decode(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids)
        if len(self.axes) == 1 and (ids.ndim == 0 or ids.shape[-1] != 1):
            return self.axes[0].decode(ids)
        return np.stack([a.decode(ids[..., i]) for i, a in enumerate(self.axes)], axis=-1)


@dataclass
class TokenizerSet:
    tokenizers: dict[str, Tokenizer]
    fitted_on: dict  # dataset hash, split, frame count, data hash
    normalisation: dict = field(default_factory=dict)

    def __getitem__(self, name: str) -> Tokenizer:
        return self.tokenizers[name]

    def to_json(self) -> dict:
        return {"schema": schema_tag(SCHEMA), "fitted_on": self.fitted_on, "normalisation": self.normalisation,
                "attributes": {n: {"bins": t.bins, "centroids": [a.centroids.tolist() for a in t.axes],
                                   "error": t.error} for n, t in self.tokenizers.items()}}

    def save(self, path: Path) -> None:
        atomic_write_json(Path(path), self.to_json())

    @classmethod
    def load(cls, path: Path) -> "TokenizerSet":
        path = Path(path)
        if not path.exists():
            raise SchemaError(f"{path}: no tokenizers (run `bevkit fit-tokenizers` first)")
        d = read_json(path)
        if d.get("schema") != schema_tag(SCHEMA):
            raise SchemaError.mismatch(path, d.get("schema"), SCHEMA, "tokenizer ")
        with decoding(path, "tokenizer set"):  # the right tag over a damaged or hand-edited body
            toks = {n: Tokenizer(n, [AxisBins(c) for c in a["centroids"]], a.get("error", {}))
                    for n, a in d["attributes"].items()}
            return cls(toks, d["fitted_on"], d.get("normalisation", {}))


def attribute_values(frames: dict[str, np.ndarray], name: str) -> list[np.ndarray]:
    """The fit data of one attribute, one array per axis."""
    return [np.concatenate([np.asarray(frames[c], dtype=np.float64) for c in cols]) for cols in ATTRIBUTE_COLUMNS[name]]


def fit_tokenizers(frames: dict[str, np.ndarray], bins: dict[str, int], seed: int = 0) -> dict[str, Tokenizer]:
    """k-means per attribute and axis on the given (training) frames, with its error."""
    out = {}
    for name, k in bins.items():
        per_axis = attribute_values(frames, name)
        axes = []
        for i, v in enumerate(per_axis):
            if name in CATEGORICAL:
                if k != len(CATEGORICAL[name]):
                    raise ValueError(f"{name} is a 0/1 flag: it has exactly {len(CATEGORICAL[name])} bins")
                axes.append(AxisBins(CATEGORICAL[name]))
                continue
            try:
                axes.append(fit_axis(v, k, seed))
            except TooFewValues as e:
                raise TooFewValues(f"{name} (axis {i}): {e}; collect more data or ask for fewer bins") from None
        tok = Tokenizer(name, axes)
        for i, (a, v) in enumerate(zip(axes, per_axis)):
            err = np.abs(a.decode(a.encode(v)) - v)
            tok.error[f"axis{i}"] = {"mean_abs": float(err.mean()), "max_abs": float(err.max()),
                                     "min": float(v.min()), "max": float(v.max())}
        out[name] = tok
    return out


def data_hash(frames: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(ATTRIBUTE_COLUMNS):
        for cols in ATTRIBUTE_COLUMNS[name]:
            for c in cols:
                h.update(np.ascontiguousarray(np.asarray(frames[c], dtype=np.float64)).tobytes())
    return h.hexdigest()[:16]


def describe(ts: TokenizerSet) -> list[str]:
    lines = []
    for name, tok in ts.tokenizers.items():
        for i, axis in enumerate(tok.axes):
            e = tok.error.get(f"axis{i}", {})
            c = axis.centroids
            shown = ", ".join(f"{x:.2f}" for x in (c if len(c) <= 8 else np.r_[c[:4], c[-3:]]))
            if len(c) > 8:
                shown = shown.replace(f"{c[3]:.2f}, ", f"{c[3]:.2f}, ..., ", 1)
            lines.append(f"{name}[{i}] {len(c):2d} bins [{shown}]  error mean {e.get('mean_abs', float('nan')):.3f} "
                         f"max {e.get('max_abs', float('nan')):.3f}  (data {e.get('min', 0):.2f}..{e.get('max', 0):.2f})")
    return lines
