"""CarFormer in closed loop: live raster -> (frozen SAVi) -> CarFormer inputs -> waypoints.

The trained policy comes from `bevkit.carformer.infer.load_policy` (`Policy.predict(batch)
-> (B, W, 2)`); everything between the simulator and that batch is the agent's, built from
the functions the dataset uses (see bevkit.agent.inputs).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bevkit.agent import pretrained
from bevkit.agent.frames import AgentFrame, DrivingPolicy, EpisodeInfo
from bevkit.agent.inputs import InputBuilder, attribute_scene, live_frame_tables
from bevkit.agent.raster import LiveRasterizer
from bevkit.agent.savi import LiveSlotEncoder
from bevkit.carformer.infer import load_policy
from bevkit.raster.store import BEVStore, recorded_raster_config
from bevkit.slots.model import load_checkpoint
from bevkit.stores.dataset import Dataset
from bevkit.stores.schema import SchemaError
from bevkit.tokenize.kmeans import TokenizerSet


def check_policy_matches_dataset(root: Path, policy) -> None:
    """Refuse a checkpoint that was not trained on this dataset's data pipeline: its
    tokenizers (bins and the dataset they were fitted on), and the scene store it needs."""
    tokenizers_path = Dataset(root).tokenizers_path
    ours = TokenizerSet.load(tokenizers_path)
    theirs = policy.tokenizers
    if theirs.fitted_on.get("dataset") != ours.fitted_on.get("dataset") or \
            theirs.fitted_on.get("data_hash") != ours.fitted_on.get("data_hash"):
        raise SchemaError(f"the checkpoint's tokenizers were fitted on dataset {theirs.fitted_on.get('dataset')}, "
                          f"{root} holds {ours.fitted_on.get('dataset')}: evaluate it with the dataset it was trained on")
    for name, tok in ours.tokenizers.items():
        other = theirs.tokenizers.get(name)
        if other is None or other.bins != tok.bins or \
                any(not np.array_equal(a.centroids, b.centroids) for a, b in zip(tok.axes, other.axes)):
            raise SchemaError(f"the checkpoint's {name!r} tokenizer differs from {tokenizers_path} "
                              f"(refitted since training?)")
    if theirs.normalisation != ours.normalisation:
        raise SchemaError(f"the checkpoint's input normalisation differs from {tokenizers_path}")
    cfg = policy.sample_config
    if cfg.representation in ("slots", "bev") or cfg.object_slots is not None:
        raster = recorded_raster_config(root, cfg.bev_name)  # raises when the store is missing
        recorded = getattr(policy, "checkpoint", {}).get("bev_params")  # present in newer checkpoints
        if recorded is not None and recorded != raster.params():
            raise SchemaError(f"the checkpoint was trained on BEV parameters {recorded}, {root}/{cfg.bev_name} "
                              f"holds {raster.params()}")


class CarFormerPolicy(DrivingPolicy):
    """A trained CarFormer (slots, attributes or BEV) driving through the shared harness.

    `policy` takes an already loaded Policy-like object (tests pass a fake one); otherwise the
    checkpoint is loaded. `savi` overrides the SAVi checkpoint (default: the one under
    DATASET/savi/ that the slots store was extracted with, found by hash)."""

    name = "carformer"

    def __init__(self, dataset: str | Path, checkpoint: str | Path | None = None, policy=None,
                 savi: str | Path | None = None, device: str = "cpu", mode: str = "gru"):
        self.root = Path(dataset)
        # a shipped model carries its raster, palette and SAVi: it drives on any dataset
        self.shipped = pretrained.resolve(checkpoint) if pretrained.is_pretrained(checkpoint) else None
        if self.shipped is not None:
            if savi is not None:
                raise SchemaError(f"{checkpoint} brings its own SAVi: leave out --savi")
            policy = self.shipped.load_policy(device)
        elif policy is None:
            if checkpoint is None:
                raise ValueError("the carformer policy needs a checkpoint")
            if not Path(checkpoint).exists():
                raise SchemaError(f"{checkpoint}: no such CarFormer checkpoint")
            try:
                policy = load_policy(checkpoint, device=device)
            except Exception as e:  # a stray file, another model's state dict, an old format
                first = str(e).splitlines()[0][:200] if str(e) else ""
                raise SchemaError(f"{checkpoint}: cannot load as a CarFormer checkpoint "
                                  f"({type(e).__name__}: {first})") from None
        if self.shipped is None:
            check_policy_matches_dataset(self.root, policy)
        self.policy, self.checkpoint, self.mode = policy, checkpoint, mode
        self.cfg = policy.sample_config
        self.representation = self.cfg.representation
        self.inputs = InputBuilder(policy.tokenizers, self.cfg)
        self._rasters: dict[str, LiveRasterizer] = {}
        # attributes read off slots (SampleConfig.object_slots) see the scene through SAVi too
        self.slots_name = self.cfg.object_slots or self.cfg.slots_name
        sees_slots = self.representation == "slots" or self.cfg.object_slots is not None
        if self.shipped is not None:
            self.raster_config = self.shipped.raster_config if sees_slots else None
            self.slots = self.shipped.slot_encoder(device) if sees_slots else None
        else:
            self.raster_config = recorded_raster_config(self.root, self.cfg.bev_name) \
                if self.representation == "bev" or sees_slots else None
            self.slots = self._slot_encoder(savi, device) if sees_slots else None
        self._raster: LiveRasterizer | None = None
        self._episode: EpisodeInfo | None = None
        self.last_raster: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # for videos / debugging

    def _slot_encoder(self, savi: str | Path | None, device: str):
        ds = Dataset(self.root)
        if savi is None:
            path, bf16 = ds.savi_of_slots(self.slots_name)
        else:
            path, bf16 = Path(savi), ds.check_savi_of_slots(Path(savi), self.slots_name)
        model, _ = load_checkpoint(path, map_location=device)
        mcfg = getattr(self.policy, "config", None)
        if mcfg is not None and self.representation == "slots" and (
                getattr(mcfg, "num_objects", model.config.num_slots) != model.config.num_slots
                or getattr(mcfg, "scene_dim", model.config.slot_dim) != model.config.slot_dim):
            raise SchemaError(f"the checkpoint expects {mcfg.num_objects} slots of size {mcfg.scene_dim}, "
                              f"SAVi {path} gives {model.config.num_slots} of size {model.config.slot_dim}")
        palette = BEVStore(self.root, self.cfg.bev_name).palette
        return LiveSlotEncoder(model, palette, self.raster_config.bev.size, bf16=bf16)

    def reset(self, episode: EpisodeInfo) -> None:
        self._episode = episode
        self.inputs.reset()
        if self.raster_config is not None:
            if episode.town not in self._rasters:  # the town's static raster is drawn once per process
                self._rasters = {episode.town: LiveRasterizer(self.raster_config,
                                                              episode.backend.map_geometry(episode.town))}
            self._raster = self._rasters[episode.town]
            self._raster.reset(episode.episode)
        if self.slots is not None:
            self.slots.reset()

    def act(self, frame: AgentFrame) -> np.ndarray:
        frames, actors, _lights = live_frame_tables(frame.route, frame.sim_dt, frame.state, frame.obs, frame.progress)
        if self.representation == "attributes" and self.slots is None:
            scene, mask = attribute_scene(actors, self.cfg, self.policy.tokenizers)
            self.inputs.push(frames, scene, mask)
        else:
            self.last_raster = bev, savi, _inst = self._raster.frame(frame.state, frame.obs, frame.route,
                                                                      frame.progress)
            self.inputs.push(frames, self.slots.encode(savi) if self.slots is not None else bev)
        batch = self.inputs.batch(self._waypoints())
        # the fake policies of the tests know only the default mode
        wp = self.policy.predict(batch) if self.mode == "gru" else self.policy.predict(batch, mode=self.mode)
        wp = np.asarray(wp)[0].astype(np.float64)
        self.inputs.record_prediction(wp)
        return wp

    def _waypoints(self) -> int:
        cfg = getattr(self.policy, "config", None)
        return int(getattr(cfg, "waypoints", 4))

    def describe(self) -> dict:
        return {"policy": self.name, "checkpoint": str(self.checkpoint) if self.checkpoint else None,
                "representation": self.representation, "context": self.cfg.context, "mode": self.mode}
