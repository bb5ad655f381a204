"""SAVi: the model learns, checkpoints round-trip, training resumes, extraction is
deterministic and feeds the CarFormer Dataset, the CLI refuses bad input."""
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from bevkit.cli import main
from bevkit.stores.dataset import Dataset
from bevkit.stores.schema import SchemaError
from bevkit.slots.model import SAVi, SAViConfig, checkpoint_hash, load_checkpoint, preset, save_checkpoint

# 32 px, 4 slots: a model small enough to train for a few hundred steps in seconds
TINY = SAViConfig(resolution=32, num_slots=4, slot_size=32, slot_mlp=64, enc_channels=(16, 16), enc_strides=(1, 1),
                  enc_mlp=32, dec_broadcast=8, dec_channels=(16, 16), dec_kernel=3, dec_strides=(2, 2),
                  predictor_mlp=64)


def boxes_video(n: int, seed: int = 0) -> torch.Tensor:
    """(n, 2, 3, 32, 32): two coloured squares on black that move one pixel between frames."""
    rng = np.random.default_rng(seed)
    v = np.zeros((n, 2, 3, 32, 32), np.float32)
    for i in range(n):
        for colour in rng.uniform(0.3, 1.0, (2, 3)):
            y, x = rng.integers(2, 22, 2)
            for t in range(2):
                v[i, t, :, y + t:y + t + 7, x:x + 7] = colour[:, None, None]
    return torch.from_numpy(v)


def test_presets_match_the_paper_table():
    light, base = preset("light", num_slots=30), preset("base")
    assert light.enc_strides == (2, 1, 1, 1) and light.enc_mlp == 128 and light.dec_channels == (64, 32, 16, 8)
    assert base.enc_strides == (1, 1, 1, 1) and base.enc_mlp == 256 and base.dec_channels == (64, 64, 64, 64)
    assert light.dec_broadcast == base.dec_broadcast == 24 and light.iterations == 2 and light.slot_size == 128
    assert preset("light", num_slots=7).num_slots == 7
    colour, fg = preset("cpu-colour"), preset("cpu-fg")
    assert (colour.resolution, colour.num_slots, colour.slot_size) == (fg.resolution, fg.num_slots, fg.slot_size)
    assert colour.attend_foreground and not colour.encoder_position and colour.slot_init == "learned"
    assert colour.feature_size == colour.resolution and colour.enc_kernel == 1  # one input per pixel
    with pytest.raises(ValueError, match="unknown SAVi preset"):
        preset("huge")
    with pytest.raises(ValueError, match="decoder output"):
        SAViConfig(resolution=100)


def test_shapes_and_masks_sum_to_one():
    model = SAVi(TINY)
    out = model(boxes_video(3))
    assert out["recon"].shape == (3, 2, 3, 32, 32) and out["slots"].shape == (3, 2, 4, 32)
    assert out["masks"].shape == (3, 2, 4, 1, 32, 32)
    assert torch.allclose(out["masks"].sum(dim=2), torch.ones(3, 2, 1, 32, 32), atol=1e-5)
    with pytest.raises(ValueError, match="expected video"):
        model(torch.zeros(1, 2, 3, 16, 16))


def test_tiny_model_overfits_a_handful_of_frames():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # hundreds of tiny ops per step: threads only add synchronisation
    model = SAVi(replace(TINY, slot_position=True))  # the cpu preset's decoder
    video = boxes_video(2)
    opt = torch.optim.Adam(model.parameters(), lr=6e-3)
    first = model.loss(video)[0].item()
    for _ in range(150):
        loss, _ = model.loss(video)
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.set_num_threads(threads)
    assert loss.item() < first / 2.5, (first, loss.item())


def test_bilevel_slot_attention_trains_the_initial_slots_through_the_last_round_only():
    torch.manual_seed(0)
    video = boxes_video(2)
    plain, bilevel = SAVi(TINY), SAVi(replace(TINY, bilevel=True))
    bilevel.load_state_dict(plain.state_dict())
    with torch.no_grad():
        assert torch.allclose(plain(video)["slots"], bilevel(video)["slots"], atol=1e-6)  # same forward
    grads = []
    for model in (plain, bilevel):
        model.loss(video)[0].backward()
        grads.append(model.init_slots.grad.clone())
    assert grads[1].abs().sum() > 0 and not torch.allclose(grads[0], grads[1])


