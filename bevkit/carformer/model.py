"""The CarFormer network: a compact GPT-2 decoder with block attention and three heads.

Sequence per time step (S tokens), T steps oldest first, L = T * S positions:

    g_x g_y l v | z_1 .. z_K | r_1 r_2 | q_1 .. q_2W
    discrete      scene        route     waypoint tokens x1 y1 x2 y2 ...

Discrete tokens (target point bins, light flag, speed bin, waypoint bins, VQ-VAE codes) are
looked up in one table (`transformer.wte`) at per-type offsets; continuous vectors (slots,
attribute vectors, route vectors) go through small MLPs. A token-type embedding and learned
positions are added. Parameter names of the backbone follow HF GPT-2 so a GPT-2 / distilgpt2
state dict can initialise it (`bevkit.carformer.gpt2.load_gpt2`).

Heads:
  GRU (PlanT's): hidden state of r_2 (the last token of the block, which sees the whole
    step) -> Linear to 64, concat light flag -> GRUCell(65) fed (current waypoint, target
    point) per step -> W cumulative deltas [m].
  LM: outputs at r_2, q_1 .. q_2W-1 predict q_1 .. q_2W (teacher forcing).
  forecast: outputs at the scene tokens predict the scene at t + f (MSE on slots/attribute
    vectors, cross-entropy on VQ-VAE codes); with forecast_residual, the slots' change from t.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevkit.slots.grid import duplicate_slots, holds_vehicle
from bevkit.stores.manifest import omit_at_default

# config keys added after checkpoints were recorded
LATER_KEYS = ("slot_features", "slot_velocity", "blank_empty_slots", "blank_duplicate_slots", "forecast_place_only")
# config keys of features removed because they drove no better (reports/cpu-reference.md, "what
# we learned"), with the value that means "off": a checkpoint that has one on cannot be loaded
REMOVED_KEYS = {"scene_standardise": False, "slot_motion": False, "speed_dropout": 0.0, "forecast_shift": 0.0}
BLOCK_MEMBERS = ("target_point", "light", "speed", "objects", "route")
HISTORIES = ("all", "scene")
SLOT_FEATURES = ("all", "place")
PLACE_GAIN = 10.0  # slot_features "place": 1 m of the cpu-colour SAVi's grid (0.026) reads 0.26
# token types (the token-type embedding's rows)
TT_TPX, TT_TPY, TT_LIGHT, TT_SPEED, TT_OBJ, TT_ROUTE, TT_WPX, TT_WPY = range(8)
ROUTE_DIM = 6
STEP_SECONDS = 0.5  # waypoints are 0.5 s apart
INPUT_SCALE = 0.1  # GRU inputs in units of 10 m: keeps its gates out of saturation


@dataclass(frozen=True)
class CarFormerConfig:
    representation: str = "slots"  # slots | attributes | bev
    context: int = 1  # T time steps
    num_objects: int = 14  # K slots / M attribute vectors / codes of the grid (144 for bev)
    scene_dim: int = 64  # slot size D / 6 attributes / VQ-VAE codebook size C (bev)
    target_bins: tuple[int, int] = (16, 16)
    light_bins: int = 2
    speed_bins: int = 14
    waypoint_bins: tuple[int, int] = (24, 24)
    waypoints: int = 4  # W
    n_layer: int = 4
    n_head: int = 4
    n_embd: int = 128  # H
    n_inner: int = 512  # MLP width
    dropout: float = 0.1
    block_attention: bool = True
    block_members: tuple[str, ...] = ("objects", "route")
    gru_hidden: int = 64
    # the paper feeds the speed as a k-means bin only; the bins are ~0.5-1 m/s wide, which at
    # 2 s is metres of waypoint error. True adds an MLP of the exact speed to the speed token.
    continuous_speed: bool = False
    # slots only: the forecast is the slot now plus a predicted change, so an untrained head
    # starts from Input-Copy instead of having to reproduce the whole slot vector. It helps as
    # far as slot k at t + f is slot k at t moved: within a SAVi clip the predictor keeps it so,
    # across the store's independent 2-frame windows only partly.
    forecast_residual: bool = False
    # slots only, with forecast_residual: the forecast changes each slot's place alone (its last
    # 4 numbers: centroid and spread) and keeps its vector from t. A vehicle looks the same half
    # a second on; the learned change of the 64-number vector put the vehicles' slots further
    # from frame t + 1's than the slots at t are (3.6 against 2.6 on col32-k18's val split) and
    # cost the t+1 FG-ARI that the learned place won (mostly by drawing slots wider, which costs
    # mIoU). The loss still sees the whole change ("forecast_trained"): trained on the place
    # alone, the head learned a worse place (t+1 FG-ARI +0.004 against +0.036 over Input-Copy on
    # val; bench/forecast_parts.py, reports/cpu-reference.md).
    forecast_place_only: bool = False
    # what a step sees of the steps before it (context > 1): "all" their tokens (the paper's
    # multi-step context), or "scene": only their scene tokens, which then see nothing but
    # scene tokens themselves. With "all", a driving model learns to copy its past speed and
    # actions (the copycat problem): on data/cpu-ref context 2 halved the val waypoint error
    # and collided 19.5 times per km (reports/cpu-reference.md).
    history: str = "all"
    # slots only: what of each slot its token sees. "all": the slot vector; "place": only its
    # last 4 numbers (attention centroid and spread) times PLACE_GAIN, not the 64 latent ones.
    # A probe tells the vehicle ahead's speed better from the place than from the whole slot
    # (so measured), and the model brakes for it less than an attribute model does.
    slot_features: str = "all"
    # slots only: each slot's token also gets the batch's scene_velocity (B, T, K, 3), its
    # velocity over the ground and whether it is known (bevkit.data.slot_features.slot_velocity):
    # what an attribute vector's speed says, on which the attribute model leans most.
    slot_velocity: bool = False
    # slots only: a slot holding no single vehicle (mean spread >= COMPACT_SPREAD) reads as the
    # learned empty object, as an absent attribute object does. Such slots are 39% of col32's on
    # data/cpu-ref, and their centroids gather about 11 m ahead in the ego's lane
    # (so measured): unblanked, each looks like a wide vehicle just ahead.
    blank_empty_slots: bool = False
    # slots only, > 0: an object slot within this many grid units of a nearer one (an earlier
    # one in the batch's order) reads as the learned empty object (bevkit.slots.grid.
    # duplicate_slots). Slots of colours absent from the frame settle on vehicles other slots
    # hold: col32 gives the vehicle ahead 1.9 object slots, 43% of the
    # vehicles in view two (bench/slot_objects.py).
    blank_duplicate_slots: float = 0.0

    def __post_init__(self) -> None:
        for name in ("target_bins", "waypoint_bins", "block_members"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.representation not in ("slots", "attributes", "bev"):
            raise ValueError(f"unknown representation {self.representation!r}")
        for name in ("context", "num_objects", "scene_dim", "speed_bins", "light_bins", "waypoints", "n_layer",
                     "n_head", "n_embd", "n_inner", "gru_hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd {self.n_embd} is not divisible by n_head {self.n_head}")
        bad = [m for m in self.block_members if m not in BLOCK_MEMBERS]
        if bad:
            raise ValueError(f"unknown block members {bad}: use some of {', '.join(BLOCK_MEMBERS)}")
        if not 0 <= self.dropout < 1:
            raise ValueError("dropout must be in [0, 1)")
        if self.history not in HISTORIES:
            raise ValueError(f"unknown history {self.history!r}: use one of {', '.join(HISTORIES)}")
        if self.history != "all" and self.context == 1:
            raise ValueError(f"history {self.history!r} needs context > 1 (one step has no earlier steps)")
        if self.slot_velocity and self.representation != "slots":
            raise ValueError("slot_velocity is for slots (attribute vectors hold each vehicle's speed)")
        if self.slot_features not in SLOT_FEATURES:
            raise ValueError(f"unknown slot_features {self.slot_features!r}: use one of {', '.join(SLOT_FEATURES)}")
        if self.slot_features != "all" and self.representation != "slots":
            raise ValueError("slot_features is for slots")
        if (self.blank_empty_slots or self.blank_duplicate_slots) and self.representation != "slots":
            raise ValueError("blank_empty_slots and blank_duplicate_slots are for slots (attribute vectors mark "
                             "absent objects themselves)")
        if self.blank_duplicate_slots < 0:
            raise ValueError(f"blank_duplicate_slots is a gap >= 0, got {self.blank_duplicate_slots}")
        if self.forecast_residual and self.representation != "slots":
            raise ValueError("forecast_residual needs the slots representation (attribute vectors and codes "
                             "do not keep their objects in order)")
        if self.forecast_place_only and not self.forecast_residual:
            raise ValueError("forecast_place_only keeps each slot's vector from t: it needs forecast_residual")

    @property
    def obj_dim(self) -> int:
        """Numbers per scene token that the object MLP reads."""
        return (4 if self.slot_features == "place" else self.scene_dim) + 3 * self.slot_velocity

    @property
    def step_len(self) -> int:  # S
        return 4 + self.num_objects + 2 + 2 * self.waypoints

    @property
    def seq_len(self) -> int:  # L
        return self.context * self.step_len

    @property
    def obj_start(self) -> int:
        return 4

    @property
    def route_start(self) -> int:
        return 4 + self.num_objects

    @property
    def q_start(self) -> int:
        return self.route_start + 2

    def to_dict(self) -> dict:
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        return omit_at_default(d, self, LATER_KEYS)  # runs recorded before such a key stay current

    @classmethod
    def from_dict(cls, d: dict) -> "CarFormerConfig":
        for key, off in REMOVED_KEYS.items():
            if d.get(key, off) != off:
                raise ValueError(f"the checkpoint's model uses {key}, which bevkit no longer has (it drove no "
                                 f"better): retrain it with `bevkit train`")
        d = {k: v for k, v in d.items() if k not in REMOVED_KEYS}
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown CarFormer config keys {sorted(unknown)}")
        return cls(**d)


def attention_mask(cfg: CarFormerConfig) -> Tensor:
    """(L, L) bool, True where query i may attend to key j: causal, plus (with block attention)
    every pair of the same step's block members both ways; with history "scene", keys of
    earlier steps only where they are scene tokens, and scene tokens only attend to scene
    tokens (so nothing of an earlier step's speed, light, route or actions reaches them)."""
    L, S = cfg.seq_len, cfg.step_len
    allowed = torch.ones(L, L, dtype=torch.bool).tril()
    if cfg.block_attention and cfg.block_members:
        spans = {"target_point": (0, 2), "light": (2, 3), "speed": (3, 4),
                 "objects": (cfg.obj_start, cfg.route_start), "route": (cfg.route_start, cfg.q_start)}
        inside = torch.zeros(S, dtype=torch.bool)
        for m in cfg.block_members:
            inside[slice(*spans[m])] = True
        member = inside.repeat(cfg.context)  # (L,)
        step = torch.arange(L) // S
        allowed |= member[:, None] & member[None, :] & (step[:, None] == step[None, :])
    if cfg.history == "scene":
        at = torch.arange(L) % S
        scene = (at >= cfg.obj_start) & (at < cfg.route_start)  # (L,)
        step = torch.arange(L) // S
        allowed &= ~((step[None, :] < step[:, None]) & ~scene[None, :])
        allowed &= ~(scene[:, None] & ~scene[None, :])
    return allowed


def token_types(cfg: CarFormerConfig) -> Tensor:
    K, W = cfg.num_objects, cfg.waypoints
    step = [TT_TPX, TT_TPY, TT_LIGHT, TT_SPEED] + [TT_OBJ] * K + [TT_ROUTE] * 2 + [TT_WPX, TT_WPY] * W
    return torch.tensor(step * cfg.context, dtype=torch.long)


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: CarFormerConfig):
        super().__init__()
        self.n_head = cfg.n_head
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)  # HF: Conv1D, weight stored transposed
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.dropout = cfg.dropout
        self.resid_dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        B, L, H = x.shape
        q, k, v = self.c_attn(x).split(H, dim=2)  # each (B, L, H)
        q, k, v = (t.view(B, L, self.n_head, H // self.n_head).transpose(1, 2) for t in (q, k, v))  # (B, nh, L, hd)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(B, L, H)
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, cfg: CarFormerConfig):
        super().__init__()
        self.c_fc = nn.Linear(cfg.n_embd, cfg.n_inner)
        self.c_proj = nn.Linear(cfg.n_inner, cfg.n_embd)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x), approximate="tanh")))  # GPT-2's gelu_new


