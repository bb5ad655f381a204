"""`bevkit train`'s configuration: what a CarFormer run is trained with, its presets, and which
of its fields decide the result (the parameters a manifest compares)."""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field, fields

from bevkit.carformer.loss import LossWeights
from bevkit.carformer.model import CarFormerConfig
from bevkit.data.augment import PoseShift
from bevkit.data.carformer import SampleConfig
from bevkit.stores.names import plain_name

SCHEDULES = ("cosine", "linear")
DECODED_PIXELS = ("vehicles", "all")  # the pixels the decoded forecast loss scores
SLOT_FEATURES = ("all", "place")  # what of each slot a slots run reads (CarFormerConfig.slot_features)


def option(default, help: str):
    """A config field with its one line of help (`bevkit train --list-keys` prints it)."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults: use a tuple")
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class SlotsOptions:
    """What a slots run reads of SAVi's slots and how it forecasts them. Other representations
    ignore this table, so one config serves slots and attribute runs."""
    store: str = option("default", "the slots store the run reads: DATASET/slots/NAME")
    nearest_first: bool = option(False, "each step's slots nearest the ego first, as PlanT orders its objects")
    features: str = option("all", "what of each slot the model reads: all its numbers, or only its place "
                                  "(attention centroid and spread)")
    velocity: bool = option(False, "each slot's token also gets its velocity over the ground and whether it "
                                   "is known")
    velocity_match: bool = option(False, "with velocity: a slot whose velocity is not known takes the nearest "
                                         "object slot's of the frame before")
    blank: bool = option(False, "slots holding no single vehicle, or a vehicle a nearer slot holds, read as "
                                "the learned empty object")
    forecast_residual: bool = option(False, "forecast each slot's change from t, not the slot itself")
    forecast_place_only: bool = option(False, "with forecast_residual: the forecast moves and resizes each slot "
                                              "and keeps its vector as at t")
    forecast_standardise: bool = option(False, "the forecast's MSE per dimension in units of its spread over "
                                               "the training samples")
    forecast_decoded: float = option(0.0, "weight of the forecast's cross-entropy in mask space, decoded by "
                                          "the frozen SAVi; 0: off")
    forecast_decoded_pixels: str = option("all", "the pixels that loss scores: all, or vehicles (those the "
                                                 "true slots draw)")

    def __post_init__(self) -> None:
        plain_name(self.store, "slots.store")
        if self.features not in SLOT_FEATURES:
            raise ValueError(f"slots.features must be one of {', '.join(SLOT_FEATURES)}, got {self.features!r}")
        if self.forecast_place_only and not self.forecast_residual:
            raise ValueError("slots.forecast_place_only keeps each slot's vector from t: it needs "
                             "slots.forecast_residual")
        if self.velocity_match and not self.velocity:
            raise ValueError("slots.velocity_match acts on slot velocities: it needs slots.velocity")
        if self.forecast_decoded < 0:
            raise ValueError(f"slots.forecast_decoded must be >= 0, got {self.forecast_decoded}")
        if self.forecast_decoded_pixels not in DECODED_PIXELS:
            raise ValueError(f"slots.forecast_decoded_pixels must be one of {', '.join(DECODED_PIXELS)}, "
                             f"got {self.forecast_decoded_pixels!r}")


@dataclass(frozen=True)
class AttributesOptions:
    """What an attribute run reads as objects (PlanT vectors). Other representations ignore it."""
    max_objects: int = option(16, "objects per step, nearest first")
    object_radius: float = option(30.0, "[m] vehicles this near the ego are objects")
    object_slots: str | None = option(None, "read the object vectors off this slots store's object slots "
                                            "instead of the simulator's actors")
    velocity_match: bool = option(False, "with object_slots: a slot whose velocity is not known takes the "
                                         "nearest object slot's of the frame before")
    augment_shift: float = option(0.0, "[m] half the samples with the ego moved up to this far sideways, "
                                       "labels leading back onto the path; 0: off")
    augment_turn: float = option(0.0, "[deg] ... and turned up to this much")

    def __post_init__(self) -> None:
        if self.object_slots is not None:
            plain_name(self.object_slots, "attributes.object_slots")
        if self.velocity_match and self.object_slots is None:
            raise ValueError("attributes.velocity_match acts on slot velocities: it needs attributes.object_slots")
        if self.max_objects < 1 or self.object_radius <= 0:
            raise ValueError("attributes.max_objects must be >= 1 and attributes.object_radius > 0")
        PoseShift(shift=self.augment_shift, turn=self.augment_turn)  # validates them


@dataclass(frozen=True)
class BevOptions:
    """What a bev run reads: a BEV store as VQ-VAE codes. Other representations ignore it."""
    store: str = option("bev", "the BEV store: DATASET/NAME")
    vqvae: str | None = option(None, "VQ-VAE checkpoint [default: DATASET/vqvae/default/best.pt]")

    def __post_init__(self) -> None:
        plain_name(self.store, "bev.store")


@dataclass(frozen=True)
class TrainConfig:
    preset: str = option("quickstart", "model and optimisation sizes: " + ", ".join(("quickstart", "cpu-reference",
                                                                                     "paper")))
    representation: str = option("slots", "scene input: slots, attributes or bev")
    context: int = option(1, "time steps per sample (1-4)")
    history: str = option("all", "with context > 1, what a step sees of earlier ones: all their tokens, or "
                                 "their scene")
    forecast: int = option(4, "forecast the scene at t + f [steps of 0.5 s]")
    forecast_weight: float = option(40.0, "alpha of the forecasting loss; 0 switches forecasting off")
    gru_weight: float = option(1.0, "weight of the GRU waypoint L1; 0: off")
    lm_weight: float = option(1.0, "weight of the quantised-waypoint cross-entropy; 0: off")
    block_attention: bool = option(True, "block attention over each step's members (off: plain causal)")
    block_members: tuple[str, ...] = option(("objects", "route"), "the block members among target_point, light, "
                                                                  "speed, objects, route")
    n_layer: int = option(2, "GPT-2 layers (the preset's)")
    n_head: int = option(2, "attention heads (the preset's)")
    n_embd: int = option(64, "hidden size (the preset's)")
    n_inner: int = option(256, "MLP size (the preset's)")
    dropout: float = option(0.0, "dropout (the preset's)")
    epochs: int = option(3, "epochs (the preset's)")
    batch_size: int = option(64, "samples per process and micro-step")
    effective_batch: int = option(64, "samples per optimizer step, over accumulation and processes")
    lr: float = option(1e-3, "peak learning rate")
    weight_decay: float = option(1e-4, "AdamW weight decay (not on biases and norms)")
    warmup_epochs: float = option(0.5, "linear learning-rate warm-up [epochs]")
    schedule: str = option("cosine", "decay after warm-up: cosine or linear")
    grad_clip: float = option(1.0, "gradient norm clip")
    seed: int = option(0, "seed of initialisation, shuffling and augmentation")
    loader_workers: int = option(0, "DataLoader worker processes (batches are gathered vectorised: 0 is fine "
                                    "on CPU)")
    init: str | None = option(None, "GPT-2 state dict or Hugging Face GPT-2 folder to start the backbone from, "
                                    "or a CarFormer checkpoint to fine-tune")
    bf16: bool = option(False, "bfloat16 autocast on CPU (CUDA always uses mixed precision)")
    continuous_speed: bool = option(False, "the exact speed [m/s] beside its k-means bin")
    keep_standing: float = option(1.0, "share kept of the training samples in which the ego stands and stays "
                                       "standing")
    dagger: tuple[str, ...] = option((), "DAgger rounds whose episodes join the training split")
    dagger_standing: float = option(1.0, "share kept of the rounds' samples in which the learner stands")
    brake_repeat: int = option(1, "times a moving sample whose labels brake comes in an epoch")
    slots: SlotsOptions = field(default_factory=SlotsOptions, metadata={"help": SlotsOptions.__doc__})
    attributes: AttributesOptions = field(default_factory=AttributesOptions,
                                          metadata={"help": AttributesOptions.__doc__})
    bev: BevOptions = field(default_factory=BevOptions, metadata={"help": BevOptions.__doc__})

    def __post_init__(self) -> None:
        object.__setattr__(self, "block_members", tuple(self.block_members))
        object.__setattr__(self, "dagger", tuple(self.dagger))
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}: use one of {', '.join(PRESETS)}")
        for r in self.dagger:
            plain_name(r, "dagger round")
        SampleConfig(representation=self.representation, context=self.context, forecast=self.forecast,
                     object_radius=self.attributes.object_radius)
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {self.schedule!r}: use one of {', '.join(SCHEDULES)}")
        for name in ("epochs", "batch_size", "effective_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.effective_batch % self.batch_size:
            raise ValueError(f"effective_batch {self.effective_batch} must be a multiple of batch_size {self.batch_size}")
        if min(self.forecast_weight, self.gru_weight, self.lm_weight) < 0 or \
                max(self.forecast_weight, self.gru_weight, self.lm_weight) == 0:
            raise ValueError("loss weights must be >= 0 and not all 0")
        if self.forecast_weight > 0 and self.forecast == 0:
            raise ValueError("forecasting needs a horizon: forecast >= 1 (or forecast_weight 0)")
        if not 0.0 < self.keep_standing <= 1.0:
            raise ValueError(f"keep_standing must be within (0, 1], got {self.keep_standing}")
        if not 0.0 <= self.dagger_standing <= 1.0:
            raise ValueError(f"dagger_standing must be within [0, 1], got {self.dagger_standing}")
        if self.dagger_standing < 1.0 and not self.dagger:
            raise ValueError("dagger_standing thins the samples of DAgger rounds: name one in dagger")
        if self.brake_repeat < 1 or self.loader_workers < 0:
            raise ValueError(f"need brake_repeat >= 1 and loader_workers >= 0")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip <= 0 or self.warmup_epochs < 0:
            raise ValueError("need lr > 0, weight_decay >= 0, grad_clip > 0, warmup_epochs >= 0")
        CarFormerConfig(representation=self.representation, context=self.context, n_layer=self.n_layer,
                        n_head=self.n_head, n_embd=self.n_embd, n_inner=self.n_inner, dropout=self.dropout,
                        block_members=self.block_members, forecast_residual=self.residual, history=self.history,
                        slot_features=self.slots.features if self.representation == "slots" else "all",
                        blank_empty_slots=self.blank_slots)

    @classmethod
    def from_values(cls, values: dict) -> "TrainConfig":
        """From a (nested) mapping of keys, as a pipeline's [train.config] or `bevkit train
        --config/--set` give it: the preset's sizes first, then the values over them."""
        values = dict(values)
        preset = values.pop("preset", "quickstart")
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
        return build_config(cls, {**PRESETS[preset], "preset": preset, **values})

    @property
    def residual(self) -> bool:
        """slots.forecast_residual where it applies (slots)."""
        return self.slots.forecast_residual and self.representation == "slots"

    @property
    def place_only_forecast(self) -> bool:
        """slots.forecast_place_only where it applies (slots)."""
        return self.slots.forecast_place_only and self.representation == "slots"

    @property
    def blank_slots(self) -> bool:
        """slots.blank where it applies (slots)."""
        return self.slots.blank and self.representation == "slots"

    def augmentation(self) -> PoseShift | None:
        """The recovery augmentation where it applies (attributes) and is asked for."""
        a = self.attributes
        if self.representation != "attributes" or not (a.augment_shift or a.augment_turn):
            return None
        return PoseShift(shift=a.augment_shift, turn=a.augment_turn, seed=self.seed)

    def weights(self) -> LossWeights:
        return LossWeights(gru=self.gru_weight, lm=self.lm_weight, forecast=self.forecast_weight,
                           forecast_decoded=self.slots.forecast_decoded if self.representation == "slots" else 0.0)

    def sample_config(self) -> SampleConfig:
        return SampleConfig(representation=self.representation, context=self.context, forecast=self.forecast,
                            max_objects=self.attributes.max_objects, object_radius=self.attributes.object_radius,
                            slots_name=self.slots.store, bev_name=self.bev.store)

    @property
    def object_slots_here(self) -> str | None:
        """attributes.object_slots where it applies (attributes)."""
        return self.attributes.object_slots if self.representation == "attributes" else None

    @property
    def velocity_match_here(self) -> bool:
        """Velocity matching where slot velocities are read (slots with slots.velocity,
        attributes with attributes.object_slots)."""
        if self.representation == "slots":
            return self.slots.velocity_match
        return self.representation == "attributes" and self.attributes.velocity_match

    def params(self) -> dict:
        """What decides the result (the manifest compares these), in the flat record the
        manifest has always held: the slots store only for slots, the BEV store and VQ-VAE only
        for bev, so retraining SAVi leaves attribute runs current; an option without effect on
        this run is left out, so runs recorded before it existed stay current."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("slots", "attributes", "bev")}
        d["block_members"] = list(self.block_members)
        d["dagger"] = list(self.dagger)
        d["workers"] = d.pop("loader_workers")
        s, a = self.slots, self.attributes
        d.update(max_objects=a.max_objects, object_radius=a.object_radius, object_slots=a.object_slots,
                 augment_shift=a.augment_shift, augment_turn=a.augment_turn,
                 slot_velocity_match=self.velocity_match_here)
        if self.representation == "slots":
            d.update(slots_name=s.store, nearest_first=s.nearest_first, slot_features=s.features,
                     slot_velocity=s.velocity, blank_empty_slots=s.blank, blank_duplicate_slots=s.blank,
                     forecast_residual=s.forecast_residual, forecast_place_only=s.forecast_place_only,
                     forecast_standardise=s.forecast_standardise, forecast_decoded=s.forecast_decoded)
            if s.forecast_decoded:  # which pixels it scores matters only where it is on
                d["forecast_decoded_pixels"] = s.forecast_decoded_pixels
        if self.representation == "bev":
            d.update(bev_name=self.bev.store, vqvae=self.bev.vqvae)
        for key, default in RECORD_DEFAULTS.items():  # at the default: as recorded before the key existed
            if key in d and d[key] == default:
                del d[key]
        for key, applies_to in LATER_KEYS.items():  # on another representation, without effect too
            if self.representation not in applies_to:
                d.pop(key, None)
        return d


def build_config(cls: type, values: dict):
    """cls(**values) with nested mappings built into the nested config dataclasses."""
    hints = typing.get_type_hints(cls)
    kw = {}
    for k, v in values.items():
        t = hints.get(k)
        kw[k] = build_config(t, v) if isinstance(v, dict) and dataclasses.is_dataclass(t) else v
    return cls(**kw)


# Keys added after runs were recorded, with the value a run recorded before they existed had
# (the record leaves a key out at that value), and the representations each acts on.
RECORD_DEFAULTS: dict[str, object] = {
    "forecast_residual": False, "forecast_standardise": False, "forecast_decoded": 0.0,
    "forecast_place_only": False, "forecast_decoded_pixels": "vehicles", "nearest_first": False,
    "slot_features": "all", "slot_velocity": False, "blank_empty_slots": False, "blank_duplicate_slots": False,
    "augment_shift": 0.0, "augment_turn": 0.0, "object_slots": None, "slot_velocity_match": False,
    "keep_standing": 1.0, "object_radius": 30.0, "dagger": [], "history": "all", "dagger_standing": 1.0,
    "brake_repeat": 1}
LATER_KEYS: dict[str, tuple[str, ...]] = {
    **{k: ("slots",) for k in ("forecast_residual", "forecast_standardise", "forecast_decoded", "forecast_place_only",
                               "forecast_decoded_pixels", "nearest_first", "slot_features", "slot_velocity",
                               "blank_empty_slots", "blank_duplicate_slots")},
    **{k: ("attributes",) for k in ("augment_shift", "augment_turn", "object_slots", "object_radius")},
    **{k: ("slots", "attributes", "bev") for k in ("keep_standing", "dagger", "history", "dagger_standing",
                                                    "brake_repeat", "slot_velocity_match")}}


# sizes only: the switches (representation, context, ablations) stay the caller's
PRESETS: dict[str, dict] = {
    # plumbing check: a couple of minutes on 2 CPU cores
    "quickstart": dict(n_layer=2, n_head=2, n_embd=64, n_inner=256, dropout=0.0, epochs=3, batch_size=64,
                       effective_batch=64, lr=1e-3, warmup_epochs=0.5),
    # learns on data/cpu-ref (~10k frames) in ~20-30 min on 2 CPU cores
    "cpu-reference": dict(n_layer=4, n_head=4, n_embd=128, n_inner=512, dropout=0.1, epochs=20, batch_size=64,
                          effective_batch=64, lr=5e-4, warmup_epochs=1.0),
    # the paper (supplement): distilgpt2 size, AdamW 5e-5, wd 1e-4, 5 warm-up of 100 epochs, batch 512
    "paper": dict(n_layer=6, n_head=12, n_embd=768, n_inner=3072, dropout=0.1, epochs=100, batch_size=128,
                  effective_batch=512, lr=5e-5, weight_decay=1e-4, warmup_epochs=5.0, grad_clip=1.0),
}


def default_name(cfg: TrainConfig) -> str:
    return f"{cfg.representation}-{cfg.preset}"