def test_gaussian_initial_slots_are_drawn_in_training_and_fixed_in_eval():
    model = SAVi(replace(TINY, slot_init="gaussian"))
    first, second = model.initial_slots(3), model.initial_slots(3)
    assert first.shape == (3, 4, 32) and not torch.allclose(first, second)  # fresh draws per clip
    model.eval()
    fixed = model.initial_slots(3)
    assert torch.equal(fixed, model.initial_slots(3)) and torch.equal(fixed[0], fixed[2])
    other = SAVi(replace(TINY, slot_init="gaussian")).eval()
    other.load_state_dict(model.state_dict())
    assert torch.equal(other.initial_slots(1), fixed[:1])  # the same draw in every process
    with pytest.raises(ValueError, match="slot_init"):
        replace(TINY, slot_init="random")


def test_slot_position_ends_each_slot_in_the_centroid_and_spread_of_its_attention():
    torch.manual_seed(0)
    model = SAVi(replace(TINY, slot_position=True)).eval()
    assert model.config.slot_dim == 32 + 4
    video = boxes_video(2)
    with torch.inference_mode():
        out = model(video)
        slots = out["slots"]  # (2, 2, 4, 36)
        assert slots.shape == (2, 2, 4, 36) and out["masks"].shape == (2, 2, 4, 1, 32, 32)
        # the centroid is the attention-weighted mean of the feature grid: recompute it
        inputs = model.features(video[:, 0])
        _, attn, _ = model.slot_attention(inputs, model.initial_slots(2))  # (2, N, 4)
        g = model.input_grid
        assert torch.allclose(slots[:, 0, :, 32:34], torch.einsum("bnk,nc->bkc", attn, g), atol=1e-5)
        assert ((slots[..., 34:] >= 0.02 - 1e-6) & (slots[..., 34:] <= 0.5 + 1e-6)).all()
        # the decoder reads the position: moving a slot's centroid moves what it draws
        z = slots[:, 0].clone()
        shifted = z.clone()
        shifted[..., 32:34] = (shifted[..., 32:34] + 0.25).clamp(0, 1)
        assert not torch.allclose(model.decode(z)[2], model.decode(shifted)[2])
        cont = model.encode(video[:, 1:], prev_slots=slots[:, 0])  # continuing past a window
    assert torch.allclose(cont[:, 0], slots[:, 1], atol=1e-5)


def test_attend_foreground_gives_black_cells_no_attention_and_keeps_empty_frames_finite():
    torch.manual_seed(0)
    model = SAVi(replace(TINY, slot_position=True, attend_foreground=True)).eval()
    video = boxes_video(2)
    video[1, 1] = 0.0  # a frame without any vehicle
    with torch.inference_mode():
        feats = model.features(video.flatten(0, 1))  # (4, N, E + 1): the mask rides along
        assert feats.shape[-1] == TINY.enc_mlp + 1
        inputs, mask = feats[..., :-1], feats[..., -1] > 0.5
        _, attn, share = model.slot_attention(inputs, model.initial_slots(4), mask)  # (4, N, K)
        black = video.flatten(0, 1).amax(dim=1).flatten(1) == 0  # (4, N): TINY's encoder has stride 1
        assert attn[:3][black[:3]].abs().max() < 1e-6  # frames with vehicles: black cells get nothing
        assert torch.allclose(attn.sum(dim=1), torch.ones(4, 4), atol=1e-5)
        assert mask[3].all() and torch.isfinite(attn[3]).all()  # the empty frame reads every cell
        out = model(video)
        # the position of every slot is a weighted mean of vehicle cells only
        assert torch.isfinite(out["slots"]).all() and torch.isfinite(out["recon"]).all()
        assert torch.allclose(model.attend(feats.unflatten(0, (2, 2))), out["slots"], atol=1e-6)


