"""`bevkit train` on the tiny dataset: each representation trains and its checkpoint drives the
inference policy; resume; bad input exits 2."""
import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from bevkit.cli import main

from test_carformer_model import gpt2_state_dict

FAST = ["--epochs", "2", "--quiet", "--batch-size", "16"]


def config(representation: str, **values):
    """TrainConfig at the quickstart preset from nested keys, as --set and a pipeline give them."""
    from bevkit.carformer.config import TrainConfig
    return TrainConfig.from_values({"representation": representation, **values})


@pytest.fixture
def ds(fitted, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(fitted, root)
    return root


def _batch(root, rep, context=1, n=3):
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    d = CarFormerDataset(root, "val", SampleConfig(representation=rep, context=context))
    b = d.__getitems__(np.arange(n))
    return {k: v for k, v in b.items() if k not in ("waypoints", "waypoint_tokens") and not k.startswith("scene_future")}


@pytest.mark.parametrize("rep", ["attributes", "slots"])
def test_train_writes_checkpoints_and_the_policy_predicts(ds, rep, capsys):
    from bevkit.carformer.infer import load_policy

    assert main(["train", str(ds), "--representation", rep, *FAST]) == 0
    out = capsys.readouterr().out
    assert "trainable parameters" in out and "constant velocity" in out
    run = ds / "carformer" / f"{rep}-quickstart"
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2] and "waypoint_l1" in lines[-1]["val"]
    ck = torch.load(run / "best.pt", weights_only=True)
    assert ck["sample_config"]["representation"] == rep and ck["version"].startswith("0.")
    assert ck["tokenizers"]["attributes"]["speed"]["bins"] == [6] and ck["train_config"]["preset"] == "quickstart"
    manifest = json.loads((ds / "manifest.json").read_text())
    assert manifest["stages"][f"train:{rep}-quickstart"]["status"] == "complete"

    policy = load_policy(run / "best.pt")
    assert policy.representation == rep and policy.sample_config.representation == rep
    assert policy.tokenizers["waypoints"].bins == [8, 8]
    b = _batch(ds, rep)
    ptr = policy.model.attn_mask.data_ptr()
    wp = policy.predict(b)
    assert wp.shape == (3, 4, 2) and np.isfinite(wp).all()
    with torch.no_grad():  # the GRU head of the model itself at the last step
        ref = policy.model({k: (v.float() if k == "scene" else v) for k, v in b.items()}, heads=("gru",))
    assert np.allclose(wp, ref["waypoints"][:, -1].numpy(), atol=1e-5)
    lm = policy.predict(b, mode="lm")
    centroids = np.array(policy.tokenizers["waypoints"].axes[0].centroids)
    assert lm.shape == (3, 4, 2) and (np.abs(lm[..., 0, None] - centroids).min(-1) < 1e-5).all()
    assert policy.model.attn_mask.data_ptr() == ptr
    with pytest.raises(ValueError):
        policy.predict(b, mode="beam")


def test_context_and_gpt2_init_through_the_cli(ds, tmp_path, capsys):
    from bevkit.carformer.infer import load_policy

    sd = gpt2_state_dict(n_layer=2, H=64, positions=256)
    torch.save(sd, tmp_path / "gpt2.bin")
    assert main(["train", str(ds), "--representation", "attributes", "--context", "2", "--init",
                 str(tmp_path / "gpt2.bin"), "--epochs", "1", "--quiet", "--name", "ctx2",
                 "--set", "block_attention=false", "--lr", "1e-9"]) == 0
    assert "initialised" in capsys.readouterr().out
    policy = load_policy(ds / "carformer" / "ctx2" / "best.pt")
    assert not policy.model.config.block_attention and policy.model.config.context == 2
    # lr 1e-9: the backbone still holds the GPT-2 weights (Conv1D transposed)
    w = policy.model.transformer.h[1].attn.c_attn.weight
    assert torch.allclose(w, sd["transformer.h.1.attn.c_attn.weight"].t(), atol=1e-4)
    b = _batch(ds, "attributes", context=2)
    assert policy.predict(b).shape == (3, 4, 2)  # earlier steps' waypoint tokens decoded greedily


