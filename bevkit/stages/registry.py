"""Every stage by name, in the order a pipeline runs them."""
from __future__ import annotations

from bevkit.stages.base import Stage
from bevkit.stages.collect import CollectStage
from bevkit.stages.dagger import DaggerStage
from bevkit.stages.eval import EvalStage
from bevkit.stages.rasterize import RasterizeStage
from bevkit.stages.slots import SlotsStage
from bevkit.stages.tokenize import TokenizeStage
from bevkit.stages.train import TrainStage
from bevkit.stages.vqvae import VqvaeStage

# in the order a pipeline runs them
STAGES: dict[str, type[Stage]] = {s.name: s for s in (
    CollectStage, RasterizeStage, TokenizeStage, SlotsStage, VqvaeStage, TrainStage, DaggerStage, EvalStage)}
ORDER: tuple[str, ...] = tuple(STAGES)
