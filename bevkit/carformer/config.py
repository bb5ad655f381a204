"""`bevkit train`'s configuration: what a CarFormer run is trained with, its presets, and which
of its fields decide the result (the parameters a manifest compares)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path

from bevkit.carformer.loss import LossWeights
from bevkit.carformer.model import CarFormerConfig
from bevkit.data.augment import PoseShift
from bevkit.data.carformer import SampleConfig
from bevkit.stores.manifest import omit_at_default
from bevkit.stores.names import plain_name

SCHEDULES = ("cosine", "linear")
FORECAST_BASES = ("copy", "kinematic")  # what a residual slots forecast starts from
DECODED_PIXELS = ("vehicles", "all")  # the pixels the decoded forecast loss scores


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "quickstart"
    representation: str = "slots"
    context: int = 1
    history: str = "all"  # what a step sees of earlier ones: all their tokens or their scene (CarFormerConfig)
    forecast: int = 4  # f: forecast the scene at t + f
    forecast_weight: float = 40.0  # alpha; 0 switches forecasting off
    gru_weight: float = 1.0
    lm_weight: float = 1.0
    block_attention: bool = True
    block_members: tuple[str, ...] = ("objects", "route")
    n_layer: int = 2
    n_head: int = 2
    n_embd: int = 64
    n_inner: int = 256
    dropout: float = 0.0
    epochs: int = 3
    batch_size: int = 64  # per process and micro-step
    effective_batch: int = 64  # per optimizer step, over accumulation and processes
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_epochs: float = 0.5
    schedule: str = "cosine"
    grad_clip: float = 1.0
    seed: int = 0
    workers: int = 0  # DataLoader workers: batches are gathered vectorised, 0 is fine on CPU
    max_objects: int = 16  # attributes
    object_radius: float = 30.0  # [m] attributes: vehicles this near the ego are objects
    slots_name: str = "default"
    bev_name: str = "bev"
    vqvae: str | None = None  # bev: VQ-VAE checkpoint (default DATASET/vqvae/default/checkpoint.pt)
    init: str | None = None  # GPT-2 / distilgpt2 state dict to start the backbone from
    bf16: bool = False  # CPU autocast (CUDA always uses mixed precision)
    continuous_speed: bool = False  # exact speed beside its bin (see CarFormerConfig)
    # slots: forecast the change from t (see CarFormerConfig); like slots_name, other
    # representations ignore it, so one [train.config] can serve slots and attribute runs
    forecast_residual: bool = False
    # slots, with forecast_residual and slot_velocity: what the forecast's change starts from,
    # "copy" (each slot as at t) or "kinematic" (each slot moved at its velocity over the ground,
    # the ego straight on at its speed: CarFormerConfig.forecast_shift)
    forecast_base: str = "copy"
    # slots, with forecast_residual: the forecast moves and resizes each slot, its vector stays as
    # at t; the loss still sees the whole change (CarFormerConfig.forecast_place_only); needs
    # slots that carry their place
    forecast_place_only: bool = False
    # slots: the forecast's MSE in units of each dimension's spread over the training samples
    # (of its change from t, with forecast_residual). Raw, the wide slot vector holds nearly all
    # of the error and the 4 numbers of where the slot is almost none (bench/forecast_parts.py);
    # on col32's slots this did not make the forecast beat Input-Copy (reports/cpu-reference.md).
    forecast_standardise: bool = False
    # slots: weight of the forecast's loss in mask space (bevkit.carformer.decoded), next to
    # its MSE; 0: off. Other representations ignore it.
    forecast_decoded: float = 0.0
    # slots: which pixels that loss scores, "vehicles" (those the true slots draw as one) or
    # "all" (then drawing a slot wider than its vehicle costs; bevkit.carformer.decoded)
    forecast_decoded_pixels: str = "vehicles"
    # slots: standardise each slot dimension before the model sees it (CarFormerConfig)
    scene_standardise: bool = False
    # slots: each slot's token also gets how far its centroid moved since the frame before
    # (CarFormerConfig.slot_motion); needs a SAVi whose slots carry their place (slot_position)
    slot_motion: bool = False
    # slots: each step's slots nearest the ego first, as PlanT's objects (SampleConfig.slot_ego)
    nearest_first: bool = False
    # slots: what of each slot the model sees, "all" or only its "place" (CarFormerConfig)
    slot_features: str = "all"
    # slots: each slot's token also gets its velocity over the ground (CarFormerConfig.slot_velocity,
    # SampleConfig.slot_grid); needs slots that carry their place
    slot_velocity: bool = False
    # attributes: the object vectors read off this slots store's object slots instead of the
    # simulator's actors (SampleConfig.object_slots); needs slots that carry their place
    object_slots: str | None = None
    # slot velocities (slot_velocity, object_slots): one not known takes the nearest object slot
    # of the frame before's (SampleConfig.velocity_match); not recorded where none are read
    slot_velocity_match: bool = False
    # slots: slots of no single vehicle read as the empty object (CarFormerConfig.blank_empty_slots)
    blank_empty_slots: bool = False
    # slots: an object slot on a vehicle a nearer slot holds (within DUPLICATE_GAP) reads as the
    # empty object (CarFormerConfig.blank_duplicate_slots)
    blank_duplicate_slots: bool = False
    # share of the training steps that do not see the ego's speed (CarFormerConfig.speed_dropout)
    speed_dropout: float = 0.0
    # attributes: recovery augmentation (bevkit.data.augment), half the training samples with
    # the ego moved up to this far sideways [m] and turned up to this much [deg]; 0 and 0: off.
    # Other representations ignore it, as they do slots_name.
    augment_shift: float = 0.0
    augment_turn: float = 0.0
    # share of the training samples kept in which the ego stands and stays standing
    # (CarFormerDataset); validation keeps them all, so val L1 stays comparable
    keep_standing: float = 1.0
    # DAgger rounds (bevkit.dagger) whose learner-driven, expert-labelled episodes join the
    # training split
    dagger: tuple[str, ...] = ()
    # share kept of the rounds' samples in which the learner stands (CarFormerDataset)
    dagger_standing: float = 1.0
    # times each training sample in which the ego moves and its labels brake comes in an
    # epoch (CarFormerDataset); 1: the data as recorded
    brake_repeat: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "block_members", tuple(self.block_members))
        object.__setattr__(self, "dagger", tuple(self.dagger))
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}: use one of {', '.join(PRESETS)}")
        plain_name(self.slots_name, "slots_name")
        plain_name(self.bev_name, "bev_name")
        if self.object_slots is not None:
            plain_name(self.object_slots, "object_slots")
        for r in self.dagger:
            plain_name(r, "dagger round")
        SampleConfig(representation=self.representation, context=self.context, forecast=self.forecast,
                     object_radius=self.object_radius)
        if self.forecast_base not in FORECAST_BASES:
            raise ValueError(f"forecast_base must be one of {', '.join(FORECAST_BASES)}, got {self.forecast_base!r}")
        if self.kinematic_forecast and not (self.forecast_residual and self.slot_velocity):
            raise ValueError("forecast_base 'kinematic' moves each slot by its velocity: it needs forecast_residual "
                             "and slot_velocity")
        if self.place_only_forecast and not self.forecast_residual:
            raise ValueError("forecast_place_only keeps each slot's vector from t: it needs forecast_residual")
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
        if self.forecast_decoded < 0:
            raise ValueError(f"forecast_decoded must be >= 0, got {self.forecast_decoded}")
        if self.forecast_decoded_pixels not in DECODED_PIXELS:
            raise ValueError(f"forecast_decoded_pixels must be one of {', '.join(DECODED_PIXELS)}, "
                             f"got {self.forecast_decoded_pixels!r}")
        PoseShift(shift=self.augment_shift, turn=self.augment_turn)  # validates them
        if not 0.0 < self.keep_standing <= 1.0:
            raise ValueError(f"keep_standing must be within (0, 1], got {self.keep_standing}")
        if not 0.0 <= self.speed_dropout < 1.0:
            raise ValueError(f"speed_dropout must be within [0, 1), got {self.speed_dropout}")
        if not 0.0 <= self.dagger_standing <= 1.0:
            raise ValueError(f"dagger_standing must be within [0, 1], got {self.dagger_standing}")
        if self.brake_repeat < 1:
            raise ValueError(f"brake_repeat must be >= 1, got {self.brake_repeat}")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip <= 0 or self.warmup_epochs < 0:
            raise ValueError("need lr > 0, weight_decay >= 0, grad_clip > 0, warmup_epochs >= 0")
        CarFormerConfig(representation=self.representation, context=self.context, n_layer=self.n_layer,
                        n_head=self.n_head, n_embd=self.n_embd, n_inner=self.n_inner, dropout=self.dropout,
                        block_members=self.block_members, forecast_residual=self.residual, history=self.history,
                        scene_standardise=self.scene_standardise and self.representation == "slots",
                        slot_features=self.slot_features if self.representation == "slots" else "all",
                        blank_empty_slots=self.blank_empty_slots and self.representation == "slots",
                        speed_dropout=self.speed_dropout)

    @classmethod
    def from_preset(cls, preset: str, **overrides) -> "TrainConfig":
        """The preset's values, then every override that is not None."""
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
        known = {f.name for f in fields(cls)}
        bad = set(overrides) - known
        if bad:
            raise ValueError(f"unknown training options {sorted(bad)}")
        return cls(**{**PRESETS[preset], "preset": preset, **{k: v for k, v in overrides.items() if v is not None}})

    @property
    def kinematic_forecast(self) -> bool:
        """forecast_base 'kinematic' where it applies (slots)."""
        return self.forecast_base == "kinematic" and self.representation == "slots"

    @property
    def place_only_forecast(self) -> bool:
        """forecast_place_only where it applies (slots)."""
        return self.forecast_place_only and self.representation == "slots"

    @property
    def residual(self) -> bool:
        """forecast_residual where it applies (slots)."""
        return self.forecast_residual and self.representation == "slots"

    def augmentation(self) -> PoseShift | None:
        """The recovery augmentation where it applies (attributes) and is asked for."""
        if self.representation != "attributes" or not (self.augment_shift or self.augment_turn):
            return None
        return PoseShift(shift=self.augment_shift, turn=self.augment_turn, seed=self.seed)

    def weights(self) -> LossWeights:
        return LossWeights(gru=self.gru_weight, lm=self.lm_weight, forecast=self.forecast_weight,
                           forecast_decoded=self.forecast_decoded if self.representation == "slots" else 0.0)

    def sample_config(self) -> SampleConfig:
        return SampleConfig(representation=self.representation, context=self.context, forecast=self.forecast,
                            max_objects=self.max_objects, object_radius=self.object_radius,
                            slots_name=self.slots_name, bev_name=self.bev_name,
                            slot_motion=self.slot_motion and self.representation == "slots")

    @property
    def object_slots_here(self) -> str | None:
        """object_slots where it applies (attributes)."""
        return self.object_slots if self.representation == "attributes" else None

    @property
    def velocity_match_here(self) -> bool:
        """slot_velocity_match where slot velocities are read (slots with slot_velocity,
        attributes with object_slots)."""
        return self.slot_velocity_match and ((self.representation == "slots" and self.slot_velocity) or
                                             self.object_slots_here is not None)

    def params(self) -> dict:
        """What decides the result (the manifest compares these): the slots store only for slots,
        the BEV store and VQ-VAE only for bev, so retraining SAVi leaves attribute runs current."""
        d = asdict(self)
        d["block_members"] = list(self.block_members)
        d["dagger"] = list(self.dagger)
        if self.representation != "slots":
            d.pop("slots_name")
        if self.representation != "bev":
            d.pop("bev_name")
            d.pop("vqvae")
        omit_at_default(d, self, LATER_KEYS)
        for key, applies_to in LATER_KEYS.items():  # on another representation, without effect too
            if self.representation not in applies_to:
                d.pop(key, None)
        if not self.velocity_match_here:
            d.pop("slot_velocity_match", None)
        return d


