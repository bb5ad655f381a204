"""The slot probe: R^2 near 1 for a target linear in the latent, near 0 or below for noise, a
split by route, the pairing of slots with vehicles, and the command on a tiny real dataset."""
import json
import shutil

import numpy as np
import pyarrow as pa
import pytest
import torch

from bevkit.cli import main
from bevkit.slots.config import preset
from bevkit.slots.extract import extract
from bevkit.slots.model import load_checkpoint, save_checkpoint
from bevkit.slots.probe import GOALS, TARGETS, episode_pairs, fit_probe, lines, match_frame, vehicles_in_view
from bevkit.slots.train import SlotTrainConfig, train
from bevkit.stores.dataset import Dataset
from bevkit.stores.schema import SchemaError

ROUTES = [f"r{i}" for i in range(6)]
ASSIGNMENT = {"r0": "train", "r1": "train", "r2": "train", "r3": "train", "r4": "val", "r5": "test"}


def synthetic(n_per_route: int = 100, d: int = 12, seed: int = 0):
    rng = np.random.default_rng(seed)
    routes = np.repeat(ROUTES, n_per_route)
    latents = rng.normal(size=(len(routes), d))
    return rng, routes, latents


def test_a_target_linear_in_the_latent_scores_one_and_noise_scores_no_better_than_zero():
    rng, routes, latents = synthetic()
    w = rng.normal(size=(latents.shape[1], 2))
    linear = latents @ w + np.array([3.0, -1.0])  # x, y: exact linear functions of the latent
    targets = np.column_stack([linear, rng.normal(size=(len(routes), 3))])  # heading and speed: noise
    res = fit_probe(latents, targets, routes, ASSIGNMENT)
    assert res["r2"]["x"] > 0.999 and res["r2"]["y"] > 0.999
    for name in ("heading_sin", "heading_cos", "heading", "speed"):
        assert res["r2"][name] <= 0.02, (name, res["r2"][name])
    assert res["routes"] == {"train": ["r0", "r1", "r2", "r3"], "heldout": ["r4", "r5"]}
    assert res["pairs"] == {"train": 400, "heldout": 200}


def test_the_split_is_by_route_so_a_probe_cannot_score_by_recognising_the_route():
    # each route's latents share a code and its target is the route's own random value: a
    # split of pairs at random would find every held-out route in training and score ~1
    rng, routes, latents = synthetic()
    code = rng.normal(size=(len(ROUTES), latents.shape[1]))
    value = rng.normal(size=len(ROUTES))
    index = np.searchsorted(ROUTES, routes)
    latents = latents * 0.01 + code[index]
    targets = np.repeat(value[index, None], len(TARGETS), axis=1)
    assert fit_probe(latents, targets, routes, ASSIGNMENT)["r2"]["x"] < 0.5
    rows = {"r0": "train", "r1": "train", "r2": "train", "r3": "train", "r4": "train", "r5": "train"}
    held = rng.random(len(routes)) < 0.3  # the same pairs, split at random instead of by route
    fake = np.where(held, np.char.add(routes.astype(str), "h"), routes.astype(str))
    rows.update({f"{r}h": "val" for r in ROUTES})
    assert fit_probe(latents, targets, fake, rows)["r2"]["x"] > 0.9


def test_a_probe_needs_pairs_on_both_sides_and_every_route_in_the_split():
    _, routes, latents = synthetic(10)
    targets = np.zeros((len(routes), len(TARGETS)))
    with pytest.raises(SchemaError, match="held-out"):
        fit_probe(latents, targets, routes, {r: "train" for r in ROUTES})
    with pytest.raises(SchemaError, match="not in the split"):
        fit_probe(latents, targets, routes, {"r0": "train"})


def test_slots_pair_one_to_one_with_the_vehicle_their_centroid_lies_on():
    centroids = np.array([[10.0, 0.5], [10.3, 0.2], [-5.0, 3.0], [20.0, 0.0], [0.0, 0.0]])  # [m]
    objects = np.array([True, True, True, True, False])
    vehicles = np.array([[10.0, 0.0, 0.0, 5.0], [-5.5, 3.5, 1.0, 0.0], [0.0, 0.3, 0.0, 0.0]])
    s, v = match_frame(centroids, objects, vehicles)
    # slot 1 is the nearer of the two on vehicle 0; slot 3 lies on nothing; slot 4 holds no vehicle
    assert sorted(zip(s.tolist(), v.tolist())) == [(1, 0), (2, 1)]
    assert len(match_frame(centroids, objects, vehicles[:0])[0]) == 0