def test_slot_share_is_the_share_of_inputs_won_and_a_slot_that_won_nothing_draws_nothing():
    torch.manual_seed(0)
    model = SAVi(replace(TINY, slot_position=True, attend_foreground=True, slot_share=True)).eval()
    assert model.config.slot_dim == 32 + 4 + 1
    with torch.inference_mode():
        slots = model(boxes_video(2))["slots"]  # (2, 2, 4, 37)
        share = slots[..., -1]
        assert torch.allclose(share.sum(dim=-1), torch.ones(2, 2), atol=1e-5) and (share >= 0).all()
        z = slots[0, 0].clone()  # (4, 37)
        z[0, -1] = 0.0  # slot 0 won nothing
        masks = model.decode(z)[2]  # (4, 1, H, W)
        assert masks[0].max() < 1e-3 * masks[1:].sum(dim=0).min()
    with pytest.raises(ValueError, match="slot_share"):
        replace(TINY, slot_share=True)


def test_empty_inputs_take_attention_but_not_part_in_a_slots_position():
    torch.manual_seed(0)
    model = SAVi(replace(TINY, slot_position=True, attend_foreground=True, empty_inputs=3)).eval()
    video = boxes_video(2)
    with torch.inference_mode():
        feats = model.features(video[:, 0])
        inputs, mask = feats[..., :-1], feats[..., -1] > 0.5
        _, attn, _ = model.slot_attention(inputs, model.initial_slots(2), mask)
        N = inputs.shape[1]
        assert attn.shape == (2, N + 3, 4) and (attn[:, N:] > 0).all()  # the empty inputs are always read
        on_cells = attn[:, :N] / attn[:, :N].sum(dim=1, keepdim=True)
        centre = torch.einsum("bnk,nc->bkc", on_cells, model.input_grid)
        assert torch.allclose(model.encode(video[:, :1])[:, 0, :, 32:34], centre, atol=1e-5)
    with pytest.raises(ValueError, match="empty_inputs"):
        replace(TINY, empty_inputs=-1)


def test_a_lower_attention_temperature_gives_each_input_more_wholly_to_one_slot():
    torch.manual_seed(0)
    video = boxes_video(2)[:, 0]
    shares = []
    for temperature in (1.0, 0.1):
        torch.manual_seed(0)
        model = SAVi(replace(TINY, attention_temperature=temperature)).eval()
        with torch.inference_mode():
            inputs = model.features(video)
            k = model.slot_attention.k(model.slot_attention.norm_inputs(inputs))
            q = model.slot_attention.q(model.slot_attention.norm_slots(model.initial_slots(2)))
            logits = torch.bmm(k, q.transpose(1, 2)) * model.slot_attention.scale  # (B, N, K)
        shares.append(logits.softmax(-1).amax(-1).mean())  # how much of an input its top slot takes
    assert shares[1] > shares[0]
    with pytest.raises(ValueError, match="attention_temperature"):
        replace(TINY, attention_temperature=0.0)


def test_without_encoder_position_one_colour_gives_one_input_wherever_it_is():
    video = boxes_video(1)[:, 0]  # (1, 3, 32, 32): two squares of two colours
    colour = video[0, :, :, :].flatten(1).T  # (H*W, 3)
    first = colour[(colour > 0).any(1)][0]
    same = (colour == first).all(1)  # the pixels of the first square
    for position, alike in ((True, False), (False, True)):
        torch.manual_seed(0)
        cfg = replace(TINY, enc_kernel=1, slot_position=True, encoder_position=position)
        with torch.inference_mode():
            inputs = SAVi(cfg).features(video)[0]  # (N, E), one input per pixel
        spread = inputs[same].std(0).max()
        assert (spread < 1e-5) == alike, (position, spread)
    with pytest.raises(ValueError, match="slot_position"):
        replace(TINY, encoder_position=False)


