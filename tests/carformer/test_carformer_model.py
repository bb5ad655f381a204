"""CarFormer network: the block mask, no leaks from later tokens, overfitting a batch per
representation, GPT-2 state dicts."""
import numpy as np
import pytest
import torch

from bevkit.carformer.gpt2 import load_gpt2, read_state_dict
from bevkit.carformer.loss import LossWeights, compute_loss
from bevkit.carformer.model import CarFormer, CarFormerConfig, attention_mask


def tiny(rep="slots", **kw):
    base = dict(representation=rep, context=2, num_objects=5, scene_dim=8 if rep != "attributes" else 6,
                target_bins=(4, 5), speed_bins=6, waypoint_bins=(7, 8), n_layer=2, n_head=2, n_embd=32, n_inner=64,
                dropout=0.0)
    return CarFormerConfig(**{**base, **kw})


def batch(cfg, B=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    T, K, W = cfg.context, cfg.num_objects, cfg.waypoints
    b = dict(target_point=torch.stack([torch.randint(0, cfg.target_bins[i], (B, T), generator=g) for i in (0, 1)], -1),
             target_point_xy=torch.randn(B, T, 2, generator=g) * 10, light=torch.randint(0, 2, (B, T), generator=g),
             speed=torch.randint(0, cfg.speed_bins, (B, T), generator=g), route=torch.randn(B, T, 2, 6, generator=g),
             waypoints=torch.randn(B, T, W, 2, generator=g).cumsum(2),
             waypoint_tokens=torch.stack([torch.randint(0, cfg.waypoint_bins[i % 2], (B, T), generator=g)
                                          for i in range(2 * W)], -1))
    if cfg.representation == "bev":
        b["scene"] = torch.randint(0, cfg.scene_dim, (B, T, K), generator=g)
        b["scene_future"] = torch.randint(0, cfg.scene_dim, (B, T, K), generator=g)
    else:
        b["scene"] = torch.randn(B, T, K, cfg.scene_dim, generator=g)
        b["scene_future"] = torch.randn(B, T, K, cfg.scene_dim, generator=g)
    if cfg.representation == "attributes":
        b["scene_mask"] = torch.rand(B, T, K, generator=g) > 0.3
        b["scene_future_mask"] = torch.rand(B, T, K, generator=g) > 0.3
    return b


def test_block_mask_members_see_each_other_and_the_rest_is_causal():
    cfg = tiny(context=2)
    m = attention_mask(cfg)
    S, K = cfg.step_len, cfg.num_objects
    block = list(range(4, 4 + K + 2))  # z_1..z_K, r_1, r_2 of step 0
    for i in block:
        for j in block:
            assert m[i, j], (i, j)
    causal = torch.ones_like(m).tril()
    extra = m & ~causal
    # the only non-causal entries are inside one step's block
    for i, j in extra.nonzero().tolist():
        assert i // S == j // S and (i % S) in block and (j % S) in block
    assert extra.sum() == 2 * (len(block) * (len(block) - 1) // 2)  # every pair, per step
    assert not m[3, 4] and not m[4 + K + 2, 4 + K + 3]  # speed cannot see z_1; q_1 cannot see q_2
    assert not m[4, S + 4]  # a block never sees the next step's block
    assert torch.equal(attention_mask(tiny(block_attention=False)), causal)
    m2 = attention_mask(tiny(context=1, block_members=("speed", "objects")))
    assert m2[3, 4 + K - 1] and not m2[3, 4 + K] and not m2[4, 4 + K]  # route left out of the block


def test_later_tokens_never_leak_backwards():
    torch.manual_seed(0)
    cfg = tiny(context=2)
    model = CarFormer(cfg).eval()
    b = batch(cfg)
    S, K = cfg.step_len, cfg.num_objects
    with torch.no_grad():
        ref = model.backbone(model.embed(b))
        # a future step's speed: every position of step 0, and step 1 up to g_x..l, unchanged
        b2 = {**b, "speed": b["speed"].clone()}
        b2["speed"][:, 1] = (b2["speed"][:, 1] + 1) % cfg.speed_bins
        out = model.backbone(model.embed(b2))
        assert torch.allclose(out[:, :S + 3], ref[:, :S + 3], atol=1e-6)
        assert not torch.allclose(out[:, S + 3:], ref[:, S + 3:], atol=1e-4)
        # the last slot of step 0: its block (z_1 .. r_2) changes, what came before does not
        b3 = {**b, "scene": b["scene"].clone()}
        b3["scene"][:, 0, K - 1] += 1.0
        out = model.backbone(model.embed(b3))
        assert torch.allclose(out[:, :4], ref[:, :4], atol=1e-6)
        assert not torch.allclose(out[:, 4], ref[:, 4], atol=1e-4)  # z_1 sees z_K: block attention
        # a waypoint token: nothing before it moves
        b4 = {**b, "waypoint_tokens": b["waypoint_tokens"].clone()}
        b4["waypoint_tokens"][:, 0, 3] = (b4["waypoint_tokens"][:, 0, 3] + 1) % 7
        out = model.backbone(model.embed(b4))
        p = cfg.q_start + 3
        assert torch.allclose(out[:, :p], ref[:, :p], atol=1e-6) and not torch.allclose(out[:, p], ref[:, p])
    causal = CarFormer(tiny(context=2, block_attention=False)).eval()
    with torch.no_grad():
        r = causal.backbone(causal.embed(b))
        o = causal.backbone(causal.embed(b3))
    assert torch.allclose(o[:, :4 + K - 1], r[:, :4 + K - 1], atol=1e-6)  # causal: z_1 no longer sees z_K


def test_mask_is_a_buffer_built_once():
    model = CarFormer(tiny())
    assert "attn_mask" not in model.state_dict()  # derived from the config, not saved
    ptr = model.attn_mask.data_ptr()
    b = batch(model.config)
    with torch.no_grad():
        model(b)
        model(b)
    assert model.attn_mask.data_ptr() == ptr


@pytest.mark.parametrize("rep", ["slots", "attributes", "bev"])
def test_tiny_model_overfits_a_small_batch(rep):
    torch.manual_seed(0)
    cfg = tiny(rep, context=1, n_embd=48, n_inner=96)
    model = CarFormer(cfg)
    b = batch(cfg, B=4)
    w = LossWeights(forecast=1.0)
    opt = torch.optim.Adam(model.parameters(), lr=6e-3)
    first = None
    for step in range(120):
        loss, parts = compute_loss(model(b), b, w, rep)
        first = first or parts
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert set(parts) == {"gru", "lm", "forecast"}
    assert parts["gru"] < 0.2 * first["gru"], (first, parts)
    assert parts["lm"] < 0.1 * first["lm"], (first, parts)
    assert parts["forecast"] < 0.5 * first["forecast"], (first, parts)
    with torch.no_grad():
        out = model(b, heads=("lm",))
    assert torch.equal(out["lm_x"].argmax(-1), b["waypoint_tokens"][..., 0::2])  # memorised tokens


def test_loss_terms_switch_off():
    cfg = tiny("attributes")
    model = CarFormer(cfg)
    b = batch(cfg)
    w = LossWeights(gru=1.0, lm=0.0, forecast=0.0)
    assert w.heads() == ("gru",)
    out = model(b, heads=w.heads())
    assert set(out) == {"waypoints"}
    _, parts = compute_loss(out, b, w, "attributes")
    assert set(parts) == {"gru"}


def gpt2_state_dict(n_layer=3, H=32, positions=128, vocab=50, prefix="transformer."):
    """Random tensors in HF GPT-2 naming and shapes (Conv1D weights are (in, out))."""
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    sd = {f"{prefix}wte.weight": r(vocab, H), f"{prefix}wpe.weight": r(positions, H),
          f"{prefix}ln_f.weight": r(H), f"{prefix}ln_f.bias": r(H), "lm_head.weight": r(vocab, H)}
    for i in range(n_layer):
        p = f"{prefix}h.{i}."
        sd.update({p + "ln_1.weight": r(H), p + "ln_1.bias": r(H), p + "ln_2.weight": r(H), p + "ln_2.bias": r(H),
                   p + "attn.c_attn.weight": r(H, 3 * H), p + "attn.c_attn.bias": r(3 * H),
                   p + "attn.c_proj.weight": r(H, H), p + "attn.c_proj.bias": r(H),
                   p + "mlp.c_fc.weight": r(H, 4 * H), p + "mlp.c_fc.bias": r(4 * H),
                   p + "mlp.c_proj.weight": r(4 * H, H), p + "mlp.c_proj.bias": r(H),
                   p + "attn.bias": torch.ones(1, 1, positions, positions).tril(), p + "attn.masked_bias": r(1)})
    return sd


@pytest.mark.parametrize("prefix", ["transformer.", ""])
def test_gpt2_state_dict_initialises_the_backbone(tmp_path, prefix):
    sd = gpt2_state_dict(prefix=prefix)
    path = tmp_path / "pytorch_model.bin"
    torch.save(sd, path)
    model = CarFormer(tiny(n_embd=32, n_inner=128, n_layer=2))
    wte_before = model.transformer.wte.weight.clone()
    report = load_gpt2(model, read_state_dict(path))
    assert report["layers_in_checkpoint"] == 3 and "wte.weight" in report["skipped"]
    t = model.transformer
    assert torch.equal(t.wte.weight, wte_before)  # another vocabulary: left alone
    assert torch.equal(t.wpe.weight, sd[prefix + "wpe.weight"][:model.config.seq_len])
    assert torch.equal(t.h[1].ln_2.bias, sd[prefix + "h.1.ln_2.bias"])
    # Conv1D computes x @ W + b: our Linear must give the same
    x = torch.randn(3, 32)
    for name, mod in (("attn.c_attn", t.h[0].attn.c_attn), ("mlp.c_fc", t.h[1].mlp.c_fc),
                      ("mlp.c_proj", t.h[0].mlp.c_proj)):
        w, bias = sd[f"{prefix}h.{0 if mod is not t.h[1].mlp.c_fc else 1}.{name}.weight"], \
            sd[f"{prefix}h.{0 if mod is not t.h[1].mlp.c_fc else 1}.{name}.bias"]
        xin = torch.randn(3, w.shape[0])
        assert torch.allclose(mod(xin), xin @ w + bias, atol=1e-5)
    with torch.no_grad():
        assert torch.isfinite(model.backbone(model.embed(batch(model.config)))).all()


def test_gpt2_of_another_width_is_refused(tmp_path):
    path = tmp_path / "gpt2.pt"
    torch.save(gpt2_state_dict(H=48), path)
    with pytest.raises(ValueError, match="hidden size 48"):
        load_gpt2(CarFormer(tiny(n_embd=32)), read_state_dict(path))
    torch.save({"foo": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match="not a GPT-2"):
        load_gpt2(CarFormer(tiny()), read_state_dict(path))


def test_continuous_speed_reads_the_exact_speed_only_when_switched_on():
    torch.manual_seed(0)
    b = batch(tiny())
    b["speed_value"] = torch.rand(4, 2) * 10
    faster = {**b, "speed_value": b["speed_value"] + 3.0}  # same bins, other exact speeds
    for on in (False, True):
        model = CarFormer(tiny(continuous_speed=on)).eval()
        with torch.no_grad():
            a, c = model(b)["waypoints"], model(faster)["waypoints"]
        assert torch.allclose(a, c) != on


def test_a_residual_forecast_starts_from_the_slots_it_sees():
    torch.manual_seed(0)
    cfg = tiny("slots", forecast_residual=True)
    model = CarFormer(cfg).eval()
    b = batch(cfg)
    with torch.no_grad():
        moved = model(b, heads=("forecast",))["forecast"]
        model.forecast_head[1].weight.zero_()
        model.forecast_head[1].bias.zero_()
        copied = model(b, heads=("forecast",))["forecast"]
    assert torch.equal(copied, b["scene"].float())  # a zero change is Input-Copy
    assert not torch.allclose(moved, copied)
    plain = CarFormer(tiny("slots")).eval()
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert torch.equal(plain(b, heads=("forecast",))["forecast"], torch.zeros_like(copied))
    with pytest.raises(ValueError, match="forecast_residual needs the slots"):
        tiny("attributes", forecast_residual=True)


def test_forecast_residual_is_a_slots_only_training_switch():
    from bevkit.carformer.config import AttributesOptions, SlotsOptions, TrainConfig

    slots = TrainConfig(representation="slots", slots=SlotsOptions(forecast_residual=True))
    attributes = TrainConfig(representation="attributes", slots=SlotsOptions(forecast_residual=True))  # one [train.config]
    assert slots.residual and not attributes.residual
    assert slots.params()["forecast_residual"] is True
    # recorded only where it applies: an attributes run has the same parameters with or without it
    assert attributes.params() == TrainConfig(representation="attributes").params()


def test_a_standardised_forecast_weighs_each_dimension_by_its_spread():
    from types import SimpleNamespace

    import numpy as np

    from bevkit.carformer.config import AttributesOptions, SlotsOptions, TrainConfig
    from bevkit.carformer.train import forecast_scale

    cfg = tiny("slots")
    b = batch(cfg)
    out = {"forecast": b["scene_future"] + torch.tensor([1.0] * 7 + [0.1])}  # off by 1 in 7 dims, by 0.1 in one
    scale = torch.tensor([1.0] * 7 + [0.1])
    _, raw = compute_loss(out, b, LossWeights(gru=0, lm=0, forecast=1), "slots")
    _, std = compute_loss(out, b, LossWeights(gru=0, lm=0, forecast=1), "slots", forecast_scale=scale)
    assert raw["forecast"] == pytest.approx((7 + 0.01) / 8, rel=1e-5)
    assert std["forecast"] == pytest.approx(1.0, rel=1e-5)  # the small dimension counts as much as the others
    # the scale is each dimension's spread over the training rows: of the change from t when residual
    rng = np.random.default_rng(0)
    scene = rng.normal(size=(1000, 3, 2)).cumsum(0) * np.array([1.0, 0.01])  # dimension 1 moves 100x less
    ds = SimpleNamespace(index=np.arange(999), scene=scene, cfg=SimpleNamespace(forecast=1))
    change = forecast_scale(ds, residual=True)
    assert change[0] == pytest.approx(1.0, rel=0.1) and change[1] == pytest.approx(0.01, rel=0.1)
    assert forecast_scale(ds, residual=False)[0] > 3 * change[0]  # the slot itself wanders far more
    assert TrainConfig(representation="slots", slots=SlotsOptions(forecast_standardise=True)).params()["forecast_standardise"] is True
    assert "forecast_standardise" not in TrainConfig(representation="slots").params()  # older runs stay current
    assert "forecast_standardise" not in TrainConfig(representation="attributes", slots=SlotsOptions(forecast_standardise=True)).params()


def test_pose_augmentation_is_an_attributes_only_training_switch():
    from bevkit.carformer.config import AttributesOptions, SlotsOptions, TrainConfig

    on = TrainConfig(representation="attributes", attributes=AttributesOptions(augment_shift=1.0, augment_turn=5.0), seed=4)
    assert (on.augmentation().shift, on.augmentation().turn, on.augmentation().seed) == (1.0, 5.0, 4)
    assert on.params()["augment_shift"] == 1.0
    slots = TrainConfig(representation="slots", attributes=AttributesOptions(augment_shift=1.0))
    assert slots.augmentation() is None and slots.params() == TrainConfig(representation="slots").params()
    assert "augment_shift" not in TrainConfig(representation="attributes").params()  # older runs stay current
    with pytest.raises(ValueError):
        TrainConfig(representation="attributes", attributes=AttributesOptions(augment_shift=-1.0))
    assert "object_radius" not in TrainConfig(representation="attributes").params()
    far = TrainConfig(representation="attributes", attributes=AttributesOptions(object_radius=50.0))
    assert far.params()["object_radius"] == 50.0 and far.sample_config().object_radius == 50.0
    assert "keep_standing" not in TrainConfig().params()
    assert TrainConfig(keep_standing=0.25).params()["keep_standing"] == 0.25
    with pytest.raises(ValueError):
        TrainConfig(keep_standing=0.0)
    assert "brake_repeat" not in TrainConfig().params()
    assert TrainConfig(brake_repeat=3).params()["brake_repeat"] == 3
    with pytest.raises(ValueError):
        TrainConfig(brake_repeat=0)


@pytest.mark.parametrize("history", ["all", "scene"])
def test_a_scene_history_hides_the_earlier_steps_speed_and_actions_but_not_their_scene(history):
    """history "scene": the last step's outputs do not move when an earlier step's speed,
    light, target, route or waypoint tokens change, and do when its scene changes."""
    torch.manual_seed(0)
    cfg = tiny(context=3, history=history)
    model = CarFormer(cfg).eval()
    b = batch(cfg)

    def last_step(bb):
        out = model(bb)
        return torch.cat([out["waypoints"][:, -1].flatten(1), out["lm_x"][:, -1].flatten(1),
                          out["forecast"][:, -1].flatten(1)], 1)

    base = last_step(b)
    for key in ("speed", "light", "target_point", "waypoint_tokens", "route"):
        other = {**b, key: b[key].clone()}
        if key == "route":
            other[key][:, :-1] += 1.0
        else:
            other[key][:, :-1] = (other[key][:, :-1] + 1) % (2 if key == "light" else 4)  # within every bin count
        moved = not torch.allclose(last_step(other), base, atol=1e-6)
        assert moved == (history == "all"), key
    other = {**b, "scene": b["scene"].clone()}
    other["scene"][:, 0] += 1.0
    assert not torch.allclose(last_step(other), base, atol=1e-6)


def test_an_unknown_history_or_one_without_earlier_steps_is_refused():
    with pytest.raises(ValueError, match="unknown history"):
        tiny(history="some")
    with pytest.raises(ValueError, match="needs context > 1"):
        tiny(history="scene", context=1)


def test_slot_features_place_reads_only_where_each_slot_is():
    """A "place" model's waypoints move with a slot's last 4 numbers (its centroid and spread)
    and not with its latent numbers; the config records the choice only when it is made."""
    torch.manual_seed(0)
    cfg = tiny(slot_features="place")
    model = CarFormer(cfg).eval()
    b = batch(cfg)
    ref = model(b, heads=("gru",))["waypoints"]
    latent, place = b["scene"].clone(), b["scene"].clone()
    latent[..., :-4] += torch.randn_like(latent[..., :-4])
    place[..., -4:] += 0.05
    assert torch.equal(model(dict(b, scene=latent), heads=("gru",))["waypoints"], ref)
    assert not torch.allclose(model(dict(b, scene=place), heads=("gru",))["waypoints"], ref)
    assert model.obj_mlp[0].in_features == 4
    assert "slot_features" not in tiny().to_dict()
    assert CarFormerConfig.from_dict(cfg.to_dict()).slot_features == "place"
    with pytest.raises(ValueError, match="unknown slot_features"):
        tiny(slot_features="latent")
    with pytest.raises(ValueError, match="slot_features is for slots"):
        tiny("attributes", slot_features="place")


def test_blank_empty_slots_reads_a_wide_slot_as_the_empty_object_whatever_it_holds():
    """With blank_empty_slots a slot whose spread is wide (no single vehicle) gives the same
    waypoints whatever its other numbers; a compact slot still moves them."""
    torch.manual_seed(0)
    cfg = tiny(blank_empty_slots=True)
    model = CarFormer(cfg).eval()
    b = batch(cfg)
    scene = b["scene"].clone()
    scene[..., -2:] = 0.03  # every slot compact
    scene[:, :, 0, -2:] = 0.3  # slot 0 wide
    b = dict(b, scene=scene)
    ref = model(b, heads=("gru",))["waypoints"]
    moved_empty, moved_object = scene.clone(), scene.clone()
    moved_empty[:, :, 0, :-2] += torch.randn_like(moved_empty[:, :, 0, :-2])
    moved_object[:, :, 1, :-2] += torch.randn_like(moved_object[:, :, 1, :-2])
    assert torch.equal(model(dict(b, scene=moved_empty), heads=("gru",))["waypoints"], ref)
    assert not torch.allclose(model(dict(b, scene=moved_object), heads=("gru",))["waypoints"], ref)
    plain = CarFormer(tiny()).eval()  # without it, the wide slot counts like any other
    plain_ref = plain(b, heads=("gru",))["waypoints"]
    assert not torch.allclose(plain(dict(b, scene=moved_empty), heads=("gru",))["waypoints"], plain_ref)
    assert "blank_empty_slots" not in tiny().to_dict()
    with pytest.raises(ValueError, match="blank_empty_slots and blank_duplicate_slots are for slots"):
        tiny("attributes", blank_empty_slots=True)


def test_blank_duplicate_slots_reads_a_slot_on_an_earlier_slots_vehicle_as_the_empty_object():
    """With blank_duplicate_slots an object slot within the gap of an earlier one gives the same
    waypoints whatever its other numbers; the earlier one, and one farther off, still move them."""
    torch.manual_seed(0)
    cfg = tiny(blank_duplicate_slots=0.02)
    model = CarFormer(cfg).eval()
    b = batch(cfg)
    scene = b["scene"].clone()
    scene[..., -2:] = 0.03  # every slot compact: one vehicle each
    scene[..., -4] = torch.arange(5.0) * 0.1  # spread along grid y
    scene[:, :, 3, -4:-2] = scene[:, :, 1, -4:-2] + 0.01  # slot 3 sits on slot 1's vehicle
    b = dict(b, scene=scene)
    ref = model(b, heads=("gru",))["waypoints"]
    moved = {k: scene.clone() for k in (1, 2, 3)}
    for k, s in moved.items():
        s[:, :, k, :-4] += torch.randn_like(s[:, :, k, :-4])
    assert torch.equal(model(dict(b, scene=moved[3]), heads=("gru",))["waypoints"], ref)
    for k in (1, 2):
        assert not torch.allclose(model(dict(b, scene=moved[k]), heads=("gru",))["waypoints"], ref)
    assert "blank_duplicate_slots" not in tiny().to_dict()
    assert CarFormerConfig.from_dict(cfg.to_dict()).blank_duplicate_slots == 0.02
    with pytest.raises(ValueError, match="blank_duplicate_slots are for slots"):
        tiny("attributes", blank_duplicate_slots=0.02)


def test_duplicate_slots_agrees_on_numpy_and_torch_and_keeps_the_lowest_rank():
    from bevkit.slots.grid import duplicate_slots
    s = np.zeros((1, 4, 6))
    s[0, :, -4:] = [[0.5, 0.5, 0.03, 0.03], [0.2, 0.5, 0.03, 0.03], [0.505, 0.5, 0.03, 0.03], [0.5, 0.5, 0.3, 0.3]]
    # slot 2 on slot 0's vehicle; slot 3 there too but wide: no vehicle, so no duplicate
    assert duplicate_slots(s, 0.02).tolist() == [[False, False, True, False]]
    assert duplicate_slots(torch.from_numpy(s).half(), 0.02).tolist() == [[False, False, True, False]]
    rank = np.array([[3.0, 0.0, 1.0, 2.0]])  # slot 2 before slot 0 now
    assert duplicate_slots(s, 0.02, rank=rank).tolist() == [[True, False, False, False]]


def test_slot_velocity_gives_each_slot_token_its_velocity():
    """A slot_velocity model reads scene_velocity beside the slots and refuses a batch without it."""
    torch.manual_seed(0)
    cfg = tiny(slot_velocity=True)
    model = CarFormer(cfg).eval()
    b = batch(cfg)
    b["scene_velocity"] = torch.zeros(*b["scene"].shape[:3], 3)
    ref = model(b, heads=("gru",))["waypoints"]
    fast = dict(b, scene_velocity=torch.randn(*b["scene"].shape[:3], 3))
    assert not torch.allclose(model(fast, heads=("gru",))["waypoints"], ref)
    assert model.obj_mlp[0].in_features == cfg.scene_dim + 3
    with pytest.raises(ValueError, match="needs scene_velocity"):
        model({k: v for k, v in b.items() if k != "scene_velocity"}, heads=("gru",))
    assert "slot_velocity" not in tiny().to_dict()
    with pytest.raises(ValueError, match="slot_velocity is for slots"):
        tiny("attributes", slot_velocity=True)


def test_a_place_only_forecast_keeps_each_slot_vector_and_moves_its_place():
    """forecast_place_only: whatever the head predicts, the forecast's vector is the slot's at t
    and its centroid and spread change as the head says; the loss sees the head's whole change."""
    from bevkit.carformer.loss import LossWeights, compute_loss

    torch.manual_seed(0)
    cfg = tiny(forecast_residual=True, forecast_place_only=True)
    model = CarFormer(cfg)
    b = batch(cfg)
    out = model(b, heads=("forecast",))
    f, whole, s = out["forecast"], out["forecast_trained"], b["scene"]
    assert torch.equal(f[..., :-4], s[..., :-4])
    assert torch.equal(f[..., -4:], whole[..., -4:]) and not torch.allclose(f[..., -4:], s[..., -4:])
    assert not torch.allclose(whole[..., :-4], s[..., :-4])  # the head's change of the vector ...
    b["scene_future"] = torch.randn_like(s)
    loss, _ = compute_loss(out, b, LossWeights(gru=0, lm=0, forecast=1.0), "slots")
    loss.backward()
    grad = model.forecast_head[1].weight.grad  # (D, H): a row per slot dimension
    assert grad.abs().sum(dim=1).gt(0).all()  # ... is trained too, for every dimension
    with pytest.raises(ValueError, match="needs forecast_residual"):
        tiny(forecast_place_only=True)
    assert "forecast_place_only" not in tiny().to_dict()  # checkpoints recorded before it stay equal


@pytest.mark.parametrize("key, on", [("scene_standardise", True), ("slot_motion", True), ("speed_dropout", 0.3),
                                     ("forecast_shift", 0.01)])
def test_a_checkpoint_of_a_removed_feature_loads_where_it_was_off_and_is_refused_in_one_line_where_on(key, on):
    from bevkit.carformer.model import REMOVED_KEYS
    from bevkit.data.carformer import SampleConfig

    d = tiny().to_dict()
    assert CarFormerConfig.from_dict({**d, key: REMOVED_KEYS[key]}) == tiny()  # as older checkpoints wrote it
    with pytest.raises(ValueError, match=f"uses {key}, which bevkit no longer has.*retrain it with `bevkit train`"):
        CarFormerConfig.from_dict({**d, key: on})
    assert SampleConfig.from_dict({"representation": "slots", "slot_motion": False}) == SampleConfig()
    with pytest.raises(ValueError, match="slot_motion, which bevkit no longer has"):
        SampleConfig.from_dict({"representation": "slots", "slot_motion": True})
