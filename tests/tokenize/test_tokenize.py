"""k-means bins, encode/decode, the split, fit-tokenizers on a real dataset, the CarFormer Dataset."""
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from bevkit.cli import main
from bevkit.tokenize.kmeans import AxisBins, TooFewValues, fit_axis, fit_tokenizers
from bevkit.tokenize.split import parse_fractions, split_routes


def test_bins_are_sorted_cover_the_data_and_round_trip_within_the_recorded_error():
    rng = np.random.default_rng(0)
    frames = {"ego_speed": rng.gamma(2.0, 3.0, 3000), "light_hazard": rng.integers(0, 2, 3000).astype(float),
              "target_x": rng.uniform(0, 30, 3000), "target_y": rng.normal(0, 5, 3000)}
    for k in range(1, 5):
        frames[f"wp{k}_x"] = rng.uniform(0, 7 * k, 3000)
        frames[f"wp{k}_y"] = rng.normal(0, 0.5 * k, 3000)
    toks = fit_tokenizers(frames, {"speed": 14, "light": 2, "waypoints": 24, "target_point": 16})
    assert toks["speed"].bins == [14] and toks["waypoints"].bins == [24, 24] and toks["target_point"].bins == [16, 16]
    for name, tok in toks.items():
        for i, axis in enumerate(tok.axes):
            c = axis.centroids
            assert np.all(np.diff(c) > 0)
            e = tok.error[f"axis{i}"]
            assert e["min"] <= c[0] <= c[-1] <= e["max"]  # centroids inside the data range
    speed = frames["ego_speed"]
    ids = toks["speed"].encode(speed)
    assert ids.min() == 0 and ids.max() == 13
    err = np.abs(toks["speed"].decode(ids) - speed)
    assert err.max() <= toks["speed"].error["axis0"]["max_abs"] + 1e-12
    assert err.mean() == pytest.approx(toks["speed"].error["axis0"]["mean_abs"])
    wp = np.stack([np.column_stack([frames[f"wp{k}_x"], frames[f"wp{k}_y"]]) for k in range(1, 5)], axis=1)
    assert toks["waypoints"].encode(wp).shape == (3000, 4, 2)
    assert np.abs(toks["waypoints"].decode(toks["waypoints"].encode(wp)) - wp).max() < 3.0
    assert np.array_equal(toks["light"].encode(frames["light_hazard"]), frames["light_hazard"].astype(int))


def test_nearest_centroid_encoding():
    a = AxisBins([0.0, 1.0, 10.0])
    assert a.encode([-5, 0.4, 0.6, 5.4, 5.6, 99]).tolist() == [0, 0, 1, 1, 2, 2]
    with pytest.raises(ValueError):
        AxisBins([1.0, 0.0])


def test_too_few_values_is_a_clear_error():
    with pytest.raises(TooFewValues, match="cannot fill 14 bins"):
        fit_axis(np.array([1.0, 2.0, 3.0]), 14, 0)


def test_split_is_deterministic_and_by_route():
    routes = [f"t-r{i:03d}" for i in range(100)]
    a = split_routes(routes, (0.94, 0.03, 0.03), seed=1)
    assert a == split_routes(list(reversed(routes)), (0.94, 0.03, 0.03), seed=1)
    assert a != split_routes(routes, (0.94, 0.03, 0.03), seed=2)
    counts = {s: sum(v == s for v in a.values()) for s in ("train", "val", "test")}
    assert counts == {"train": 94, "val": 3, "test": 3}
    small = split_routes(["a", "b", "c"], (0.94, 0.03, 0.03))
    assert sorted(small.values()) == ["test", "train", "val"]
    assert parse_fractions("8/1/1") == pytest.approx((0.8, 0.1, 0.1))
    with pytest.raises(ValueError):
        parse_fractions("90/10")


@pytest.fixture(scope="module")
def fitted(small_dataset, tmp_path_factory):
    """The tiny dataset, rasterised, with a slots store of random slots, split 1/1/0 by route."""
    from bevkit.raster.render import RasterConfig
    from bevkit.stages.rasterize import rasterize
    from bevkit.slots.store import write_slots
    from bevkit.stores.dataset import Dataset
    from bevkit.stores import layout

    root = tmp_path_factory.mktemp("tok") / "ds"
    shutil.copytree(small_dataset[0], root)
    rasterize(root, RasterConfig(), progress=False)
    for e in layout.kept_episodes(root):
        n = pq.ParquetFile(layout.episode_dir(root, e) / "frames.parquet").metadata.num_rows
        write_slots(Dataset(root).slots_episode("default", e), np.random.default_rng(0).standard_normal((n, 7, 128)), "ckpt")
    assert main(["fit-tokenizers", str(root), "--split", "50/50/0", "--speed-bins", "6",
                 "--waypoint-bins", "8", "--target-bins", "6"]) == 0
    return root