def test_init_from_a_carformer_checkpoint_fine_tunes_every_weight(ds, capsys):
    assert main(["train", str(ds), "--representation", "attributes", *FAST, "--name", "base"]) == 0
    base = ds / "carformer" / "base" / "best.pt"
    assert main(["train", str(ds), "--representation", "attributes", "--epochs", "1", "--quiet", "--lr", "1e-9",
                 "--init", str(base), "--name", "tuned"]) == 0
    assert "initialised every weight from CarFormer checkpoint" in capsys.readouterr().out
    a = torch.load(base, weights_only=True)["state_dict"]
    b = torch.load(ds / "carformer" / "tuned" / "best.pt", weights_only=True)["state_dict"]
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in a)  # lr 1e-9: still the base model
    # a checkpoint of another model is refused in one line
    assert main(["train", str(ds), "--representation", "slots", "--epochs", "1", "--quiet", "--init", str(base),
                 "--name", "wrong"]) == 2
    assert "attributes checkpoint" in capsys.readouterr().err


def test_resume_continues_where_it_stopped(ds, monkeypatch, capsys):
    import bevkit.carformer.train as tr

    assert main(["train", str(ds), "--representation", "attributes", *FAST, "--name", "whole"]) == 0
    real = tr.save_checkpoint

    def crash_after_first_epoch(path, model, extra=None):
        real(path, model, extra)
        if path.name == "last.pt":
            raise KeyboardInterrupt

    monkeypatch.setattr(tr, "save_checkpoint", crash_after_first_epoch)
    assert main(["train", str(ds), "--representation", "attributes", *FAST, "--name", "cut"]) == 130
    monkeypatch.setattr(tr, "save_checkpoint", real)
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "attributes", *FAST, "--name", "cut"]) == 0
    assert "resuming after epoch 1" in capsys.readouterr().out
    epochs = [json.loads(x)["epoch"] for x in (ds / "carformer" / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert epochs == [1, 2]
    a = torch.load(ds / "carformer" / "whole" / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(ds / "carformer" / "cut" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)  # same result as the uninterrupted run


def test_bad_input_exits_2(ds, tmp_path, capsys):
    run = ["train", str(ds), "--quiet", "--epochs", "1"]
    assert main(run + ["--preset", "huge"]) == 2
    assert "unknown preset" in capsys.readouterr().err
    assert main(run + ["--representation", "slots", "--slots-name", "missing"]) == 2
    assert "no slots store" in capsys.readouterr().err
    assert main(run + ["--representation", "bev"]) == 2  # not rasterised, no VQ-VAE
    assert main(run + ["--set", 'block_members=["objects", "wheels"]']) == 2
    for key in ("slots.forecast_residual=true", "slots.forecast_standardise=true", "slots.forecast_decoded=1"):
        assert main(run + ["--representation", "attributes", "--set", key]) == 2
        assert "acts on slots runs; this run's representation is attributes" in capsys.readouterr().err
    assert main(run + ["--representation", "slots", "--set", "attributes.augment_shift=1"]) == 2
    assert "acts on attributes runs" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "nothing")]) == 2
    # a run name that holds another representation's checkpoint
    assert main(run + ["--representation", "attributes", "--name", "x"]) == 0
    capsys.readouterr()
    assert main(run + ["--representation", "slots", "--name", "x"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "other parameters" in err
    from bevkit.carformer.model import CarFormerConfig
    from bevkit.carformer.train import check_compatible
    ck = torch.load(ds / "carformer" / "x" / "last.pt", weights_only=True)
    with pytest.raises(ValueError, match="attributes checkpoint"):
        check_compatible(ck, CarFormerConfig(representation="slots"), ck["tokenizers"], ds / "x")
    other = {**ck["tokenizers"], "fitted_on": {**ck["tokenizers"]["fitted_on"], "data_hash": "else"}}
    with pytest.raises(ValueError, match="another tokenizer set"):
        check_compatible(ck, CarFormerConfig.from_dict(ck["config"]), other, ds / "x")
    # tokenizers refitted since: resuming the run is refused
    assert main(["fit-tokenizers", str(ds), "--split", "50/50/0", "--speed-bins", "5", "--waypoint-bins", "8",
                 "--target-bins", "6", "--force"]) == 0
    capsys.readouterr()
    assert main(run + ["--representation", "attributes", "--name", "x"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_bev_trains_through_a_frozen_vqvae(ds, capsys):
    from bevkit.carformer.infer import load_policy
    from bevkit.raster.render import RasterConfig
    from bevkit.stages.rasterize import rasterize
    from bevkit.vqvae import VQVAE, VQVAEConfig, save_vqvae

    rasterize(ds, RasterConfig(), progress=False)
    torch.manual_seed(0)
    vq = VQVAE(VQVAEConfig(codebook_size=16, code_dim=4, hidden=(4, 4, 4, 4), res_blocks=0))
    save_vqvae(ds / "vqvae" / "default" / "checkpoint.pt", vq)  # a run made before best.pt: found by its old name
    assert main(["train", str(ds), "--representation", "bev", "--epochs", "1", "--quiet"]) == 0
    assert "K=144" in capsys.readouterr().out  # a 12 x 12 code grid per step
    policy = load_policy(ds / "carformer" / "bev-quickstart" / "best.pt")
    assert policy.vqvae is not None and policy.model.config.scene_dim == 16
    b = _batch(ds, "bev")
    assert b["scene"].dtype == torch.uint8 and b["scene"].shape[-3:] == (8, 192, 192)
    assert policy.predict(b).shape == (3, 4, 2) and policy.predict(b, mode="lm").shape == (3, 4, 2)
    # training encodes the frames once (encode_bev): the same codes as encoding each batch
    from bevkit.carformer.checkpoint import to_device
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    d = CarFormerDataset(ds, "val", SampleConfig(representation="bev"))
    raw = to_device(d.__getitems__(np.arange(5)), torch.device("cpu"), policy.vqvae)
    d.encode_bev(policy.vqvae)
    pre = to_device(d.__getitems__(np.arange(5)), torch.device("cpu"), policy.vqvae)
    assert pre["scene"].dtype == torch.int64 and torch.equal(pre["scene"], raw["scene"])
    assert torch.equal(pre["scene_future"], raw["scene_future"])


def test_ddp_on_two_cpu_processes_matches_one_process_with_the_same_effective_batch(ds):
    """torchrun with gloo: rank r takes every other sample of the same seeded permutation, so
    two processes of micro-batch 16 see, per optimizer step, the 32 samples that one process
    accumulates over two micro-batches, and the averaged gradients agree. Not to the last
    digit: the loss terms are means over each micro-batch's valid objects and tokens, and an
    odd sample count pads one rank and shortens the last group differently."""
    import os
    import subprocess
    import sys

    run = ["train", str(ds), "--representation", "attributes", "--epochs", "2", "--quiet", "--batch-size", "16",
           "--set", "effective_batch=32", "--threads", "1"]
    assert main(run + ["--name", "one"]) == 0
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                "-m", "bevkit"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run(torchrun + run + ["--name", "two"], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    # a one-process run with half the effective batch: what a DDP that did not average over
    # its ranks would resemble
    assert main(run[:-4] + ["--set", "effective_batch=16", "--threads", "1", "--name", "half"]) == 0
    one, two, half = ([json.loads(line)["val"]["loss"] for line in (ds / "carformer" / n / "metrics.jsonl").open()]
                      for n in ("one", "two", "half"))
    assert len(one) == len(two) == 2
    assert two == pytest.approx(one, rel=2e-2)
    gap = max(abs(a - b) for a, b in zip(one, two))
    assert gap < 0.5 * min(abs(a - b) for a, b in zip(one, half))
    assert "2 process(es)" in p.stdout


def test_nearest_first_orders_each_steps_slots_and_keeps_that_order_for_its_future(ds, capsys):
    """With slot_ego, a sample's slots are its frame's object slots (mean spread below 0.1)
    nearest the ego first, then the rest; its future scene is taken in the same
    order, so slot k of the forecast target is slot k of the input."""
    from bevkit.data.carformer import CarFormerDataset, SampleConfig

    ego = (0.8, 0.5)
    plain = CarFormerDataset(ds, "train", SampleConfig(representation="slots"))
    d = CarFormerDataset(ds, "train", SampleConfig(representation="slots", slot_ego=ego))
    idx = np.arange(len(d))
    a, b = plain.__getitems__(idx), d.__getitems__(idx)
    s, raw = b["scene"][:, 0].float().numpy(), a["scene"][:, 0].float().numpy()  # (N, K, D)
    compact = s[..., -2:].mean(-1) < 0.1
    dist = np.where(compact, np.hypot(s[..., -4] - ego[0], s[..., -3] - ego[1]), 1e9)
    assert compact.any() and (~compact).any()
    assert np.all(np.diff(dist, axis=-1) >= 0)  # nearest first, the others after them
    assert np.array_equal(np.sort(s, axis=1), np.sort(raw, axis=1))  # the same slots, reordered
    # the order of t, found from the raw slots, carries the future scene along
    order = np.array([[np.flatnonzero((raw[n] == s[n, k]).all(-1))[0] for k in range(s.shape[1])]
                      for n in range(len(s))])
    want = np.take_along_axis(a["scene_future"][:, 0].float().numpy(), order[..., None], axis=1)
    assert np.array_equal(b["scene_future"][:, 0].float().numpy(), want)
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "attributes", "--set", "slots.nearest_first=true", *FAST]) == 2
    assert "slots.nearest_first acts on slots runs" in capsys.readouterr().err


def test_slot_features_place_is_recorded_for_slots_runs_only_and_needs_placed_slots(ds, capsys):
    """A run left at "all" records what it recorded before the key; "place" changes a slots
    run's parameters, not an attribute run's; the CLI refuses it where it cannot act."""
    plain, place = config("slots"), config("slots", slots={"features": "place"})
    assert "slot_features" not in plain.params() and place.params()["slot_features"] == "place"
    assert config("attributes", slots={"features": "place"}).params() == config("attributes").params()
    with pytest.raises(ValueError, match="slots.features must be one of all, place"):
        config("slots", slots={"features": "latent"})
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "attributes", "--set", 'slots.features="place"', *FAST]) == 2
    assert "slots.features acts on slots runs" in capsys.readouterr().err
    assert main(["train", str(ds), "--representation", "slots", "--set", "slots.features=place", *FAST]) == 2
    assert "SAVi" in capsys.readouterr().err


def test_slot_blanking_is_recorded_for_slots_runs_only_and_needs_placed_slots(ds, capsys):
    """slots.blank blanks empty and duplicate slots together (the record keeps both keys)."""
    plain, blank = config("slots"), config("slots", slots={"blank": True})
    assert "blank_empty_slots" not in plain.params()
    assert blank.params()["blank_empty_slots"] is True and blank.params()["blank_duplicate_slots"] is True
    assert config("attributes", slots={"blank": True}).params() == config("attributes").params()
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "slots", "--set", "slots.blank=true", *FAST]) == 2
    assert "SAVi" in capsys.readouterr().err  # the tiny dataset's SAVi gives its slots no place


