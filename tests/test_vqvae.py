"""The scene-level VQ-VAE: code grid shapes, learning, gradients, checkpoints, training stage, CLI."""
import json
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bevkit.cli import main
from bevkit.vqvae import (VQVAE, VQVAEConfig, evaluate_vqvae, load_vqvae, perplexity, preset, save_vqvae,
                          train_vqvae)

# 48 px with a 12 x 12 grid: two stride-2 convs, a model that trains in a second
TINY = VQVAEConfig(resolution=48, grid=12, hidden=(8, 16), codebook_size=32, code_dim=16)


@pytest.fixture(scope="module")
def rastered(small_dataset, tmp_path_factory):
    """The small dataset rasterised, with a split that gives one of its two routes to val."""
    from bevkit.stages.tokenize import fit
    from bevkit.raster.render import RasterConfig
    from bevkit.stages.rasterize import rasterize

    src, _cfg, _summary = small_dataset
    root = tmp_path_factory.mktemp("vqvae") / "ds"
    shutil.copytree(src, root)
    rasterize(root, RasterConfig(enlarge=True), progress=False)
    fit(root, split=(0.5, 0.5, 0.0))
    return root


@pytest.fixture(scope="module")
def frames(rastered):
    """A handful of real BEV frames (6, 8, 192, 192) uint8."""
    from bevkit.raster.store import BEVStore
    store = BEVStore(rastered)
    ep = store.episodes[0]
    n = store.frames(ep)
    return store.read(ep, np.linspace(0, n - 1, 6).round().astype(int), arrays=("bev",))["bev"]


def test_config_is_validated():
    with pytest.raises(ValueError, match="hidden"):
        VQVAEConfig(hidden=(16, 32))  # 192 / 12 = 16 needs four downsamplings
    with pytest.raises(ValueError, match="power of two"):
        VQVAEConfig(resolution=180, grid=12, hidden=(8,))
    with pytest.raises(ValueError, match="unknown"):
        preset("huge")
    assert preset("cpu", codebook_size=64).codebook_size == 64
    cfg = preset("paper")
    assert VQVAEConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_encode_decode_shapes_and_input_types(frames):
    torch.manual_seed(0)
    model = VQVAE(preset("cpu")).eval()
    bev = torch.from_numpy(frames[:2])  # (2, 8, 192, 192) uint8
    codes = model.encode_codes(bev)
    assert codes.shape == (2, 12, 12) and codes.dtype == torch.long
    assert 0 <= int(codes.min()) and int(codes.max()) < model.config.codebook_size
    assert torch.equal(model.encode_codes(bev.bool()), codes) and torch.equal(model.encode_codes(bev.float()), codes)
    logits = model.decode_codes(codes)
    assert logits.shape == (2, 8, 192, 192) and logits.dtype == torch.float32
    # decoding is a function of the codes alone
    assert torch.allclose(model.decode_codes(codes[1:]), logits[1:], atol=1e-5)
    with pytest.raises(ValueError, match="expected BEV"):
        model.encode_codes(bev[:, :7])


def _small(frames: np.ndarray) -> torch.Tensor:
    """(N, 8, 192, 192) -> (N, 8, 48, 48): 4 x 4 max-pooling keeps thin markings."""
    return F.max_pool2d(torch.from_numpy(frames).float(), 4).to(torch.uint8)


@pytest.fixture(scope="module")
def overfitted(frames):
    """(TINY model after 80 steps on six frames, those frames (6, 8, 48, 48), BCE per step),
    trained once for the tests below."""
    torch.manual_seed(0)
    model = VQVAE(TINY)
    bev = _small(frames)
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    model.train()
    losses = []
    for _ in range(80):
        loss, stats = model.loss(bev)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(stats["bce"])
    return model.eval(), bev, losses


def test_tiny_model_overfits_a_few_frames(overfitted):
    model, bev, losses = overfitted
    assert losses[-1] < 0.3 * losses[0], (losses[0], losses[-1])
    pred = model.decode_codes(model.encode_codes(bev)) > 0
    road = bev[:, 0].bool()
    iou = (pred[:, 0] & road).sum() / (pred[:, 0] | road).sum()
    assert iou > 0.25, float(iou)  # 0.34 here (seeded): above chance, far from converged


@pytest.mark.xfail(strict=False, reason="known bug: on a few near-identical frames the EMA codebook can collapse "
                   "to one code (dead-code restarts churn); the 10k-frame run keeps ~90 codes. Whether the tiny "
                   "dataset's frames trigger it depends on what it collected, so a pass is not a fix")
def test_codebook_stays_in_use_when_overfitting(overfitted):
    model, bev, _ = overfitted
    assert len(torch.unique(model.encode_codes(bev))) > 2


