"""Gymnasium environments over bevkit's simulators: `import bevkit.envs` registers them.

    import gymnasium as gym
    import bevkit.envs  # noqa: F401
    env = gym.make("bevkit/sumo-smoke-v0", render_mode="rgb_array")

Ids (`ENV_IDS`): one per named benchmark (`bevkit/sumo-smoke-v0`, ...), one per SUMO town
kind (`bevkit/sumo-grid-v0`, ...: routes drawn in that town; `towns=("grid@3",)` picks
another draw of the kind) and one per highway-env scenario (`bevkit/highway-merge-v0`, ...).
The env is `bevkit.envs.driving.DrivingEnv`; its docstring describes the spaces.
"""
from __future__ import annotations

try:
    import gymnasium
except ImportError as e:  # gymnasium is the `gym` extra's
    raise ImportError("bevkit.envs needs gymnasium: pip install 'bevkit[gym]'") from e

from bevkit.backends.highway.scenarios import SCENARIOS
from bevkit.backends.sumo.towns import TOWN_KINDS
from bevkit.envs.driving import DrivingEnv
from bevkit.eval.benchmarks import BENCHMARKS

ENTRY_POINT = "bevkit.envs.driving:DrivingEnv"


def _ids() -> dict[str, dict]:
    """env id -> the DrivingEnv keywords it stands for."""
    ids = {f"bevkit/{name}-v0": {"benchmark": name} for name in BENCHMARKS}
    ids.update({f"bevkit/sumo-{kind}-v0": {"backend": "sumo", "towns": (kind,)} for kind in TOWN_KINDS})
    ids.update({f"bevkit/highway-{name}-v0": {"backend": "highway", "towns": (name,)} for name in SCENARIOS})
    return ids


ENV_IDS: dict[str, dict] = _ids()

for _id, _kwargs in ENV_IDS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point=ENTRY_POINT, kwargs=_kwargs)

__all__ = ["DrivingEnv", "ENV_IDS"]