class Block(nn.Module):
    """Pre-LN transformer block (GPT-2)."""

    def __init__(self, cfg: CarFormerConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd, eps=1e-5)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd, eps=1e-5)
        self.mlp = MLP(cfg)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        return x + self.mlp(self.ln_2(x))


def _mlp(d_in: int, h: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, h), nn.GELU(), nn.Linear(h, h))


class GRUHead(nn.Module):
    """PlanT's waypoint head: W waypoints one by one as cumulative deltas [m]."""

    def __init__(self, n_embd: int, hidden: int, waypoints: int):
        super().__init__()
        self.waypoints = waypoints
        self.proj = nn.Linear(n_embd, hidden)
        self.cell = nn.GRUCell(input_size=4, hidden_size=hidden + 1)  # +1: the light flag
        self.out = nn.Linear(hidden + 1, 2)

    def forward(self, h: Tensor, light: Tensor, target: Tensor) -> Tensor:
        """h (N, H), light (N,) 0/1, target (N, 2) [m] -> waypoints (N, W, 2) [m]."""
        z = torch.cat([self.proj(h), light[:, None].to(h.dtype)], dim=1)  # (N, hidden + 1)
        x = h.new_zeros(h.shape[0], 2)  # current waypoint [m], starts at the ego
        tp = target.to(h.dtype) * INPUT_SCALE
        out = []
        for _ in range(self.waypoints):
            z = self.cell(torch.cat([x * INPUT_SCALE, tp], dim=1), z)
            x = x + self.out(z)
            out.append(x)
        return torch.stack(out, dim=1)


