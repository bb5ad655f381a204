"""SAVi's configuration and its named presets (the model is in bevkit.slots.model).

Each field's comment says why it exists and what the runs that added it measured; the presets
are the recipes the reports name (reports/slots.md, reports/cpu-reference.md).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from bevkit.stores.manifest import omit_at_default


POSITION_DIM = 4  # centroid (y, x) and spread (sy, sx) of a slot's attention, in [0, 1] grid units
LATER_KEYS = ("attend_foreground", "slot_share", "empty_inputs", "attention_temperature",
              "encoder_position", "colour_features", "colour_scale", "value_position")  # SAViConfig fields added after runs were recorded


@dataclass(frozen=True)
class SAViConfig:
    resolution: int = 192  # [px] input height = width
    num_slots: int = 30  # K
    slot_size: int = 128  # D
    slot_mlp: int = 256  # hidden width of the residual MLP after the GRU
    iterations: int = 2  # slot-attention rounds per frame
    enc_channels: tuple[int, ...] = (64, 64, 64, 64)
    enc_kernel: int = 5
    enc_strides: tuple[int, ...] = (2, 1, 1, 1)
    enc_mlp: int = 128  # width of the encoder's output MLP = the slot-attention input width E
    dec_broadcast: int = 24  # [px] each slot is broadcast to a dec_broadcast x dec_broadcast grid
    dec_channels: tuple[int, ...] = (64, 32, 16, 8)
    dec_kernel: int = 5
    dec_strides: tuple[int, ...] = (2, 2, 2, 1)
    predictor_layers: int = 2
    predictor_heads: int = 4
    predictor_mlp: int = 512
    # BO-QSA (Jia et al., ICLR 2023): the rounds before the last run without gradient and the
    # last one takes the initial slots straight through, so learned (deterministic) initial
    # slots learn to be object queries instead of collapsing into a spatial partition
    bilevel: bool = False
    # "learned": a (K, D) parameter. "gaussian": K draws from a learned N(mu, sigma^2) (SlotFormer's
    # SAVi): exchangeable slots cannot specialise to image regions, so they bind to objects. In
    # training each clip draws afresh; in eval one fixed draw (seeded) keeps extraction and the
    # live agent deterministic and identical to each other.
    slot_init: str = "learned"
    # Invariant Slot Attention's position (Biza et al., ICML 2023), decoder side: each slot
    # carries the centroid (y, x) and spread (sy, sx) of the inputs it attends to, and the
    # decoder sees its grid relative to them. Drawing an object where its slot attends then
    # needs no learning, and the all-black plateau of a decoder that must first learn to
    # place tiny objects is gone (reports/slots.md). The slot vector grows by those 4 numbers.
    slot_position: bool = False
    # Slot attention reads only the feature cells whose input patch is not black. On these
    # images (vehicles on black, ~4% of the pixels) the black cells differ only by their
    # position, so slots that may take them split the frame into regions instead of binding to
    # vehicles; without them each slot's centroid is a vehicle's. The background is still
    # reconstructed: every slot draws black away from its own object.
    attend_foreground: bool = False
    # The share of the (read) inputs each slot won in the last round rides along with its
    # position, and offsets its alpha logits by its log: of two slots on one vehicle the one
    # holding more of it draws it everywhere, and a slot that won nothing draws nothing.
    # Without it such duplicates (more slots than vehicles) tie, and the argmax splits the vehicle.
    slot_share: bool = False
    # Learned inputs without a position, appended to every frame's slot-attention inputs: with
    # attend_foreground a frame holds fewer vehicles than slots, and the slots left over need
    # something other than a vehicle to take, or they split one with its own slot.
    empty_inputs: int = 0
    # Divides slot attention's logits (q . k / sqrt(D)): below 1, each input goes more wholly to
    # the slot it matches best, from the first round on.
    attention_temperature: float = 1.0
    # The encoder's soft position embedding. Off, slot attention compares the inputs by what
    # they show only (here: a vehicle's colour, unique in its frame), so the cells of one vehicle
    # look alike wherever they are and a slot is not pulled towards a region; where each slot
    # is then comes from its attention's centroid (slot_position), as in Invariant Slot
    # Attention, whose encoder has no absolute positions either.
    encoder_position: bool = True
    # Random Fourier features of each pixel's colour (Tancik et al., NeurIPS 2020) beside its RGB:
    # sin and cos of 2 pi f . rgb for colour_features fixed frequencies f ~ N(0, colour_scale^2 I).
    # At a scale of a few cycles per unit of RGB any two palette colours give unrelated
    # features, where on RGB teal lies between green and blue. (That is not why cpu-colour's
    # slots merge teal with one of them: with these features training merges other colours,
    # as measured offline.) 0: RGB only.
    colour_features: int = 0
    colour_scale: float = 4.0  # [cycles per unit of RGB in [0, 1]]
    # A learned linear map of each cell's place (the grid's 4 numbers) added to slot attention's
    # values only, not to its keys: which inputs a slot wins is still decided by what they show
    # (binding by colour stays as it is), while the mean of what it won now holds the mean place
    # of its cells, so the slot's latent carries where its vehicle is (though less of it the
    # longer it trains: the decoder draws from the centroid). Without it a position-free encoder
    # leaves place to the centroid alone (the probe reads R^2 ~0 off the latent).
    value_position: bool = False

    def __post_init__(self) -> None:
        # from_dict / JSON give lists; tuples keep the config hashable and comparable
        for name in ("enc_channels", "enc_strides", "dec_channels", "dec_strides"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        for name in ("resolution", "num_slots", "slot_size", "slot_mlp", "iterations", "enc_kernel", "enc_mlp",
                     "dec_broadcast", "dec_kernel", "predictor_layers", "predictor_heads", "predictor_mlp"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("enc_channels", "dec_channels"):
            if not getattr(self, name) or min(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a non-empty tuple of positive widths")
        if len(self.enc_strides) != len(self.enc_channels):
            raise ValueError(f"enc_strides {self.enc_strides} needs one stride per conv of enc_channels "
                             f"{self.enc_channels}")
        if len(self.dec_strides) != len(self.dec_channels):
            raise ValueError(f"dec_strides {self.dec_strides} needs one stride per layer of dec_channels "
                             f"{self.dec_channels}")
        if min(self.enc_strides + self.dec_strides) < 1:
            raise ValueError("strides must be >= 1")
        if self.enc_kernel % 2 == 0 or self.dec_kernel % 2 == 0:
            raise ValueError("kernels must be odd ('same' padding keeps sizes exact)")
        if self.resolution % math.prod(self.enc_strides):
            raise ValueError(f"resolution {self.resolution} is not divisible by the encoder's total stride "
                             f"{math.prod(self.enc_strides)}")
        if self.dec_broadcast * math.prod(self.dec_strides) != self.resolution:
            raise ValueError(f"decoder output {self.dec_broadcast} x {math.prod(self.dec_strides)} = "
                             f"{self.dec_broadcast * math.prod(self.dec_strides)} px != resolution {self.resolution}")
        if self.slot_init not in ("learned", "gaussian"):
            raise ValueError(f"slot_init must be 'learned' or 'gaussian', got {self.slot_init!r}")
        if self.attention_temperature <= 0:
            raise ValueError(f"attention_temperature must be > 0, got {self.attention_temperature}")
        if self.empty_inputs < 0:
            raise ValueError(f"empty_inputs must be >= 0, got {self.empty_inputs}")
        if self.colour_features < 0:
            raise ValueError(f"colour_features must be >= 0, got {self.colour_features}")
        if self.colour_scale <= 0:
            raise ValueError(f"colour_scale must be > 0, got {self.colour_scale}")
        if not self.encoder_position and not self.slot_position:
            raise ValueError("without encoder_position only slot_position tells the decoder where a slot is: set it")
        if self.slot_share and not self.slot_position:
            raise ValueError("slot_share rides along with the slot's position: it needs slot_position")
        if self.slot_size % self.predictor_heads:
            raise ValueError(f"slot_size {self.slot_size} is not divisible by predictor_heads {self.predictor_heads}")

    @property
    def slot_dim(self) -> int:
        """Width of the slot vectors the model outputs (and the store keeps): the slot, then
        its centroid and spread when slot_position."""
        return self.slot_size + (POSITION_DIM if self.slot_position else 0) + int(self.slot_share)

    @property
    def feature_size(self) -> int:
        """Side of the encoder's feature map: N = feature_size ** 2 slot-attention inputs."""
        return self.resolution // math.prod(self.enc_strides)

    def to_dict(self) -> dict:
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        return omit_at_default(d, self, LATER_KEYS)

    @classmethod
    def from_dict(cls, d: dict) -> "SAViConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SAVi config keys {sorted(unknown)}")
        return cls(**d)


