"""The tokenize stage (`bevkit fit-tokenizers`): the route-level split and the k-means tokenizers
(training split only)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from bevkit.data.attributes import object_vectors
from bevkit.stages.base import HashOf, RunContext, Stage, StageResult
from bevkit.stores import layout
from bevkit.stores.dataset import TOKENIZE, Dataset
from bevkit.stores.io import read_parquet
from bevkit.stores.manifest import prepare_stage
from bevkit.stores.schema import SchemaError
from bevkit.tokenize.kmeans import DEFAULT_BINS, ROUTE_COLUMNS, TokenizerSet, data_hash, describe, fit_tokenizers
from bevkit.tokenize.split import parse_fractions, save_split, split_routes

STAGE = TOKENIZE


def fit(root: Path, bins: dict[str, int] | None = None, split: tuple[float, float, float] = (0.94, 0.03, 0.03),
        split_seed: int = 0, seed: int = 0, force: bool = False) -> TokenizerSet:
    root = Path(root)
    ds = Dataset(root)
    bins = {**DEFAULT_BINS, **(bins or {})}
    if any(k < 1 for k in bins.values()):
        raise ValueError(f"bin counts must be positive, got {bins}")
    dataset = ds.collect_entry()["params_hash"]
    params = {"bins": bins, "split": list(split), "split_seed": split_seed, "seed": seed, "collect": dataset}

    def clear() -> None:
        ds.tokenizers_path.unlink(missing_ok=True)
        ds.split_path.unlink(missing_ok=True)

    # the episodes' files first: a damaged one is refused before --force clears anything
    routes = ds.episode_routes()
    assignment = split_routes(list(routes.values()), split, split_seed)
    train = [e for e, r in routes.items() if assignment[r] == "train"]
    tables = [read_parquet(layout.episode_dir(root, e) / "frames.parquet", "frames") for e in train]
    manifest = prepare_stage(root, STAGE, params, force, clear, inputs={"collect": dataset})
    save_split(ds.split_path, assignment, split, split_seed, dataset)
    frames = pa.concat_tables(tables) if tables else None
    if frames is None or frames.num_rows == 0:
        raise SchemaError("the training split holds no frames")
    cols = {c: np.asarray(frames[c]) for c in frames.column_names}
    toks = fit_tokenizers(cols, bins, seed)
    fitted_on = {"dataset": dataset, "split": "train", "episodes": len(train), "frames": frames.num_rows,
                 "data_hash": data_hash(cols)}
    ts = TokenizerSet(toks, fitted_on, normalisation=_normalisation(root, train, cols))
    ts.save(ds.tokenizers_path)
    manifest.complete(STAGE, counts={"train_episodes": len(train), "train_frames": frames.num_rows,
                                     "splits": {s: sum(v == s for v in assignment.values()) for s in ("train", "val", "test")}})
    return ts


def _normalisation(root: Path, train: list[str], cols: dict[str, np.ndarray]) -> dict:
    """Mean / std of the continuous inputs on the training split."""
    route = np.column_stack([cols[c] for c in ROUTE_COLUMNS])
    vecs = []
    for e in train:
        d = layout.episode_dir(root, e)
        n = read_parquet(d / "frames.parquet", "frames", columns=["frame"]).num_rows
        v, c = object_vectors(read_parquet(d / "actors.parquet", "actors"), n)
        vecs.append(v[np.arange(v.shape[1])[None, :] < c[:, None]])
    obj = np.concatenate(vecs) if vecs else np.zeros((0, 6))
    stats = {"route": {"mean": route.mean(0).tolist(), "std": np.maximum(route.std(0), 1e-6).tolist()}}
    if len(obj):
        stats["attributes"] = {"mean": obj.mean(0).tolist(), "std": np.maximum(obj.std(0), 1e-6).tolist()}
    return stats


@dataclass(frozen=True)
class TokenizeConfig:
    """The split by route and the k-means tokenizers."""
    speed_bins: int = 14
    waypoint_bins: int = 24  # per axis
    target_bins: int = 16  # per axis
    split: str = "94/3/3"  # train/val/test shares, by route
    split_seed: int = 0
    seed: int = 0  # k-means

    def __post_init__(self) -> None:
        for name in ("speed_bins", "waypoint_bins", "target_bins"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive count, got {getattr(self, name)}")
        self.fractions()

    def fractions(self) -> tuple[float, float, float]:
        return parse_fractions(self.split)

    def bins(self) -> dict[str, int]:
        return {**DEFAULT_BINS, "speed": self.speed_bins, "waypoints": self.waypoint_bins,
                "target_point": self.target_bins}


class TokenizeStage(Stage):
    name = STAGE
    config_class = TokenizeConfig
    requires = ("collect",)
    unit = "file"

    def params(self, hash_of: HashOf) -> dict:
        cfg = self.config  # as fit() records them
        return {"bins": cfg.bins(), "split": list(cfg.fractions()), "split_seed": cfg.split_seed, "seed": cfg.seed,
                "collect": hash_of("collect")}

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        cfg = self.config
        ts = fit(root, cfg.bins(), split=cfg.fractions(), split_seed=cfg.split_seed, seed=cfg.seed, force=ctx.force)
        f = ts.fitted_on
        return StageResult([f"fitted on the {f['split']} split: {f['episodes']} episodes, {f['frames']} frames "
                            f"-> {Dataset(root).tokenizers_path}", *("  " + line for line in describe(ts))])

    def outputs(self, root: Path) -> list[Path]:
        return [Dataset(root).split_path, Dataset(root).tokenizers_path]

    @staticmethod
    def figures(entry: dict) -> str:
        c, b = entry.get("counts", {}), entry.get("params", {}).get("bins", {})
        return (f"train frames {c.get('train_frames', '?')}, bins speed {b.get('speed', '?')} / "
                f"waypoints {b.get('waypoints', '?')} / target {b.get('target_point', '?')}")