def test_value_position_puts_a_vehicles_place_in_its_slot_and_leaves_binding_to_colour():
    """One square moved 9 px: with a position-free encoder the latents do not change (the
    slot's place is only its centroid); with value_position they do, while the keys that
    decide which slot wins which cell stay the same."""
    video = torch.zeros(2, 1, 3, 32, 32)
    video[0, 0, :, 4:10, 4:10] = 0.8
    video[1, 0, :, 13:19, 4:10] = 0.8  # the same square, 9 px lower
    moved = {}
    for value_position in (False, True):
        torch.manual_seed(0)
        cfg = replace(TINY, enc_kernel=1, slot_position=True, encoder_position=False, attend_foreground=True,
                      empty_inputs=2, value_position=value_position)
        model = SAVi(cfg).eval()
        with torch.inference_mode():
            z = model.encode(video)[:, 0, :, :cfg.slot_size]  # (2, K, D)
            inputs = model.features(video[:, 0])[..., :-1]
            keys = model.slot_attention.k(model.slot_attention.norm_inputs(inputs))  # (2, N, D)
        moved[value_position] = (z[0] - z[1]).abs().max().item()
        on = video[:, 0].amax(1).flatten(1) > 0  # (2, N) the square's cells, one per pixel
        assert torch.allclose(keys[0][on[0]], keys[1][on[1]], atol=1e-6)
    assert moved[False] < 1e-5 and moved[True] > 1e-2, moved