PRESETS: dict[str, SAViConfig] = {
    # SAVi-{7,14,30}-light of the paper: light decoder (filters shrink as resolution grows)
    "light": SAViConfig(),
    # SAVi-7-base: the original SAVi encoder/decoder widths, full-resolution features
    "base": SAViConfig(num_slots=7, enc_strides=(1, 1, 1, 1), enc_mlp=256, dec_channels=(64, 64, 64, 64)),
    # CPU-sized: the 192 px images downsampled 6x (nearest) by the data loader; at 32 px a car
    # is ~4 x 2 px, one or two cells of the 16 x 16 feature map. A CPU step goes on decoding
    # B*T*K slot images at full size; 32 px makes it ~5x cheaper than 64 px (bench/savi_step.py).
    # Each slot carries its attention's centroid and spread (slot_position), without which no 64 px
    # recipe left the all-black reconstruction within 2,000 steps, and its initial slots are
    # Gaussian draws (reports/slots.md).
    "cpu": SAViConfig(resolution=32, num_slots=14, slot_size=64, slot_mlp=128, enc_channels=(32, 32, 32, 32),
                      enc_kernel=5, enc_strides=(2, 1, 1, 1), enc_mlp=64, dec_broadcast=8,
                      dec_channels=(16, 16, 8), dec_kernel=3, dec_strides=(2, 2, 1), predictor_mlp=256,
                      slot_init="gaussian", slot_position=True),
}
# The cpu preset whose slot attention reads only the cells of non-black patches: with the black
# cells out, slots bind to vehicles instead of splitting the frame into regions (reports/slots.md).
PRESETS["cpu-fg"] = replace(PRESETS["cpu"], attend_foreground=True)
# Slots that bind by colour: on these images each vehicle of a frame has its own palette colour,
# so slot attention compares the cells by colour alone (1 x 1 convs at full resolution, no
# position embedding; a slot's place is its attention's centroid), learned initial slots can
# each come to stand for one colour, and learned position-free inputs give the slots whose
# colour is not in the frame something to take other than a copy of a vehicle
# (reports/slots.md).
# Give it more slots than the 14 colours (the cpu-reference pipeline: 18): with 14, training
# leaves a slot on no colour and two colours on one slot (reports/cpu-reference.md).
PRESETS["cpu-colour"] = replace(PRESETS["cpu-fg"], slot_init="learned", encoder_position=False, enc_kernel=1,
                                enc_strides=(1, 1, 1, 1), empty_inputs=4)
