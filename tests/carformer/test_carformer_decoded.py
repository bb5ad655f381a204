"""The forecast's loss in mask space: the frozen SAVi decoder scores forecast slots against the
true next slots, on the pixels those draw as vehicles."""
import pytest
import torch

from bevkit.carformer.decoded import DecodedForecastLoss
from bevkit.slots.model import SAVi, SAViConfig

TINY = SAViConfig(resolution=32, num_slots=4, slot_size=16, slot_mlp=32, enc_channels=(8, 8), enc_strides=(1, 1),
                  enc_mlp=16, dec_broadcast=8, dec_channels=(8, 8), dec_kernel=3, dec_strides=(2, 2),
                  predictor_mlp=32)


def _slots(B=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, 4, 16, generator=g)


def test_the_true_slots_score_best_and_only_the_forecast_gets_gradients():
    torch.manual_seed(0)
    loss = DecodedForecastLoss(SAVi(TINY), foreground=-1.0, samples=None)  # every pixel counts
    target = _slots()
    best = loss(target.clone(), target)
    for seed in (1, 2, 3):  # cross-entropy against its own masks is their entropy: nothing scores lower
        assert loss(target + 0.5 * _slots(seed=seed), target) > best
    assert loss(target[:, [1, 0, 3, 2]], target) > best  # the right masks on the wrong slots
    pred = (target + 0.3 * _slots(seed=4)).requires_grad_(True)
    loss(pred, target).backward()
    assert pred.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in loss.decoder.parameters())
    loss.train()
    assert not loss.decoder.training  # frozen, whatever the training loop asks


def test_only_vehicle_pixels_and_the_first_samples_count():
    torch.manual_seed(0)
    savi = SAVi(TINY)
    target, pred = _slots(), _slots(seed=1).requires_grad_(True)
    assert DecodedForecastLoss(savi, foreground=1e9, samples=None)(pred, target) == 0  # no pixel bright enough
    DecodedForecastLoss(savi, foreground=-1.0, samples=2)(pred, target).backward()
    assert pred.grad[:2].abs().sum() > 0 and pred.grad[2:].abs().sum() == 0


def test_forecast_decoded_is_a_slots_only_training_switch_recorded_when_on():
    from bevkit.carformer.config import SlotsOptions, TrainConfig

    on = TrainConfig(representation="slots", slots=SlotsOptions(forecast_decoded=1.0))
    assert on.weights().forecast_decoded == 1.0 and on.params()["forecast_decoded"] == 1.0
    assert "forecast_decoded" not in TrainConfig(representation="slots").params()  # older runs stay current
    attributes = TrainConfig(representation="attributes", slots=SlotsOptions(forecast_decoded=1.0))
    assert attributes.weights().forecast_decoded == 0 and "forecast_decoded" not in attributes.params()
    with pytest.raises(ValueError, match="forecast_decoded"):
        SlotsOptions(forecast_decoded=-1.0)


def test_the_decoded_loss_scores_the_vehicle_pixels_or_every_pixel():
    """Vehicle pixels only: what a forecast draws where the true slots draw nothing is free;
    every pixel: it is not."""
    from bevkit.carformer.config import SlotsOptions, TrainConfig
    from bevkit.stages.train import ForecastTune

    torch.manual_seed(0)
    savi = SAVi(TINY)
    target, pred = _slots(), _slots(seed=1)
    every = DecodedForecastLoss(savi, foreground=None, samples=None)
    with torch.no_grad():
        logits, rgb = every._logits(target)
        p = logits.softmax(dim=-3)
        bright = (p.unsqueeze(-3) * rgb).sum(dim=-4).amax(dim=-3)
        threshold = float(bright.median())  # an untrained decoder draws dimly: half the pixels "vehicles"
        fg = (bright > threshold).float()
        assert 0 < fg.mean() < 1
        ce = -(p * every._logits(pred)[0].log_softmax(dim=-3)).sum(dim=-3)
    vehicles = DecodedForecastLoss(savi, foreground=threshold, samples=None)
    assert every(pred, target) == pytest.approx(float(ce.mean()), rel=1e-5)
    assert vehicles(pred, target) == pytest.approx(float((ce * fg).sum() / fg.sum()), rel=1e-5)
    base = TrainConfig(representation="slots", slots=SlotsOptions(forecast_residual=True))
    tuned = ForecastTune().config(base, "x")  # every pixel unless told otherwise
    assert tuned.slots.forecast_decoded_pixels == "all" and tuned.params()["forecast_decoded_pixels"] == "all"
    # vehicle pixels alone, as runs recorded before the key scored: recorded without it
    assert "forecast_decoded_pixels" not in ForecastTune(decoded_pixels="vehicles").config(base, "x").params()
    with pytest.raises(ValueError, match="forecast_decoded_pixels must be one of"):
        SlotsOptions(forecast_decoded_pixels="road")