def test_colour_features_keep_every_two_palette_colours_apart():
    """What the encoder's first conv reads of each palette colour, centred over its channels
    (as the LayerNorm after the convs sees a direction): on RGB alone some colours point the
    same way (teal and cyan), with the Fourier features no two are alike."""
    from bevkit.raster.instances import PALETTE
    frames = torch.from_numpy(PALETTE.astype(np.float32) / 255.0).T[None, :, :, None]  # (1, 3, 14, 1)
    worst = {}
    for features in (0, 16):
        enc = SAVi(replace(TINY, colour_features=features)).encoder
        v = enc.pixel_features(frames)[0, :, :, 0].T  # (14, 3 + 2F)
        v = v - v.mean(1, keepdim=True)
        v = v / v.norm(dim=1, keepdim=True)
        worst[features] = (v @ v.T - 2 * torch.eye(14)).max().item()  # the most alike pair's cosine
    assert worst[0] > 0.95 and worst[16] < 0.6, worst
    assert SAVi(replace(TINY, colour_features=4)).encoder.cnn[0].in_channels == 3 + 2 * 4
    assert torch.equal(SAVi(replace(TINY, colour_features=4)).encoder.freqs,
                       SAVi(replace(TINY, colour_features=4)).encoder.freqs)  # rebuilt from the config alone
    torch.manual_seed(0)
    assert SAVi(replace(TINY, colour_features=4))(boxes_video(1))["recon"].isfinite().all()
    for bad in (dict(colour_features=-1), dict(colour_scale=0.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            replace(TINY, **bad)


def test_foreground_weight_scales_the_vehicle_pixels_of_the_loss():
    torch.manual_seed(0)
    model = SAVi(TINY)
    video = boxes_video(2)
    torch.manual_seed(1)
    plain, out = model.loss(video)
    assert torch.allclose(plain, ((out["recon"] - video) ** 2).mean())
    torch.manual_seed(1)
    weighted, out = model.loss(video, fg_weight=10.0)
    err = ((out["recon"] - video) ** 2).sum(dim=2)  # (B, T, H, W)
    fg = video.amax(dim=2) > 0
    expected = (10 * err[fg].sum() + err[~fg].sum()) / (3 * (10 * fg.sum() + (~fg).sum()))
    assert torch.allclose(weighted, expected)


def test_options_at_their_default_are_not_recorded_so_older_runs_stay_current():
    from bevkit.slots.train import SlotTrainConfig
    assert "fg_weight" not in SlotTrainConfig().params()
    recorded = preset("cpu").to_dict()
    assert not {"attend_foreground", "slot_share", "empty_inputs", "attention_temperature",
                "encoder_position", "colour_features", "colour_scale", "value_position"} & set(recorded)
    assert SAViConfig.from_dict(recorded) == preset("cpu")
    assert preset("cpu-fg").to_dict()["attend_foreground"] is True
    assert SlotTrainConfig(fg_weight=10).params()["fg_weight"] == 10
    with pytest.raises(ValueError, match="fg_weight"):
        SlotTrainConfig(fg_weight=0.5)


def test_shared_feature_path_equals_plain_encode():
    torch.manual_seed(1)
    model = SAVi(TINY).eval()
    video = boxes_video(3)
    with torch.inference_mode():
        plain = model.encode(video)
        feats = model.features(video.flatten(0, 1)).unflatten(0, (3, 2))
        shared = model.attend(feats)
        cont = model.encode(video[:, 1:], prev_slots=plain[:, 0])  # continuing past a window
    assert torch.allclose(plain, shared, atol=1e-6)
    assert torch.allclose(cont[:, 0], plain[:, 1], atol=1e-6)


def test_checkpoint_round_trip(tmp_path):
    model = SAVi(TINY).eval()
    save_checkpoint(tmp_path / "c.pt", model, {"step": 3})
    again, ck = load_checkpoint(tmp_path / "c.pt")
    assert again.config == TINY and ck["step"] == 3
    video = boxes_video(2)
    with torch.inference_mode():
        assert torch.equal(model.encode(video), again.eval().encode(video))
    assert len(checkpoint_hash(tmp_path / "c.pt")) == 16
    with pytest.raises(ValueError, match="must not override"):
        save_checkpoint(tmp_path / "d.pt", model, {"config": {}})
    assert not list(tmp_path.glob(".tmp-*"))  # nothing half-written left behind


# ---- on a real (tiny) rasterised dataset ---------------------------------------------------------

def _cfg(**kw):
    from bevkit.slots.train import SlotTrainConfig
    return SlotTrainConfig(**{"preset": "cpu", "num_slots": 4, "resolution": 32, "steps": 6, "batch_size": 2,
                              "warmup": 2, "eval_clips": 4, "checkpoint_every": 3, **kw})


def test_train_resumes_after_a_crash_to_the_same_weights(rastered_dataset, tmp_path, monkeypatch):
    from bevkit.slots import train as train_mod
    from bevkit.slots.data import FrameBank

    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        shutil.copytree(rastered_dataset, d)
    result = train_mod.train(a, _cfg(), progress=False, log=lambda *_: None)
    assert 0.0 <= result["miou"]["mean"] <= 1.0 and result["split"] == "val"

    real, calls = FrameBank.sample, {"n": 0}

    def crash_at_step_5(self, *args, **kw):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(self, *args, **kw)

    monkeypatch.setattr(FrameBank, "sample", crash_at_step_5)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(b, _cfg(), progress=False, log=lambda *_: None)
    assert not Dataset(b).savi_checkpoint().exists()
    monkeypatch.setattr(FrameBank, "sample", real)
    train_mod.train(b, _cfg(), progress=False, log=lambda *_: None)  # resumes from step 3
    wa = load_checkpoint(Dataset(a).savi_checkpoint())[0].state_dict()
    wb = load_checkpoint(Dataset(b).savi_checkpoint())[0].state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.fixture(scope="module")
def trained(rastered_dataset, tmp_path_factory):
    from bevkit.slots.train import train

    root = tmp_path_factory.mktemp("trained") / "ds"
    shutil.copytree(rastered_dataset, root)
    train(root, _cfg(), progress=False, log=lambda *_: None)
    return root, Dataset(root).savi_checkpoint()


@pytest.mark.parametrize("length", [2, 4])
def test_sampled_clips_stay_inside_one_episode(rastered_dataset, length):
    from bevkit.slots.data import FrameBank

    bank = FrameBank(rastered_dataset, None, 32)
    starts = bank.starts(length)
    episode = np.searchsorted(bank.offsets, starts, side="right")
    assert (np.searchsorted(bank.offsets, starts + length - 1, side="right") == episode).all()
    assert len(starts) == sum(max(n - length + 1, 0) for n in np.diff(bank.offsets))  # every such start
    video = bank.sample(np.random.default_rng(0), 64, length)
    assert video.shape == (64, length, 3, 32, 32)
    with pytest.raises(SchemaError, match="frames for a clip"):
        bank.sample(np.random.default_rng(0), 1, 10_000)


def test_extraction_is_deterministic_matches_the_model_and_feeds_the_dataset(trained, tmp_path):
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    from bevkit.raster.store import BEVStore
    from bevkit.slots.data import FrameBank
    from bevkit.slots.extract import extract
    from bevkit.slots.store import SlotStore

    root, ckpt = trained
    s1 = extract(root, ckpt, name="one", batch=5, progress=False)
    s2 = extract(root, ckpt, name="two", batch=64, progress=False)
    assert s1.frames == s2.frames == sum(BEVStore(root).frames(e) for e in BEVStore(root).episodes)
    one, two = SlotStore(root, "one"), SlotStore(root, "two")
    assert one.checkpoints() == {checkpoint_hash(ckpt)}
    extract(root, ckpt, name="again", batch=5, progress=False)
    again = SlotStore(root, "again")
    for e in one.episodes:
        assert np.array_equal(one.read(e), again.read(e))  # the same run, the same slots
        # another batch size may pick other conv kernels: the same slots up to float16 rounding
        np.testing.assert_allclose(one.read(e).astype(np.float32), two.read(e).astype(np.float32), rtol=0, atol=2e-3)
    # frame t's slots are those of the clip (t-1, t) through the plain model
    model = load_checkpoint(ckpt)[0].eval()
    bank = FrameBank(root, None, model.config.resolution)
    prev, cur = bank.windows(0)
    with torch.inference_mode():
        ref = model.encode(torch.stack([bank.rgb(prev[:4]), bank.rgb(cur[:4])], dim=1))[:, 1]
    assert np.allclose(one.read(bank.episodes[0])[:4], ref.numpy(), atol=2e-3)  # float16 store
    assert extract(root, ckpt, name="one", progress=False).skipped == len(one.episodes)  # resumable
    ds = CarFormerDataset(root, "train", SampleConfig(representation="slots", slots_name="one"))
    assert ds[0]["scene"].shape == (1, 4, model.config.slot_dim)


def test_cli_train_extract_eval_and_bad_input(trained, tmp_path, capsys, monkeypatch):
    import bevkit.slots.train as train_mod
    root, ckpt = trained
    bars = []
    real_bar = train_mod.progress_bar
    monkeypatch.setattr(train_mod, "progress_bar", lambda **kw: bars.append(kw["enabled"]) or real_bar(**kw))
    assert main(["slots", "eval", str(root), "--checkpoint", str(ckpt), "--clips", "4",
                 "--out", str(tmp_path / "e.json")]) == 0
    assert "FG-ARI" in capsys.readouterr().out and (tmp_path / "e.json").exists()
    assert main(["slots", "eval", str(root), "--checkpoint", str(ckpt), "--clips", "4", "--quiet"]) == 0
    assert bars == [True, False]  # a bar, but not under --quiet
    assert main(["slots", "extract", str(root), "--checkpoint", str(ckpt), "--name", "cli", "--quiet"]) == 0
    assert main(["slots", "train", str(tmp_path / "nowhere")]) == 2
    assert main(["slots", "extract", str(root), "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert main(["slots", "eval", str(root), "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert main(["slots", "train", str(root), "--preset", "huge"]) == 2
    assert "unknown SAVi preset 'huge'" in capsys.readouterr().err
    assert main(["slots", "train", str(root), "--set", "fg_weigth=2"]) == 2  # a key's name, checked before work
    assert "fg_weigth: unknown key (did you mean fg_weight?)" in capsys.readouterr().err
    assert main(["slots", "train", str(root), "--set", "warmup=-1"]) == 2
    assert "warmup" in capsys.readouterr().err
    assert main(["slots", "train", str(root), "--clip-length", "1"]) == 2  # a clip needs a frame to carry to
    assert main(["slots", "train", str(root), "--set", "fg_weight=0.5"]) == 2  # vehicles weigh at least as black
    err = capsys.readouterr().err
    assert "Traceback" not in err and "fg_weight: must be >= 1" in err


def test_a_run_made_before_the_common_file_names_is_still_read(trained, tmp_path, capsys):
    from bevkit.slots.train import train

    root = tmp_path / "ds"
    shutil.copytree(trained[0], root)
    run = Dataset(root).savi_dir()
    for new, old in (("best.pt", "checkpoint.pt"), ("metrics.jsonl", "log.jsonl"), ("result.json", "eval.json")):
        (run / new).rename(run / old)
    before = json.loads((run / "eval.json").read_text())
    assert train(root, _cfg(), progress=False, log=lambda *_: None) == before  # done: not trained again
    assert not (run / "best.pt").exists()
    assert main(["slots", "eval", str(root), "--clips", "4", "--quiet"]) == 0  # its default checkpoint
    assert main(["slots", "extract", str(root), "--checkpoint", str(run / "best.pt"), "--name", "old",
                 "--quiet"]) == 0  # the new name given by hand
    assert main(["slots", "eval", str(root), "--checkpoint", str(tmp_path / "best.pt")]) == 2
    assert "run `bevkit slots train` first" in capsys.readouterr().err


def test_slots_train_reads_the_keys_of_a_pipelines_slots_train_table(tmp_path, monkeypatch, capsys):
    """--config reads what a pipeline's [slots.train] holds; options, then --set, go over it."""
    import bevkit.slots.train as train_mod
    from bevkit.pipeline_config import read_toml
    from bevkit.slots.train import SlotTrainConfig

    (tmp_path / "manifest.json").write_text("{}")
    table = read_toml(Path(__file__).parents[2] / "pipelines" / "cpu-reference.toml")["slots"]["train"]
    seen = []
    score = {"mean": 0.0, "std": 0.0, "n": 0}
    result = {"split": "test", "frames": 0, "fg_ari": score, "miou": score, "parameters": 0}
    monkeypatch.setattr(train_mod, "train", lambda root, cfg, **kw: seen.append(cfg) or result)
    config = tmp_path / "savi.toml"
    config.write_text("\n".join(f"{k} = {v!r}" for k, v in table.items()))
    assert main(["slots", "train", str(tmp_path), "--config", str(config), "--steps", "5", "--set", "warmup=7"]) == 0
    assert seen == [SlotTrainConfig(**{**table, "steps": 5, "warmup": 7})]
    assert main(["slots", "train", "--list-keys"]) == 0
    assert "fg_weight" in capsys.readouterr().out


def test_a_slots_redo_interrupted_after_training_resumes_into_a_fresh_extraction(rastered_dataset, tmp_path,
                                                                                 monkeypatch):
    """The pipeline redoes the stage when what it depends on changed; killed between the
    halves, the next run must extract with the new checkpoint, not meet the old one's entry."""
    import bevkit.stages.slots as stage_module
    from bevkit.stages.slots import SlotsConfig, run
    from bevkit.slots.store import SlotStore
    from bevkit.slots.train import SlotTrainConfig

    root = tmp_path / "ds"
    shutil.copytree(rastered_dataset, root)
    tiny = dict(num_slots=3, resolution=32, steps=3, batch_size=2, warmup=1, eval_clips=4)
    quiet = dict(progress=False, log=lambda *_: None)
    run(root, SlotsConfig(train=SlotTrainConfig(**tiny)), **quiet)
    redo = SlotsConfig(train=SlotTrainConfig(**tiny, seed=1))

    def killed(*_a, **_k):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(stage_module, "extract", killed)  # the stage's second half
        with pytest.raises(KeyboardInterrupt):
            run(root, redo, force=True, **quiet)
    run(root, redo, **quiet)  # resumes: training is done, extraction starts afresh
    ckpt = Dataset(root).savi_checkpoint(redo.name)
    assert SlotStore(root, redo.name).checkpoints() == {checkpoint_hash(ckpt)}


def test_an_extraction_killed_and_resumed_counts_every_frame(trained, tmp_path, monkeypatch):
    import bevkit.slots.extract as ex
    from bevkit.raster.store import BEVStore
    from bevkit.slots.extract import extract
    from bevkit.stores.manifest import Manifest

    root, ckpt = trained
    real, written = ex.write_slots, []

    def killed_after_one_episode(path, *a, **kw):
        if written:
            raise KeyboardInterrupt
        written.append(path)
        real(path, *a, **kw)

    monkeypatch.setattr(ex, "write_slots", killed_after_one_episode)
    with pytest.raises(KeyboardInterrupt):
        extract(root, ckpt, name="killed", progress=False)
    monkeypatch.setattr(ex, "write_slots", real)
    summary = extract(root, ckpt, name="killed", progress=False)
    store = BEVStore(root)
    total = sum(store.frames(e) for e in store.episodes)
    assert summary.skipped == 1 and 0 < summary.frames < total and summary.stored == total
    assert Manifest.load(root).stage("slots-extract:killed")["counts"]["frames_encoded"] == total