def test_slot_velocity_is_each_slots_ground_velocity_from_the_stored_frames_and_poses(ds, capsys):
    """scene_velocity is slot_velocity of the episode's frame and the one before with the ego's
    recorded poses, 0 at an episode's first frame; the CLI refuses it where it cannot act (no
    SAVi made the tiny dataset's slots)."""
    from bevkit.data.carformer import POSE_COLUMNS, CarFormerDataset, SampleConfig
    from bevkit.data.slot_features import slot_velocity

    grid = (0.8, 0.5, 37.0)
    d = CarFormerDataset(ds, "train", SampleConfig(representation="slots", slot_grid=grid))
    b = d.__getitems__(np.arange(len(d)))
    t = d.index
    start = np.isin(t, d.offsets[:-1])
    frames = pq.read_table(ds / "episodes" / d.episodes[0] / "frames.parquet", columns=POSE_COLUMNS)
    poses = np.column_stack([np.asarray(frames[k]) for k in POSE_COLUMNS])
    assert len(d.episodes) == 1 and len(poses) == len(d.scene)
    prev = np.where(start, t, t - 1)
    want = slot_velocity(d.scene[t], d.scene[prev], poses[t], poses[prev], grid)
    assert b["scene_velocity"].shape == b["scene"].shape[:3] + (3,)
    assert np.allclose(b["scene_velocity"][:, 0].numpy(), want, atol=1e-5)
    assert np.abs(want).max() > 0
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "attributes", "--set", "slots.velocity=true", *FAST]) == 2
    assert "slots.velocity acts on slots runs" in capsys.readouterr().err
    assert main(["train", str(ds), "--representation", "slots", "--set", "slots.velocity=true", *FAST]) == 2
    assert "SAVi" in capsys.readouterr().err