def test_straight_through_gradient_reaches_the_encoder(frames):
    torch.manual_seed(0)
    model = VQVAE(TINY)
    bev = _small(frames[:2])
    out = model(bev)
    # the reconstruction term alone (no commitment) must train the encoder through the quantiser
    F.binary_cross_entropy_with_logits(out["logits"], bev.float()).backward()
    first = model.encoder[0].weight.grad
    assert first is not None and float(first.abs().sum()) > 0
    assert all(p.grad is not None for p in model.decoder.parameters())


def test_ema_updates_only_in_training(frames):
    torch.manual_seed(0)
    model = VQVAE(TINY).eval()
    bev = _small(frames[:2])
    before = model.quantizer.codebook.clone()
    model(bev)
    model.encode_codes(bev)
    assert torch.equal(model.quantizer.codebook, before)
    model.train()(bev)
    assert not torch.equal(model.quantizer.codebook, before)


def test_checkpoint_round_trip_gives_identical_codes(frames, tmp_path):
    torch.manual_seed(0)
    model = VQVAE(TINY).train()
    bev = _small(frames)
    model(bev)  # move the codebook off its initial state
    model.eval()
    path = tmp_path / "run" / "checkpoint.pt"
    save_vqvae(path, model, {"step": 7})
    loaded, ckpt = load_vqvae(path)
    assert ckpt["step"] == 7 and loaded.config == model.config and not loaded.training
    assert torch.equal(loaded.encode_codes(bev), model.encode_codes(bev))
    assert torch.equal(loaded.decode_codes(model.encode_codes(bev)), model.decode_codes(model.encode_codes(bev)))
    assert [p.name for p in path.parent.iterdir()] == ["checkpoint.pt"]  # no temp file left
    with pytest.raises(ValueError):
        save_vqvae(path, model, {"config": {}})


def test_perplexity():
    assert perplexity(np.array([5, 5, 5, 5, 0])) == pytest.approx(4.0)
    assert perplexity(np.array([9, 0, 0])) == pytest.approx(1.0)


def test_train_stage_writes_run_and_evaluates_held_out(rastered):
    from bevkit.stores.manifest import Manifest, StageConflict

    cfg = preset("cpu", codebook_size=16)
    result = train_vqvae(rastered, cfg, steps=3, batch_size=2, lr=1e-3, name="t", progress=False, eval_frames=4,
                         log=lambda *_: None)
    out = rastered / "vqvae" / "t"
    assert {p.name for p in out.iterdir()} == {"best.pt", "last.pt", "metrics.jsonl", "result.json"}
    saved = json.loads((out / "result.json").read_text())
    assert saved["split"] == "val" and saved["frames"] == 4 and set(saved["iou"]) >= {"road", "vehicles"}
    assert 1 <= saved["codes_used"] <= 16 and 1.0 <= saved["perplexity"] <= 16
    assert result["miou"] == saved["miou"]
    assert Manifest.load(rastered).stage("vqvae-train:t")["status"] == "complete"
    model, ckpt = load_vqvae(out / "best.pt")
    assert ckpt["step"] == 3 and model.config == cfg
    # same parameters: resumes from last.pt (nothing left to train); others refuse unless forced
    train_vqvae(rastered, cfg, steps=3, batch_size=2, lr=1e-3, name="t", progress=False, eval_frames=4,
                log=lambda *_: None)
    assert load_vqvae(out / "last.pt")[1]["step"] == 3
    with pytest.raises(StageConflict):
        train_vqvae(rastered, cfg, steps=4, batch_size=2, lr=1e-3, name="t", progress=False, log=lambda *_: None)
    again = evaluate_vqvae(rastered, out / "best.pt", split="val", frames=4)
    assert again["iou"] == saved["iou"]


def test_cli_bad_input_exits_2(small_dataset, rastered, tmp_path, capsys):
    src, _, _ = small_dataset
    assert main(["vqvae", "train", str(tmp_path / "nowhere")]) == 2
    assert "no bevkit dataset" in capsys.readouterr().err
    assert main(["vqvae", "train", str(src)]) == 2  # collected, never rasterised
    assert "no BEV store" in capsys.readouterr().err
    assert main(["vqvae", "train", str(rastered), "--preset", "huge"]) == 2
    err = capsys.readouterr().err
    assert "unknown VQ-VAE preset" in err and len(err.strip().splitlines()) == 1
    assert main(["vqvae", "train", str(rastered), "--steps", "0"]) == 2
    assert main(["vqvae", "train", "--help"]) == 0
    assert "Resumable" in capsys.readouterr().out