# cpu-colour whose encoder also reads Fourier features of the colour. An experiment: cpu-colour's
# slots hold 13 of the 14 colours apart, and on this input no two colours look alike, yet its
# slots merge more colours, with keys trained to cosine 1.000 (reports/cpu-reference.md)
PRESETS["cpu-colour-fourier"] = replace(PRESETS["cpu-colour"], colour_features=16)
# cpu-colour whose slot attention adds each cell's place to its values (value_position): slots
# still bind by colour, and their latents hold where their vehicle is (reports/slots.md). The
# ablations pipeline's latent-reading row trains it at 64 px (`resolution = 64`).
PRESETS["cpu-colour-place"] = replace(PRESETS["cpu-colour"], value_position=True)


def preset(name: str, num_slots: int | None = None, resolution: int | None = None) -> SAViConfig:
    """A preset by name, optionally with another slot count or input size. A new resolution
    rescales the decoder's broadcast grid (the strides stay), so it must be a multiple of the
    decoder's total stride."""
    if name not in PRESETS:
        raise ValueError(f"unknown SAVi preset {name!r}: use one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]
    changes: dict = {}
    if num_slots is not None:
        changes["num_slots"] = num_slots
    if resolution is not None and resolution != cfg.resolution:
        up = math.prod(cfg.dec_strides)
        if resolution % up:
            raise ValueError(f"resolution {resolution} is not a multiple of the {name} decoder's stride {up}")
        changes.update(resolution=resolution, dec_broadcast=resolution // up)
    return replace(cfg, **changes)