def test_object_slots_reads_the_attribute_vectors_off_the_slots_and_is_recorded_for_attribute_runs_only(ds, capsys):
    """The dataset's objects are slot_object_vectors of the slots store, normalised as the
    simulator's are; the option changes an attribute run's parameters, not a slots run's; the
    CLI refuses it where it cannot act."""
    from bevkit.data.carformer import CarFormerDataset, SampleConfig, normalise_attributes
    from bevkit.data.slot_features import slot_object_vectors

    grid = (0.8, 0.5, 37.0)
    d = CarFormerDataset(ds, "train", SampleConfig(representation="attributes", slot_grid=grid, object_slots="default"))
    sim = CarFormerDataset(ds, "train", SampleConfig(representation="attributes"))
    slots = CarFormerDataset(ds, "train", SampleConfig(representation="slots", slot_grid=grid))
    want, count = slot_object_vectors(slots.scene, slots.scene_velocity, grid)
    mask = np.arange(16)[None] < count[:, None]
    assert np.array_equal(d.scene_mask, mask) and mask.any()
    assert np.allclose(d.scene, normalise_attributes(want, mask, d.tokenizers), atol=1e-6)
    assert d.scene.shape == sim.scene.shape and not np.allclose(d.scene, sim.scene)
    read = config("attributes", attributes={"object_slots": "col32"})
    assert "object_slots" not in config("attributes").params() and read.params()["object_slots"] == "col32"
    assert config("slots", attributes={"object_slots": "col32"}).params() == config("slots").params()
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "slots", "--set", "attributes.object_slots=default",
                 *FAST]) == 2
    assert "attributes.object_slots acts on attributes runs" in capsys.readouterr().err
    assert main(["train", str(ds), "--representation", "attributes", "--set", "attributes.object_slots=default",
                 *FAST]) == 2
    assert "SAVi" in capsys.readouterr().err  # the tiny dataset's SAVi gives its slots no place


