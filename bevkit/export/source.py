"""What an export reads of a dataset: the expert's episodes (in split order), and each
episode's frames as one Arrow table of the exported columns.

Both export formats share these columns, so a frame reads the same wherever it went:

    observation.images.bev   PNG, 1 channel (H, W, 1): bit c of a pixel is BEV channel c
                             (CHANNELS order: bit 0 road ... bit 7 light_red); lossless
    observation.images.savi  PNG, RGB (H, W, 3): the SAVi input in its palette colours
    observation.state        float32 (16,): speed, target point, light flag, 2 route vectors
    action                   float32 (8,): the expert's 4 future waypoints (ego frame)
    controls                 float32 (4,): the expert's accel, steer, throttle, brake
    waypoints_valid          int64: how many of the 4 waypoints are real (the rest repeat the last)
    ego_pose                 float64 (3,): world x, y [m], yaw [rad]
    timestamp, frame_index, episode_index, index, task_index   LeRobot's bookkeeping columns

PNG keeps every bit: the BEV store is binary and the SAVi input is palette colours, both of
which lossy video (LeRobot's default: AV1, yuv420p) would blur. The 8 binary channels fit the
8 bits of one grey PNG, so the BEV costs one small image per frame.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from bevkit.raster.bev import CHANNELS
from bevkit.raster.store import BEVStore
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import read_parquet
from bevkit.stores.schema import SchemaError
from bevkit.tokenize.split import SPLITS, load_split

ROUTE = [f"route{k}_{a}" for k in (1, 2) for a in ("x", "y", "yaw", "id", "width", "length")]
STATE = ["ego_speed", "target_x", "target_y", "light_hazard", *ROUTE]
ACTION = [f"wp{k}_{a}" for k in range(1, 5) for a in ("x", "y")]
CONTROLS = ["accel", "steer", "throttle", "brake"]
POSE = ["ego_x", "ego_y", "ego_yaw"]
BEV_KEY, SAVI_KEY = "observation.images.bev", "observation.images.savi"
TASK = "drive along the route to its target point"
READ_CHUNK = 64  # frames of BEV decoded at a time: an episode's whole BEV unpacked can be large


@dataclass(frozen=True)
class Source:
    """The episodes an export writes, in export order, with their split and route."""
    root: Path
    bev: str
    episodes: list[str]
    splits: list[str]  # per episode
    routes: list[str]  # per episode
    fps: float
    backend: str
    height: int
    width: int

    def split_ranges(self) -> dict[str, tuple[int, int]]:
        """split -> [first, end) episode positions (episodes are ordered by split)."""
        out = {}
        for s in SPLITS:
            idx = [i for i, x in enumerate(self.splits) if x == s]
            if idx:
                out[s] = (idx[0], idx[-1] + 1)
        return out


def open_source(root: Path, bev: str = "bev") -> Source:
    """The expert's kept episodes of `root` (DAgger rounds' episodes are not exported), ordered
    train, val, test by DATASET/split.json where it exists (else all train), each by id; every
    one must be in the BEV store `bev` (SchemaError otherwise)."""
    ds = Dataset(root)
    collect = ds.collect_entry()["params"]
    routes = ds.episode_routes()
    if not routes:
        raise SchemaError(f"{root} holds no kept episodes to export")
    store = BEVStore(root, bev)
    missing = sorted(set(routes) - set(store.episodes))
    if missing:
        raise SchemaError(f"{store.dir} lacks {len(missing)} of {len(routes)} episodes (e.g. {missing[0]}): "
                          f"run `bevkit rasterize {root} --bev {bev}` first")
    split_of = load_split(ds.split_path)["routes"] if ds.split_path.exists() else {}
    order = sorted(routes, key=lambda e: (SPLITS.index(split_of.get(routes[e], "train")), e))
    g = store.group(order[0])
    return Source(Path(root), bev, order, [split_of.get(routes[e], "train") for e in order],
                  [routes[e] for e in order], float(collect.get("fps", 2.0)), str(collect.get("backend", "sumo")),
                  int(g.attrs["height"]), int(g.attrs["width"]))


def features(src: Source) -> dict[str, dict]:
    """The exported columns in LeRobot's feature notation (dtype, shape, names)."""
    image_names = ["height", "width", "channels"]
    one = {"shape": [1], "names": None}
    return {
        BEV_KEY: {"dtype": "image", "shape": [src.height, src.width, 1], "names": image_names,
                  "info": {"encoding": "bit c of each pixel is BEV channel c", "channels": list(CHANNELS)}},
        SAVI_KEY: {"dtype": "image", "shape": [src.height, src.width, 3], "names": image_names},
        "observation.state": {"dtype": "float32", "shape": [len(STATE)], "names": STATE},
        "action": {"dtype": "float32", "shape": [len(ACTION)], "names": ACTION},
        "controls": {"dtype": "float32", "shape": [len(CONTROLS)], "names": CONTROLS},
        "waypoints_valid": {"dtype": "int64", **one},
        "ego_pose": {"dtype": "float64", "shape": [len(POSE)], "names": POSE},
        "timestamp": {"dtype": "float32", **one},
        "frame_index": {"dtype": "int64", **one},
        "episode_index": {"dtype": "int64", **one},
        "index": {"dtype": "int64", **one},
        "task_index": {"dtype": "int64", **one},
    }


IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # `datasets`' Image storage


def arrow_type(ft: dict) -> pa.DataType:
    if ft["dtype"] == "image":
        return IMAGE_TYPE
    value = pa.string() if ft["dtype"] == "string" else pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    return value if ft["shape"] == [1] else pa.list_(value, ft["shape"][0])


def hf_feature(ft: dict) -> dict:
    """One feature as `datasets` (4.0 and later) writes it into a Parquet file's metadata."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}


def arrow_schema(feats: dict[str, dict]) -> pa.Schema:
    """The data files' schema, carrying the `datasets` feature metadata so that
    `datasets.load_dataset("parquet", ...)` decodes the images without being told."""
    meta = {"info": {"features": {k: hf_feature(ft) for k, ft in feats.items()}}}
    return pa.schema([(k, arrow_type(ft)) for k, ft in feats.items()],
                     metadata={b"huggingface": json.dumps(meta).encode()})


def bev_bits(bev: np.ndarray) -> np.ndarray:
    """(F, 8, H, W) 0/1 -> (F, H, W) uint8 with channel c in bit c."""
    weights = (1 << np.arange(bev.shape[1], dtype=np.uint16)).astype(np.uint8)
    return np.tensordot(bev, weights, axes=([1], [0])).astype(np.uint8)


def bits_bev(bits: np.ndarray, channels: int = len(CHANNELS)) -> np.ndarray:
    """The inverse of bev_bits: (..., H, W) uint8 -> (..., 8, H, W) 0/1."""
    return np.stack([(bits >> c) & 1 for c in range(channels)], axis=-3).astype(np.uint8)


def png(image: np.ndarray) -> bytes:
    """A grey (H, W) or RGB (H, W, 3) uint8 image as PNG bytes."""
    ok, data = cv2.imencode(".png", image if image.ndim == 2 else image[..., ::-1])
    if not ok:
        raise OSError("could not encode a frame as PNG")
    return data.tobytes()


def episode_table(src: Source, position: int, first_index: int, task_index: int = 0) -> pa.Table:
    """Every frame of the episode at `position` of src.episodes as one table of the exported
    columns (`features`); `first_index` is the dataset-wide index of its first frame."""
    episode = src.episodes[position]
    frames = read_parquet(Dataset(src.root).episode_dir(episode) / "frames.parquet", "frames")
    store = BEVStore(src.root, src.bev)
    count = store.frames(episode)
    if count != frames.num_rows:
        raise SchemaError(f"{store.dataset.bev_episode(src.bev, episode)}: {count} frames, its episode "
                          f"{frames.num_rows}: rasterise it again (`bevkit rasterize --force`)")
    palette = store.palette
    bev_png, savi_png = [], []
    for start in range(0, count, READ_CHUNK):
        d = store.read(episode, slice(start, start + READ_CHUNK), ("bev", "savi"))
        bev_png += [png(b) for b in bev_bits(d["bev"])]
        savi_png += [png(palette[s]) for s in d["savi"]]
    col = {k: np.asarray(frames[k]) for k in STATE + ACTION + CONTROLS + POSE + ["waypoints_valid"]}
    stack = lambda keys, dtype: np.column_stack([col[k] for k in keys]).astype(dtype)  # noqa: E731
    frame = np.arange(count, dtype=np.int64)
    data = {
        BEV_KEY: [{"bytes": b, "path": None} for b in bev_png],
        SAVI_KEY: [{"bytes": b, "path": None} for b in savi_png],
        "observation.state": stack(STATE, np.float32), "action": stack(ACTION, np.float32),
        "controls": stack(CONTROLS, np.float32), "waypoints_valid": col["waypoints_valid"].astype(np.int64),
        "ego_pose": stack(POSE, np.float64),
        "timestamp": (frame / src.fps).astype(np.float32), "frame_index": frame,
        "episode_index": np.full(count, position, np.int64), "index": first_index + frame,
        "task_index": np.full(count, task_index, np.int64),
    }
    schema = arrow_schema(features(src))
    return pa.table({k: _column(v, schema.field(k).type) for k, v in data.items()}, schema=schema)


def _column(values, kind: pa.DataType) -> pa.Array:
    if isinstance(values, np.ndarray) and values.ndim == 2:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
    return pa.array(values, type=kind)


def export_record(src: Source, fmt: str) -> dict:
    """What the export came from and how its columns read, written beside the data
    (meta/bevkit.json, bevkit.json): enough to map a row back to its episode."""
    return {"format": fmt, "dataset": str(src.root.absolute()), "bev_store": src.bev, "fps": src.fps,
            "backend": src.backend, "channels": list(CHANNELS), "bev_encoding": "bit c of each pixel is channel c",
            "palette": BEVStore(src.root, src.bev).palette.tolist(),
            "episodes": [{"episode_index": i, "episode_id": e, "route_id": r, "split": s}
                         for i, (e, r, s) in enumerate(zip(src.episodes, src.routes, src.splits))]}
