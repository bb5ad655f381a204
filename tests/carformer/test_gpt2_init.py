"""`--init` from a Hugging Face GPT-2 folder: the backbone computes what transformers' GPT2Model
computes with the same weights; a folder of other sizes is refused in one line, exit 2."""
import json
import shutil

import pytest
import torch

from bevkit.carformer.checkpoint import init_model, init_sha
from bevkit.carformer.model import CarFormer, CarFormerConfig
from bevkit.cli import main

from test_carformer_model import gpt2_state_dict

SIZES = dict(n_layer=2, n_head=4, n_embd=64, n_inner=256)


def model_config(**kw):
    """Block attention off: the mask is plain causal, as GPT2Model's."""
    base = dict(representation="attributes", context=1, num_objects=5, scene_dim=6, target_bins=(4, 5),
                speed_bins=6, waypoint_bins=(7, 8), dropout=0.0, block_attention=False, **SIZES)
    return CarFormerConfig(**{**base, **kw})


def hf_folder(tmp_path, weights: str):
    """A randomly initialised transformers GPT2Model (every parameter random, biases and norms
    included) saved with save_pretrained -> (the model in eval mode, its folder)."""
    transformers = pytest.importorskip("transformers", reason="transformers is not installed (pip install "
                                                              "'bevkit[hf]'): nothing to compare with")
    torch.manual_seed(0)
    config = transformers.GPT2Config(n_positions=64, vocab_size=50, bos_token_id=None, eos_token_id=None,
                                     resid_pdrop=0.0, embd_pdrop=0.0, attn_pdrop=0.0, **SIZES)
    hf = transformers.GPT2Model(config).eval()
    with torch.no_grad():
        for p in hf.parameters():
            p.copy_(torch.randn_like(p) * 0.2)
    folder = tmp_path / weights
    hf.save_pretrained(folder, safe_serialization=weights == "model.safetensors")
    if weights == "pytorch_model.bin" and not (folder / weights).exists():
        # transformers >= 5 writes safetensors only; the .bin of earlier releases is the state dict, torch.save'd
        (folder / "model.safetensors").unlink()
        torch.save(hf.state_dict(), folder / weights)
    assert sorted(p.name for p in folder.iterdir()) == sorted(["config.json", weights])
    return hf, folder


@pytest.mark.parametrize("weights", ["model.safetensors", "pytorch_model.bin"])
def test_a_hf_gpt2_folder_gives_transformers_hidden_states(tmp_path, weights):
    hf, folder = hf_folder(tmp_path, weights)
    cfg = model_config()
    model = CarFormer(cfg).eval()
    L = cfg.seq_len
    assert torch.equal(model.attn_mask, torch.ones(L, L, dtype=torch.bool).tril())
    x = torch.randn(3, L, 64, generator=torch.Generator().manual_seed(1))

    def ours():  # bevkit adds its learned positions in embed(); GPT2Model adds its wpe to inputs_embeds
        with torch.no_grad():
            return model.backbone(x + model.transformer.wpe(model.positions))

    with torch.no_grad():
        theirs = hf(inputs_embeds=x, use_cache=False).last_hidden_state
    assert (ours() - theirs).abs().max() > 1e-2  # before loading: another model
    logged = []
    init_model(model, cfg, {}, folder, logged.append)
    assert (ours() - theirs).abs().max() < 1e-5
    assert "initialised 27 backbone tensors" in logged[0] and "wte.weight" in logged[0]


def write_folder(path, config: dict, weights="pytorch_model.bin", n_layer=2, H=64):
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"model_type": "gpt2", **config}))
    sd = gpt2_state_dict(n_layer=n_layer, H=H, positions=256, prefix="")
    if weights == "model.safetensors":
        from safetensors.torch import save_file
        save_file({k: v.contiguous() for k, v in sd.items()}, str(path / weights))
    elif weights:
        torch.save(sd, path / weights)
    return path


FITS = dict(n_positions=256, **SIZES)


def test_a_folder_of_other_sizes_is_refused_naming_each_mismatch(tmp_path):
    cfg = model_config()
    model = CarFormer(cfg)
    before = model.transformer.h[0].attn.c_attn.weight.clone()
    folder = write_folder(tmp_path / "big", {**FITS, "n_layer": 3, "n_head": 2, "n_inner": None, "n_positions": 8},
                          n_layer=3)
    with pytest.raises(ValueError) as e:
        init_model(model, cfg, {}, folder, print)
    text = str(e.value)
    assert "\n" not in text and text.startswith(f"{folder / 'config.json'} does not fit this model")
    assert "n_layer 3 (this model 2)" in text and "n_head 2 (this model 4)" in text
    assert "n_inner" not in text  # None: 4 x n_embd, this model's 256
    assert f"n_positions 8 (the sequence has {cfg.seq_len}" in text
    assert text.endswith("train with --set n_layer=3 --set n_head=2")
    assert torch.equal(model.transformer.h[0].attn.c_attn.weight, before)  # nothing loaded
    other = write_folder(tmp_path / "relu", {**FITS, "activation_function": "relu", "n_inner": 128})
    with pytest.raises(ValueError, match=r"n_inner 128 \(this model 256\), activation_function relu \(bevkit's "
                                         r"blocks use gelu_new\); train with --set n_inner=128$"):
        init_model(model, cfg, {}, other, print)


def test_a_folder_without_config_or_weights_is_refused(tmp_path):
    cfg = model_config()
    bare = write_folder(tmp_path / "bare", FITS)
    (bare / "config.json").unlink()
    with pytest.raises(ValueError, match="holds config.json beside its weights"):
        init_model(CarFormer(cfg), cfg, {}, bare, print)
    empty = write_folder(tmp_path / "empty", FITS, weights=None)
    with pytest.raises(ValueError, match="neither model.safetensors nor pytorch_model.bin"):
        init_model(CarFormer(cfg), cfg, {}, empty, print)
    assert init_sha(empty) is None
    (empty / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable JSON file"):
        init_model(CarFormer(cfg), cfg, {}, empty, print)


def test_a_folder_is_named_by_its_config_and_weights(tmp_path):
    folder = write_folder(tmp_path / "g", FITS, weights="model.safetensors")
    first = init_sha(folder)
    assert first and len(first) == 16
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "n_positions": 512}))
    assert init_sha(folder) != first


@pytest.fixture
def ds(fitted, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(fitted, root)
    return root


def test_train_init_from_a_folder_through_the_cli(ds, tmp_path, capsys):
    quick = dict(n_layer=2, n_head=2, n_embd=64, n_inner=256, n_positions=256)  # the quickstart preset's sizes
    wrong = write_folder(tmp_path / "wrong", {**quick, "n_head": 4})
    args = ["train", str(ds), "--representation", "attributes", "--epochs", "1", "--quiet", "--name", "hf"]
    assert main([*args, "--init", str(wrong)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "n_head 4 (this model 2)" in err and "--set n_head=4" in err
    assert not (ds / "carformer" / "hf").exists()
    good = write_folder(tmp_path / "good", quick, weights="model.safetensors")
    assert main([*args, "--init", str(good), "--lr", "1e-9"]) == 0
    assert f"initialised 27 backbone tensors from {good}" in capsys.readouterr().out
    ck = torch.load(ds / "carformer" / "hf" / "best.pt", weights_only=True)
    sd = gpt2_state_dict(n_layer=2, H=64, positions=256, prefix="")
    assert torch.allclose(ck["state_dict"]["transformer.h.1.mlp.c_fc.weight"], sd["h.1.mlp.c_fc.weight"].t(),
                          atol=1e-4)