# Options added after runs were recorded, and the representations they act on. A run on which
# one has no effect (its default, or another representation: one [train.config] serves slots
# and attribute runs) records its parameters without it, so runs recorded before stay current.
LATER_KEYS: dict[str, tuple[str, ...]] = {
    "forecast_residual": ("slots",), "forecast_standardise": ("slots",), "forecast_decoded": ("slots",),
    "forecast_base": ("slots",), "forecast_place_only": ("slots",), "forecast_decoded_pixels": ("slots",),
    "scene_standardise": ("slots",), "slot_motion": ("slots",), "nearest_first": ("slots",),
    "slot_features": ("slots",), "slot_velocity": ("slots",), "blank_empty_slots": ("slots",),
    "blank_duplicate_slots": ("slots",),
    "speed_dropout": ("slots", "attributes", "bev"),
    "augment_shift": ("attributes",), "augment_turn": ("attributes",), "object_slots": ("attributes",),
    "keep_standing": ("slots", "attributes", "bev"), "object_radius": ("attributes",),
    "dagger": ("slots", "attributes", "bev"), "history": ("slots", "attributes", "bev"),
    "dagger_standing": ("slots", "attributes", "bev"), "brake_repeat": ("slots", "attributes", "bev")}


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


def run_dir(root: Path, name: str) -> Path:
    return Path(root) / "carformer" / plain_name(name, "run name")


def stage_name(name: str) -> str:
    return f"train:{plain_name(name, 'run name')}"


def default_name(cfg: TrainConfig) -> str:
    return f"{cfg.representation}-{cfg.preset}"