def test_slot_velocity_match_fills_unknown_slot_velocities_and_is_recorded_where_it_acts(ds, capsys):
    """With velocity_match the dataset's slot velocities are episode_slot_velocity's with
    `match`: every velocity known before stays, and more are known; the key enters the
    parameters of slots and attribute runs only, and needs a slot velocity to act on."""
    from bevkit.data.carformer import CarFormerDataset, SampleConfig

    grid = (0.8, 0.5, 37.0)
    plain = CarFormerDataset(ds, "train", SampleConfig(representation="slots", slot_grid=grid)).scene_velocity
    match = CarFormerDataset(ds, "train", SampleConfig(representation="slots", slot_grid=grid,
                                                       velocity_match=True)).scene_velocity
    known = plain[..., 2] > 0
    assert np.array_equal(match[known], plain[known])
    assert (match[..., 2] > 0).sum() > known.sum()
    for rep, table in (("slots", {"velocity": True}), ("attributes", {"object_slots": "col32"})):
        assert config(rep, **{rep: {**table, "velocity_match": True}}).params()["slot_velocity_match"] is True
        assert "slot_velocity_match" not in config(rep, **{rep: table}).params()
        with pytest.raises(ValueError, match=f"{rep}.velocity_match acts on slot velocities"):
            config(rep, **{rep: {"velocity_match": True}})
    matched = {"slots": {"velocity": True, "velocity_match": True}}
    assert config("bev", **matched).params() == config("bev").params()
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "slots", "--set", "slots.velocity_match=true", *FAST]) == 2
    assert "slots.velocity_match acts on slot velocities: it needs slots.velocity" in capsys.readouterr().err