class CarFormer(nn.Module):
    def __init__(self, config: CarFormerConfig):
        super().__init__()
        self.config = cfg = config
        H = cfg.n_embd
        # offsets of each discrete token type in the shared table
        sizes = [cfg.target_bins[0], cfg.target_bins[1], cfg.light_bins, cfg.speed_bins,
                 cfg.waypoint_bins[0], cfg.waypoint_bins[1], cfg.scene_dim if cfg.representation == "bev" else 0]
        off = [0]
        for s in sizes:
            off.append(off[-1] + s)
        self.off_tpx, self.off_tpy, self.off_light, self.off_speed, self.off_wpx, self.off_wpy, self.off_code = off[:7]
        self.transformer = nn.ModuleDict(dict(
            wte=nn.Embedding(off[-1], H), wpe=nn.Embedding(cfg.seq_len, H), drop=nn.Dropout(cfg.dropout),
            h=nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)]), ln_f=nn.LayerNorm(H, eps=1e-5)))
        self.type_emb = nn.Embedding(8, H)
        if cfg.representation != "bev":
            self.obj_mlp = _mlp(cfg.obj_dim, H)
        if cfg.representation == "attributes" or cfg.blank_empty_slots or cfg.blank_duplicate_slots:
            self.empty_object = nn.Parameter(torch.zeros(H))  # stands in for absent vehicles
        self.route_mlp = _mlp(ROUTE_DIM, H)
        if cfg.continuous_speed:
            self.speed_mlp = _mlp(1, H)
        self.gru = GRUHead(H, cfg.gru_hidden, cfg.waypoints)
        self.lm_head = nn.Linear(H, cfg.waypoint_bins[0] + cfg.waypoint_bins[1], bias=False)
        # slots / attributes: regress the vector; bev: logits over the codebook
        self.forecast_head = nn.Sequential(nn.LayerNorm(H), nn.Linear(H, cfg.scene_dim))
        self.apply(self._init)
        for name, p in self.named_parameters():  # GPT-2: scaled init of residual projections
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * cfg.n_layer))
        # built once: the mask, token types and positions never change between calls
        self.register_buffer("attn_mask", attention_mask(cfg), persistent=False)
        self.register_buffer("token_type", token_types(cfg), persistent=False)
        self.register_buffer("positions", torch.arange(cfg.seq_len), persistent=False)
        wp_off = torch.tensor([self.off_wpx, self.off_wpy] * cfg.waypoints)
        self.register_buffer("wp_offsets", wp_off, persistent=False)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)

    def num_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    # ---- embedding -------------------------------------------------------------------------
    def embed(self, batch: dict[str, Tensor]) -> Tensor:
        """Batch (see bevkit.data.carformer) -> token embeddings (B, L, H).

        `scene` is float (B, T, K, D) for slots/attributes, codes (B, T, K) long for bev.
        `waypoint_tokens` may be absent (inference): zeros stand in; causality keeps them from
        influencing any position before them."""
        cfg, wte = self.config, self.transformer.wte
        tp = batch["target_point"]  # (B, T, 2)
        B, T = tp.shape[:2]
        if T != cfg.context:
            raise ValueError(f"expected {cfg.context} context steps, got {T}")
        disc = torch.stack([tp[..., 0] + self.off_tpx, tp[..., 1] + self.off_tpy,
                            batch["light"] + self.off_light, batch["speed"] + self.off_speed], dim=2)  # (B, T, 4)
        scene = batch["scene"]
        if tuple(scene.shape[2:3]) != (cfg.num_objects,):
            raise ValueError(f"expected {cfg.num_objects} scene tokens per step, got scene {tuple(scene.shape)}")
        if cfg.representation == "bev":
            obj = wte(scene.long() + self.off_code)  # (B, T, K, H)
        else:
            empty = ~holds_vehicle(scene) if cfg.blank_empty_slots else None  # (B, T, K), from the raw place
            if cfg.blank_duplicate_slots:
                twice = duplicate_slots(scene, cfg.blank_duplicate_slots)  # (B, T, K)
                empty = twice if empty is None else empty | twice
            scene = scene.to(wte.weight.dtype)
            if cfg.slot_features == "place":
                scene = scene[..., -4:] * PLACE_GAIN  # (B, T, K, 4)
            if cfg.slot_velocity:
                if "scene_velocity" not in batch:
                    raise ValueError("this model reads each slot's velocity: the batch needs scene_velocity (B, T, K, 3)")
                scene = torch.cat([scene, batch["scene_velocity"].to(scene.dtype)], dim=-1)  # (B, T, K, obj_dim)
            obj = self.obj_mlp(scene)  # (B, T, K, H)
            if cfg.representation == "attributes" and "scene_mask" in batch:
                obj = torch.where(batch["scene_mask"][..., None], obj, self.empty_object.to(obj.dtype))
            if empty is not None:
                obj = torch.where(empty[..., None], self.empty_object.to(obj.dtype), obj)
        route = self.route_mlp(batch["route"].to(wte.weight.dtype))  # (B, T, 2, H)
        q = batch.get("waypoint_tokens")
        if q is None:
            q = torch.zeros(B, T, 2 * cfg.waypoints, dtype=torch.long, device=tp.device)
        tokens = wte(disc)  # (B, T, 4, H)
        if cfg.continuous_speed:
            speed = self.speed_mlp(batch["speed_value"].to(tokens.dtype)[..., None] * INPUT_SCALE)  # (B, T, H)
            tokens = torch.cat([tokens[:, :, :3], (tokens[:, :, 3] + speed)[:, :, None]], dim=2)
        x = torch.cat([tokens, obj, route, wte(q + self.wp_offsets)], dim=2)  # (B, T, S, H)
        x = x.reshape(B, T * cfg.step_len, -1)  # (B, L, H)
        return x + self.transformer.wpe(self.positions) + self.type_emb(self.token_type)

    def backbone(self, x: Tensor) -> Tensor:
        """(B, L, H) embeddings -> (B, L, H) final hidden states (after ln_f)."""
        x = self.transformer.drop(x)
        for block in self.transformer.h:
            x = block(x, self.attn_mask)
        return self.transformer.ln_f(x)

    def forward(self, batch: dict[str, Tensor], heads: tuple[str, ...] = ("gru", "lm", "forecast")) -> dict:
        """-> {"waypoints": (B, T, W, 2) [m], "lm_x"/"lm_y": (B, T, W, bins) logits,
        "forecast": (B, T, K, D) vectors or (B, T, K, C) code logits}, only the heads asked for;
        with forecast_place_only also "forecast_trained" (B, T, K, D), the change the loss sees."""
        cfg = self.config
        h = self.backbone(self.embed(batch))
        B = h.shape[0]
        h = h.view(B, cfg.context, cfg.step_len, -1)  # (B, T, S, H)
        out: dict[str, Tensor] = {}
        if "gru" in heads:
            last = h[:, :, cfg.q_start - 1]  # r_2: last block token, sees the whole step
            wp = self.gru(last.reshape(-1, last.shape[-1]), batch["light"].reshape(-1),
                          batch["target_point_xy"].reshape(-1, 2))
            out["waypoints"] = wp.view(B, cfg.context, cfg.waypoints, 2)
        if "lm" in heads:
            logits = self.lm_head(h[:, :, cfg.q_start - 1:cfg.step_len - 1])  # (B, T, 2W, nx + ny)
            nx = cfg.waypoint_bins[0]
            out["lm_x"], out["lm_y"] = logits[:, :, 0::2, :nx], logits[:, :, 1::2, nx:]
        if "forecast" in heads:
            f = self.forecast_head(h[:, :, cfg.obj_start:cfg.route_start])  # (B, T, K, D)
            start = batch["scene"].to(f.dtype)
            out["forecast"] = start + f if cfg.forecast_residual else f
            if cfg.forecast_place_only:  # the loss's; the forecast keeps the vector, moves the place
                out["forecast_trained"] = out["forecast"]
                out["forecast"] = torch.cat([start[..., :-4], out["forecast"][..., -4:]], dim=-1)
        return out


if __name__ == "__main__":  # parameter counts of the presets' sizes: python -m bevkit.carformer.model
    from bevkit.carformer.config import PRESETS

    for size in ("cpu-reference", "paper"):
        p = PRESETS[size]
        for rep, k, d in (("attributes", 16, 6), ("slots", 7, 128), ("slots", 14, 128), ("slots", 30, 128)):
            m = CarFormer(CarFormerConfig(representation=rep, num_objects=k, scene_dim=d, n_layer=p["n_layer"],
                                          n_head=p["n_head"], n_embd=p["n_embd"], n_inner=p["n_inner"]))
            print(f"{size:13s} {rep:10s} K={k:2d} D={d:3d}: {m.num_parameters():>11,} trainable parameters, "
                  f"{m.config.seq_len} tokens")