def test_fit_tokenizers_prints_bins_and_errors(small_dataset, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(small_dataset[0], root)
    assert main(["fit-tokenizers", str(root), "--split", "50/50/0", "--speed-bins", "6",
                 "--waypoint-bins", "8", "--target-bins", "6"]) == 0
    out = capsys.readouterr().out
    assert "speed[0]  6 bins" in out and "error mean" in out and "waypoints[1]  8 bins" in out
    assert (root / "tokenizers.json").exists() and (root / "split.json").exists()
    assert main(["fit-tokenizers", str(root), "--split", "50/50/0", "--speed-bins", "6",
                 "--waypoint-bins", "8", "--target-bins", "6", "--quiet"]) == 0
    (line,) = capsys.readouterr().out.splitlines()  # what was fitted, not the bins
    assert line.startswith("fitted on the train split")
    assert main(["fit-tokenizers", str(root), "--speed-bins", "5000"]) == 2  # other params: refuse
    assert main(["fit-tokenizers", str(root), "--speed-bins", "5000", "--force"]) == 2  # too few frames
    assert "cannot fill 5000 bins" in capsys.readouterr().err


@pytest.mark.parametrize("rep,scene_shape", [("slots", (7, 128)), ("attributes", (16, 6)), ("bev", (8, 192, 192))])
@pytest.mark.parametrize("context", [1, 2])
def test_dataset_samples_have_the_documented_shapes(fitted, rep, scene_shape, context):
    from bevkit.data.carformer import CarFormerDataset, SampleConfig, make_loader

    ds = CarFormerDataset(fitted, "train", SampleConfig(representation=rep, context=context))
    assert len(ds) > 10
    s = ds[3]
    T = context
    assert tuple(s["target_point"].shape) == (T, 2) and tuple(s["light"].shape) == (T,)
    assert tuple(s["route"].shape) == (T, 2, 6) and tuple(s["waypoints"].shape) == (T, 4, 2)
    assert tuple(s["waypoint_tokens"].shape) == (T, 8)
    assert tuple(s["scene"].shape) == (T, *scene_shape) == tuple(s["scene_future"].shape)
    assert int(s["waypoint_tokens"].max()) < 8 and int(s["speed"].max()) < 6
    batch = next(iter(make_loader(ds, batch_size=8, workers=0)))
    assert tuple(batch["scene"].shape) == (8, T, *scene_shape)


def test_pose_augmentation_moves_the_ego_rigidly_and_keeps_the_labels_its_path(fitted):
    """Objects, route, target and waypoints all move as one rigid body, so the scene around
    the labels stays what was recorded; the tokens follow their moved values."""
    from bevkit.data.augment import PoseShift
    from bevkit.data.carformer import CarFormerDataset, SampleConfig

    cfg = SampleConfig(representation="attributes", context=2, normalise=False)
    plain = CarFormerDataset(fitted, "train", cfg)
    moved = CarFormerDataset(fitted, "train", cfg, augment=PoseShift(shift=1.5, turn=8.0, share=1.0))
    idx = list(range(0, len(plain), 7))
    a, b = plain.__getitems__(idx), moved.__getitems__(idx)
    assert not np.allclose(a["waypoints"], b["waypoints"], atol=1e-3)  # the ego did move

    def gaps(batch):  # every waypoint to every object, route vector and the target point [m]
        wp = batch["waypoints"].numpy()[:, :, :, None]  # (B, T, W, 1, 2)
        others = np.concatenate([batch["scene"].numpy()[..., :2], batch["route"].numpy()[..., :2],
                                 batch["target_point_xy"].numpy()[:, :, None]], axis=2)[:, :, None]
        return np.linalg.norm(wp - others, axis=-1)

    mask = a["scene_mask"].numpy()
    keep = np.concatenate([mask, np.ones(mask.shape[:2] + (3,), bool)], axis=2)[:, :, None].repeat(4, axis=2)
    assert np.allclose(gaps(a)[keep], gaps(b)[keep], atol=1e-3)
    # headings relative to the route's stay too
    rel = lambda batch: (batch["scene"].numpy()[..., 2] - batch["route"].numpy()[:, :, :1, 2])  # noqa: E731
    assert np.allclose(np.cos(rel(a))[mask], np.cos(rel(b))[mask], atol=1e-4)
    tk = moved.tokenizers
    assert np.array_equal(b["waypoint_tokens"].numpy(), tk["waypoints"].encode(b["waypoints"].numpy()).reshape(len(idx), 2, 8))
    assert np.array_equal(b["target_point"].numpy(), tk["target_point"].encode(b["target_point_xy"].numpy()))
    assert np.array_equal(a["speed"].numpy(), b["speed"].numpy())
    assert np.array_equal(moved.__getitems__(idx)["waypoints"].numpy(), b["waypoints"].numpy())  # seeded by batch
    none = CarFormerDataset(fitted, "train", cfg, augment=PoseShift(share=0.0)).__getitems__(idx)
    heading = lambda batch: np.exp(1j * batch["scene"][..., 2].numpy())  # noqa: E731  (+pi and -pi alike)
    assert np.allclose(heading(none), heading(a), atol=1e-5)
    assert [k for k in a if k != "scene" and not np.allclose(none[k].numpy(), a[k].numpy(), atol=1e-5)] == []
    assert np.allclose(none["scene"][..., [0, 1, 3, 4, 5]].numpy(), a["scene"][..., [0, 1, 3, 4, 5]].numpy())
    with pytest.raises(ValueError, match="attributes"):
        CarFormerDataset(fitted, "train", SampleConfig(representation="slots"), augment=PoseShift())


def test_keep_standing_drops_only_samples_that_stand_and_stay(fitted):
    from bevkit.data.carformer import STANDING, CarFormerDataset, SampleConfig

    cfg = SampleConfig(representation="attributes")
    full = CarFormerDataset(fitted, "train", cfg)
    half = CarFormerDataset(fitted, "train", cfg, keep_standing=0.5, seed=1)
    waiting = (full.speed_value[full.index] < STANDING) & (np.linalg.norm(full.waypoints[full.index, -1], axis=-1) < 0.5)
    assert waiting.sum() >= 20  # the tiny dataset waits at lights and behind others too
    dropped = np.setdiff1d(full.index, half.index)
    assert set(dropped) <= set(full.index[waiting]) and set(full.index[~waiting]) <= set(half.index)
    assert 0.3 < len(dropped) / waiting.sum() < 0.7
    assert np.array_equal(CarFormerDataset(fitted, "train", cfg, keep_standing=0.5, seed=1).index, half.index)
    with pytest.raises(ValueError):
        CarFormerDataset(fitted, "train", cfg, keep_standing=0.0)


def test_brake_repeat_repeats_only_the_moving_samples_whose_labels_brake(fitted):
    from bevkit.control import brakes
    from bevkit.data.carformer import MOVING, CarFormerDataset, SampleConfig

    cfg = SampleConfig(representation="attributes")
    once = CarFormerDataset(fitted, "train", cfg)
    thrice = CarFormerDataset(fitted, "train", cfg, brake_repeat=3)
    i = once.index
    braking = (once.speed_value[i] >= MOVING) & brakes(once.waypoints[i], once.speed_value[i])
    assert 0 < braking.sum() < len(i)  # the tiny dataset slows for lights and queues
    assert len(thrice) == len(once) + 2 * braking.sum()
    counts = dict(zip(*np.unique(thrice.index, return_counts=True)))
    assert {counts[t] for t in i[braking]} == {3} and {counts[t] for t in i[~braking]} == {1}
    with pytest.raises(ValueError):
        CarFormerDataset(fitted, "train", cfg, brake_repeat=0)


def test_dataset_values_line_up_with_the_frames(fitted):
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    from bevkit.slots.store import SlotStore
    from bevkit.stores import layout

    ds = CarFormerDataset(fitted, "val", SampleConfig(representation="slots", context=2, forecast=4))
    ep = ds.episodes[0]
    frames = pq.read_table(layout.episode_dir(fitted, ep) / "frames.parquet").to_pydict()
    s = ds[0]  # first valid sample: t = context - 1 = 1 of the first episode
    assert s["speed_value"].tolist() == pytest.approx(frames["ego_speed"][0:2], abs=1e-5)
    assert s["waypoints"][1, 0].tolist() == pytest.approx([frames["wp1_x"][1], frames["wp1_y"][1]], abs=1e-5)
    slots = SlotStore(fitted).read(ep)
    assert np.array_equal(s["scene_future"].numpy(), slots[4:6])
    assert np.array_equal(s["scene"].numpy(), slots[0:2])


def test_dataset_bad_input(fitted, tmp_path):
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    from bevkit.stores.schema import SchemaError

    with pytest.raises(SchemaError, match="no slots store"):
        CarFormerDataset(fitted, "train", SampleConfig(representation="slots", slots_name="missing"))
    with pytest.raises(ValueError):
        SampleConfig(representation="pixels")
    other = tmp_path / "other"
    shutil.copytree(fitted, other)
    import json
    t = json.loads((other / "tokenizers.json").read_text())
    t["fitted_on"]["dataset"] = "someone-else"
    (other / "tokenizers.json").write_text(json.dumps(t))
    with pytest.raises(SchemaError, match="another dataset"):
        CarFormerDataset(other, "train", SampleConfig(representation="attributes"))