def test_a_forecast_tune_may_forecast_only_each_slot_place(ds, capsys):
    from bevkit.stages.train import ForecastTune

    base = config("slots", slots={"forecast_residual": True})
    assert not ForecastTune().config(base, "x").slots.forecast_place_only
    tuned = ForecastTune(place_only=True).config(base, "x")
    assert tuned.slots.forecast_place_only and tuned.params()["forecast_place_only"] is True
    assert tuned.params()["forecast_decoded_pixels"] == "all"  # the decoded loss scores every pixel
    assert "forecast_place_only" not in base.params()  # runs recorded before the key stay current
    with pytest.raises(ValueError, match="needs slots.forecast_residual"):
        ForecastTune(place_only=True).config(config("slots"), "x")
    # one [train.config] for both: an attribute run ignores the slots table
    assert config("attributes", slots={"forecast_residual": True, "forecast_place_only": True}).params() == \
        config("attributes").params()
    capsys.readouterr()
    assert main(["train", str(ds), "--representation", "slots", "--set", "slots.forecast_place_only=true", *FAST]) == 2
    assert "slots.forecast_place_only keeps each slot's vector from t" in capsys.readouterr().err
    assert main(["train", str(ds), "--representation", "slots", "--set", "slots.forecast_decoded_pixels=some",
                 *FAST]) == 2
    assert "slots.forecast_decoded_pixels must be one of vehicles, all" in capsys.readouterr().err


def test_a_kill_between_the_metrics_row_and_last_pt_leaves_no_duplicate_epoch(ds, monkeypatch, capsys):
    import bevkit.carformer.train as tr

    real = tr.save_checkpoint

    def killed_before_last_pt(path, model, extra=None):
        if path.name == "last.pt" and extra["epoch"] == 2:  # epoch 2's row is written, last.pt still says 1
            raise KeyboardInterrupt
        real(path, model, extra)

    monkeypatch.setattr(tr, "save_checkpoint", killed_before_last_pt)
    assert main(["train", str(ds), "--representation", "attributes", *FAST, "--name", "cut"]) == 130
    monkeypatch.setattr(tr, "save_checkpoint", real)
    log = ds / "carformer" / "cut" / "metrics.jsonl"
    assert [json.loads(x)["epoch"] for x in log.read_text().splitlines()] == [1, 2]
    assert main(["train", str(ds), "--representation", "attributes", *FAST, "--name", "cut"]) == 0
    assert [json.loads(x)["epoch"] for x in log.read_text().splitlines()] == [1, 2]
