"""Background traffic of mixed classes for a SUMO town, reproducible per seed."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

# SUMO vType per actor class: vClass, length, width [m], max speed [m/s], speed deviation.
VTYPES: dict[str, dict] = {
    "car": dict(vClass="passenger", length=4.6, width=1.9, maxSpeed=16.0, speedDev=0.1),
    "truck": dict(vClass="truck", length=7.5, width=2.4, maxSpeed=13.0, speedDev=0.05),
    "bus": dict(vClass="bus", length=12.0, width=2.5, maxSpeed=12.0, speedDev=0.05),
    "motorcycle": dict(vClass="motorcycle", length=2.2, width=0.9, maxSpeed=16.0, speedDev=0.1),
    "bicycle": dict(vClass="bicycle", length=1.7, width=0.65, maxSpeed=5.5, speedDev=0.15),
}
VCLASS_TO_CLASS = {v["vClass"]: k for k, v in VTYPES.items()}

# The ego: CARLA's default car size, no dawdling, so the expert is crisp and repeatable.
EGO_VTYPE = dict(vClass="passenger", length=4.9, width=2.12, maxSpeed=13.89, speedFactor=1.0,
                 speedDev=0.0, sigma=0.0, accel=2.6, decel=4.5, minGap=2.5)


@dataclass(frozen=True)
class TrafficConfig:
    density: float = 8.0  # [vehicles per km of lane] kept steady by topping up arrivals
    mix: dict = field(default_factory=lambda: {"car": 0.64, "truck": 0.08, "bus": 0.05,
                                               "motorcycle": 0.12, "bicycle": 0.11})
    warmup: float = 60.0  # [s] background traffic runs this long before the ego starts
    top_up_every: float = 1.0  # [s] how often arrived vehicles are replaced
    top_up_max: int = 4  # vehicles added per top-up at most (spreads insertions)
    # [s] a background vehicle standing this long is stuck (SUMO's lane-change deadlocks)
    # and is removed, so it cannot block the ego for minutes; red lights last under 60 s.
    jam_timeout: float = 90.0

    def __post_init__(self) -> None:
        if self.density < 0:
            raise ValueError(f"traffic density must be >= 0, got {self.density}")
        unknown = set(self.mix) - set(VTYPES)
        if unknown:
            raise ValueError(f"unknown traffic classes {sorted(unknown)}; known: {sorted(VTYPES)}")
        if self.warmup < 0 or self.top_up_every <= 0 or self.top_up_max < 1 or self.jam_timeout <= 0:
            raise ValueError("warmup must be >= 0, top_up_every and jam_timeout > 0, top_up_max >= 1")


class TripSampler:
    """Random (class, origin, destination) triples for one episode, from its seed."""

    def __init__(self, edges_by_class: dict[str, list[str]], config: TrafficConfig, seed: int):
        self.rng = np.random.default_rng([seed, 104729])
        self.edges = edges_by_class
        self.classes = [c for c in config.mix if len(edges_by_class.get(c, [])) >= 2]
        p = np.array([config.mix[c] for c in self.classes], dtype=float)
        self.p = p / p.sum() if len(p) else p

    def sample(self) -> tuple[str, str, str]:
        cls = self.classes[self.rng.choice(len(self.classes), p=self.p)]
        pool = self.edges[cls]
        a, b = self.rng.choice(len(pool), size=2, replace=False)
        return cls, pool[a], pool[b]


def write_traffic(path: Path, sampler: TripSampler, n_initial: int, spread: float) -> None:
    """vTypes, plus the initial population as trips departing at random positions within
    `spread` seconds. Trips name only origin and destination: SUMO routes them at insertion
    and drops the (rare) unroutable ones (`--ignore-route-errors`)."""
    lines = ["<routes>"]
    lines.append('  <vType id="ego" ' + " ".join(f'{k}="{v}"' for k, v in EGO_VTYPE.items()) + "/>")
    for name, vt in VTYPES.items():
        lines.append(f'  <vType id="{name}" ' + " ".join(f'{k}="{v}"' for k, v in vt.items()) + "/>")
    if sampler.classes:
        departs = np.sort(sampler.rng.uniform(0, spread, n_initial))
        for i, t in enumerate(departs):
            cls, a, b = sampler.sample()
            lines.append(f'  <trip id="bg{i}" type="{cls}" depart="{t:.1f}" from={quoteattr(a)} to={quoteattr(b)} '
                         'departLane="best" departPos="random_free" departSpeed="max"/>')
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
