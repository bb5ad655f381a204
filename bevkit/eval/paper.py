"""The paper's closed-loop figures, to print beside bevkit's own.

CarFormer (ECCV 2024) reports mean +- std over 3 runs of CARLA's Longest6 in three tables:
"Comparison on Longest6", "Ablation Study" (slots, each design choice off) and "Effect of Slot
Extraction on Driving" (7 / 14 / 30 slots, with and without enlarged small vehicles). A drive is
matched to the row whose setting it shares: its representation, block attention, forecasting,
creeping, action head, and for slots the SAVi's slot count (up to 7, up to 14, or more: the
paper's 30) and whether its BEV store enlarged small vehicles. bevkit's sumo-longest6 is SUMO's
version of the benchmark, not CARLA's: the paper's figure is a reference, not a target.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class PaperRow:
    label: str
    DS: tuple[float, float]  # mean, std
    IS: tuple[float, float]
    RC: tuple[float, float]

    def to_dict(self) -> dict:
        return asdict(self)


FULL = PaperRow("CarFormer, 30 slots, enlarged", (74.89, 1.44), (0.79, 0.02), (92.90, 1.28))
ROWS: dict[str, PaperRow] = {
    "bev": PaperRow("CarFormer, BEV (VQ-VAE)", (17.07, 3.78), (0.30, 0.04), (59.54, 4.34)),
    "attributes": PaperRow("CarFormer, attributes", (71.53, 3.52), (0.78, 0.06), (90.01, 1.60)),
    "slots": FULL,
    "slots-lm": PaperRow("CarFormer, slots, quantised actions (Q)", (66.87, 0.96), (0.74, 0.01), (87.12, 0.89)),
    "slots-no-block": PaperRow("CarFormer, slots, no block attention", (70.42, 2.68), (0.78, 0.02), (88.19, 2.00)),
    "slots-no-forecast": PaperRow("CarFormer, slots, no forecasting", (57.25, 2.89), (0.63, 0.03), (89.54, 1.48)),
    "slots-no-creep": PaperRow("CarFormer, slots, no creeping", (69.16, 2.20), (0.83, 0.01), (80.52, 1.88)),
    "slots-7": PaperRow("CarFormer, 7 slots, enlarged", (62.93, 6.78), (0.73, 0.07), (80.20, 1.87)),
    "slots-14": PaperRow("CarFormer, 14 slots, enlarged", (69.75, 8.03), (0.78, 0.04), (86.17, 2.79)),
    "slots-7-plain": PaperRow("CarFormer, 7 slots, not enlarged", (48.17, 8.61), (0.56, 0.08), (86.70, 5.21)),
    "slots-14-plain": PaperRow("CarFormer, 14 slots, not enlarged", (49.34, 5.66), (0.54, 0.07), (92.33, 2.43)),
    "slots-30-plain": PaperRow("CarFormer, 30 slots, not enlarged", (71.48, 5.25), (0.75, 0.06), (93.00, 0.23)),
}


@dataclass(frozen=True)
class Setting:
    """What of a drive the paper's tables vary."""
    representation: str  # slots, attributes or bev
    read_off_slots: bool = False  # attribute vectors read off SAVi's slots: a row the paper has not
    block_attention: bool = True
    forecasting: bool = True
    creep: bool = True
    mode: str = "gru"
    slots: int = 30  # SAVi's slot count
    enlarged: bool = True


def match(s: Setting) -> str | None:
    """The key of the paper's row with this setting, or None where the paper has none."""
    if s.read_off_slots:
        return None
    if s.representation in ("bev", "attributes"):
        return s.representation if s.block_attention and s.forecasting and s.creep and s.mode == "gru" else None
    ablated = [name for name, off in (("lm", s.mode != "gru"), ("no-block", not s.block_attention),
                                      ("no-forecast", not s.forecasting), ("no-creep", not s.creep)) if off]
    count = 7 if s.slots <= 7 else 14 if s.slots <= 14 else 30
    if len(ablated) > 1 or (ablated and (count != 30 or not s.enlarged)):
        return None  # the paper changes one thing at a time
    if ablated:
        return f"slots-{ablated[0]}"
    if not s.enlarged:
        return f"slots-{count}-plain"
    return "slots" if count == 30 else f"slots-{count}"


def setting_of(agent, creep: bool, mode: str) -> Setting | None:
    """The Setting of a closed-loop CarFormer agent (bevkit.agent.carformer.CarFormerPolicy)."""
    policy = getattr(agent, "policy", None)
    if policy is None or not hasattr(policy, "model"):
        return None
    mcfg, train = policy.model.config, policy.checkpoint.get("train_config") or {}
    slots = agent.slots.model.config.num_slots if getattr(agent, "slots", None) is not None else 30
    raster = getattr(agent, "raster_config", None)
    return Setting(representation=mcfg.representation, read_off_slots=agent.cfg.object_slots is not None,
                   block_attention=mcfg.block_attention, forecasting=float(train.get("forecast_weight", 1.0)) > 0,
                   creep=creep, mode=mode, slots=slots, enlarged=bool(raster.enlarge) if raster is not None else True)


def paper_row(agent, creep: bool, mode: str) -> dict | None:
    """The matching paper row as recorded in a drive result (label and figures), or None."""
    setting = setting_of(agent, creep, mode)
    key = match(setting) if setting is not None else None
    return {"key": key, **ROWS[key].to_dict()} if key is not None else None


__all__ = ["ROWS", "PaperRow", "Setting", "match", "paper_row", "setting_of"]