def test_a_pair_reads_the_latent_without_the_place_and_its_vehicle_in_the_ego_frame():
    cfg = preset("cpu")  # 64 latent numbers, then centroid and spread
    grid = (0.8, 0.5, 30.0)  # ego (y, x) on the grid, metres per grid unit
    slots = np.zeros((1, 3, cfg.slot_dim), np.float32)
    slots[0, :, :cfg.slot_size] = np.arange(3)[:, None] + 1.0
    slots[0, 0, cfg.slot_size:] = [0.6, 0.6, 0.02, 0.02]  # 6 m ahead, 3 m to the right, compact
    slots[0, 1, cfg.slot_size:] = [0.6, 0.6, 0.3, 0.3]  # the same centroid, spread wide: no single vehicle
    slots[0, 2, cfg.slot_size:] = [0.2, 0.2, 0.02, 0.02]  # compact, on nothing
    actors = pa.table({"frame": [0, 0, 0], "cls": ["car", "pedestrian", "car"], "ego_x": [6.2, 6.0, 100.0],
                       "ego_y": [-3.0, -3.0, 0.0], "ego_yaw": [0.5, 0.0, 0.0], "speed": [4.0, 1.0, 9.0]})
    vehicles = vehicles_in_view(actors, 1, (30.4, 8.0, 19.2))
    assert len(vehicles[0]) == 1  # the pedestrian is no vehicle, the far car is out of view
    latents, targets, counts = episode_pairs(slots, vehicles, cfg, grid)
    assert latents.shape == (1, cfg.slot_size) and (latents == 1.0).all()
    np.testing.assert_allclose(targets, [[6.2, -3.0, np.sin(0.5), np.cos(0.5), 4.0]])
    assert counts == {"object_slots": 2, "vehicles": 1}
    with pytest.raises(SchemaError, match="without slot_position"):  # no centroid to pair slots by
        episode_pairs(slots, vehicles, preset("light"), grid)


def test_the_printout_says_a_latent_without_any_position_embedding_cannot_hold_place():
    def printed(**position) -> str:
        r2 = dict.fromkeys(("x", "y", "heading", "heading_sin", "heading_cos", "speed"), 0.5)
        result = {"pairs": {"train": 3, "heldout": 2}, "routes": {"train": ["a"], "heldout": ["b"]},
                  "counts": {"frames": 4, "object_slots": 6, "vehicles": 5, **position}, "slots": "s",
                  "split": "split.json", "alpha": 1.0, "latent": 8, "r2": r2,
                  "goals": {k: {"target": g, "measured": 0.5, "pass": False} for k, g in GOALS.items()}}
        return "\n".join(lines(result))
    note = "no position embedding"
    assert note in printed(encoder_position=False, value_position=False)
    assert note not in printed(encoder_position=False, value_position=True)
    assert note not in printed(encoder_position=True, value_position=False)


@pytest.fixture(scope="module")
def probed(rastered_dataset, tmp_path_factory):
    """The tiny dataset with a SAVi trained a few steps and its slots extracted."""
    root = tmp_path_factory.mktemp("probe") / "ds"
    shutil.copytree(rastered_dataset, root)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = SlotTrainConfig(preset="cpu-fg", num_slots=6, steps=6, batch_size=2, warmup=2, eval_clips=4,
                              checkpoint_every=3)
        train(root, cfg, progress=False, log=lambda *_: None)
        ckpt = Dataset(root).savi_checkpoint()
        extract(root, ckpt, progress=False)
    finally:
        torch.set_num_threads(threads)
    return root, ckpt


def test_cli_probe_prints_every_target_and_writes_the_figures(probed, tmp_path, capsys):
    root, ckpt = probed
    assert main(["slots", "probe", str(root), "--checkpoint", str(ckpt)]) == 0
    out = capsys.readouterr().out
    for name in ("x", "y", "heading", "speed"):
        assert f"  {name} " in out
    assert "(slot, vehicle) pairs" in out and ">= 0.95" in out
    saved = json.loads((root / "results" / "slots-probe-default.json").read_text())
    assert set(saved["r2"]) == {"x", "y", "heading", "heading_sin", "heading_cos", "speed"}
    assert saved["pairs"]["train"] > 0 and saved["pairs"]["heldout"] > 0
    assert not set(saved["routes"]["train"]) & set(saved["routes"]["heldout"])
    # a split drawn afresh (two routes at 50/50/0: one on either side) goes where --out says
    assert main(["slots", "probe", str(root), "--checkpoint", str(ckpt), "--split-seed", "3",
                 "--out", str(tmp_path / "p.json")]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["split_seed"] == 3


def test_cli_probe_refuses_bad_input_in_one_line(probed, tmp_path, capsys):
    root, ckpt = probed
    other = tmp_path / "carformer.pt"
    torch.save({"config": {"d_model": 8}, "state_dict": {}}, other)  # another model's checkpoint
    (tmp_path / "garbage.pt").write_bytes(b"not torch")
    retrained = tmp_path / "retrained.pt"  # a SAVi, but not the one the slots came from
    model = load_checkpoint(ckpt)[0]
    torch.nn.init.zeros_(model.decoder.cnn[-1].bias)
    save_checkpoint(retrained, model)
    no_split = tmp_path / "nosplit"
    shutil.copytree(root, no_split)
    (no_split / "split.json").unlink()
    cases = [(root, ckpt, ["--slots-name", "none"], "no slots store"),
             (root, other, [], "not a SAVi checkpoint"),
             (root, tmp_path / "garbage.pt", [], "not a SAVi checkpoint"),
             (root, tmp_path / "missing.pt", [], "no such SAVi checkpoint"),
             (root, retrained, [], "is not the one the slots store"),
             (no_split, no_split / "savi/default/best.pt", [], "no split"),
             (tmp_path / "nowhere", ckpt, [], "no bevkit dataset")]
    capsys.readouterr()
    for dataset, checkpoint, extra, why in cases:
        assert main(["slots", "probe", str(dataset), "--checkpoint", str(checkpoint), *extra]) == 2, why
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith("bevkit: error:") and why in err[0], (why, err)
