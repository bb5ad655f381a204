"""Shipped models: a trained CarFormer (and the frozen SAVi a slot-reading one sees through)
packaged with everything driving needs, so that it drives on any dataset folder.

    bevkit eval drive DATASET --checkpoint pretrained:NAME --benchmark sumo-smoke

A model's folder (bevkit/models/NAME/, or one under a folder named in $BEVKIT_MODELS) holds
- `carformer.pt`: the run's best.pt as training wrote it (config, weights, tokenizers);
- `savi.pt`: the SAVi its slots came from, for models that read slots;
- `probe.pt`: a few of the run's own test samples with the waypoints (and SAVi slots) the model
  gave for them when it was packaged;
- `model.json`: the record: the BEV raster it was trained on, the palette, the run's training
  config and validation figures, the data and pipeline that made it, its drives' scores, and the
  files' hashes.
Loading checks the hashes and runs the probe: code that no longer computes what the model was
trained with (a changed input, layer or raster) refuses it in one line rather than drive wrongly.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from bevkit import __version__
from bevkit.agent.savi import LiveSlotEncoder
from bevkit.carformer.checkpoint import code_version
from bevkit.carformer.infer import Policy, load_policy
from bevkit.data.carformer import CarFormerDataset
from bevkit.raster.render import RasterConfig
from bevkit.raster.store import BEVStore
from bevkit.slots.model import load_checkpoint as load_savi
from bevkit.stores.checkpoint import file_hash
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import atomic_dir
from bevkit.stores.names import plain_name
from bevkit.stores.schema import SchemaError

PREFIX = "pretrained:"
FORMAT = 1  # of model.json and the folder's files
PACKAGED = Path(__file__).resolve().parent.parent / "models"
PROBE_SAMPLES = 4
PROBE_FRAMES = 3  # consecutive SAVi frames: the first pairs with itself, the next two with their previous
WAYPOINT_TOLERANCE = 1e-4  # [m] float32 arithmetic reordered by another torch build stays far below it
SLOT_TOLERANCE = 2e-2  # slots are float16 (the store's dtype): one step of it at |x| ~ 8


class ModelMismatch(SchemaError):
    """A shipped model this code cannot drive as it was trained (one line, with the fix)."""


def is_pretrained(spec: object) -> bool:
    return isinstance(spec, str) and spec.startswith(PREFIX)


def search_path() -> list[Path]:
    """Folders holding shipped models: those in $BEVKIT_MODELS (os.pathsep-separated) first."""
    extra = [Path(p) for p in os.environ.get("BEVKIT_MODELS", "").split(os.pathsep) if p]
    return [*extra, PACKAGED]


def available() -> list[str]:
    names = {p.parent.name for d in search_path() if d.is_dir() for p in d.glob("*/model.json")}
    return sorted(names)


@dataclass(frozen=True)
class ShippedModel:
    name: str
    folder: Path
    record: dict

    @property
    def carformer(self) -> Path:
        return self.folder / "carformer.pt"

    @property
    def savi(self) -> Path | None:
        return self.folder / "savi.pt" if "savi.pt" in self.record["files"] else None

    @property
    def raster_config(self) -> RasterConfig:
        return RasterConfig.from_params(self.record["raster"])

    @cached_property
    def probe(self) -> dict:
        """probe.pt: the stored inputs and what the model answered for them when it was packaged."""
        return torch.load(self.folder / "probe.pt", map_location="cpu", weights_only=True)

    def load_policy(self, device: str | torch.device = "cpu") -> Policy:
        """The CarFormer, after its files and its probe's waypoints were checked."""
        self._check_files()
        policy = load_policy(self.carformer, device=device)
        self._require_close(policy.predict(self.probe["batch"]), self.probe["waypoints"],
                            WAYPOINT_TOLERANCE, "its probe's waypoints differ", " m")
        return policy

    def slot_encoder(self, device: str | torch.device = "cpu") -> LiveSlotEncoder:
        """The frozen SAVi as the agent runs it, after its probe's slots were checked."""
        model, _ = load_savi(self.savi, map_location=device)
        palette = np.asarray(self.record["palette"], np.uint8)
        encoder = LiveSlotEncoder(model, palette, self.raster_config.bev.size, bf16=self.record["savi_bf16"])
        self._require_close(encode_frames(encoder, self.probe["savi_frames"].numpy()), self.probe["slots"],
                            SLOT_TOLERANCE, "its SAVi gives other slots for its probe's frames")
        return encoder

    def _require_close(self, got: np.ndarray, want: torch.Tensor, tolerance: float, what: str,
                       unit: str = "") -> None:
        worst = float(np.abs(got - want.numpy()).max())
        if not worst <= tolerance:
            raise self._mismatch(f"{what} by {worst:.2g}{unit}")

    def _check_files(self) -> None:
        for name, sha in self.record["files"].items():
            path = self.folder / name
            if not path.is_file() or file_hash(path) != sha:
                raise ModelMismatch(f"shipped model {self.name}: {path} is missing or damaged; reinstall bevkit")

    def _mismatch(self, what: str) -> ModelMismatch:
        return ModelMismatch(f"shipped model {self.name} was made by bevkit {self.record['made_by']} and does not "
                             f"match this code ({what}): package it again from its run (`bevkit models package`) "
                             f"or drive it with that version")


def resolve(spec: str) -> ShippedModel:
    """'pretrained:NAME' -> its folder and record, or one line naming the models there are."""
    name = spec[len(PREFIX):] if is_pretrained(spec) else spec
    for d in search_path():
        path = d / name / "model.json"
        if name and path.is_file():
            record = json.loads(path.read_text())
            if record.get("format") != FORMAT:
                raise ModelMismatch(f"shipped model {name} is in format {record.get('format')}, this bevkit "
                                    f"reads {FORMAT}: package it again with `bevkit models package`")
            return ShippedModel(name, path.parent, record)
    raise SchemaError(f"no shipped model {name!r}: there are {', '.join(available()) or 'none'} "
                      f"(`bevkit models list`)")


def checkpoint_file(spec: str) -> Path:
    """The CarFormer file a --checkpoint names: a path, or a shipped model's carformer.pt."""
    return resolve(spec).carformer if is_pretrained(spec) else Path(spec)


def encode_frames(encoder: LiveSlotEncoder, frames: np.ndarray) -> np.ndarray:
    """Consecutive SAVi frames (F, H, W) through the live encoder, from an episode's start ->
    slots (F, K, D) float32; the encoder is left at an episode's start again."""
    encoder.reset()
    slots = np.stack([encoder.encode(f) for f in frames]).astype(np.float32)
    encoder.reset()
    return slots


def _probe(root: Path, policy: Policy, savi: Path | None, bf16: bool, raster: RasterConfig) -> dict:
    """Test samples of the run's own data and what the model answers for them."""
    for split in ("test", "val", "train"):  # the test split where there is one
        data = CarFormerDataset(root, split, policy.sample_config, tokenizers=policy.tokenizers)
        if len(data):
            break
    picks = np.linspace(0, len(data) - 1, PROBE_SAMPLES).round().astype(int)
    batch = torch.utils.data.default_collate([data[int(i)] for i in picks])
    batch = {k: v for k, v in batch.items() if not k.startswith("scene_future") and k != "waypoints"}
    out = {"batch": batch, "waypoints": torch.from_numpy(policy.predict(batch))}
    if savi is not None:
        store = BEVStore(root, policy.sample_config.bev_name)
        episode = store.episodes[0]
        frames = store.read(episode, slice(0, PROBE_FRAMES), arrays=("savi",))["savi"]  # (F, H, W) uint8
        model, _ = load_savi(savi)
        encoder = LiveSlotEncoder(model, store.palette, raster.bev.size, bf16=bf16)
        out["savi_frames"] = torch.from_numpy(np.ascontiguousarray(frames))
        out["slots"] = torch.from_numpy(encode_frames(encoder, frames))
    return out


def _drives(root: Path, sha: str) -> list[dict]:
    """The stored closed-loop results of exactly this checkpoint file."""
    out = []
    for path in sorted(Dataset(root).results_dir.glob("drive-*-*.json")):
        r = json.loads(path.read_text())
        if isinstance(r, dict) and r.get("checkpoint_sha") == sha:
            s = r["summary"]
            out.append({"benchmark": r["benchmark"], "DS": s["DS"], "RC": s["RC"], "IS": s["IS"],
                        "runs": s["runs"], "command": r.get("command", "")})
    return out


def package(root: Path, run: str, name: str, description: str = "", folder: Path = PACKAGED) -> ShippedModel:
    """Package the CarFormer run DATASET/carformer/RUN (and its SAVi, for slot-reading runs) as
    shipped model NAME under `folder`, replacing one of that name."""
    plain_name(name, "model name")
    root, ds = Path(root), Dataset(root)
    ckpt_path = ds.carformer_checkpoint(run)
    if not ckpt_path.is_file():
        raise SchemaError(f"{ckpt_path}: no such CarFormer run (train it with `bevkit train`)")
    policy = load_policy(ckpt_path)
    cfg = policy.sample_config
    sees_slots = cfg.representation == "slots" or cfg.object_slots is not None
    if cfg.representation == "bev":
        raise SchemaError(f"{run} reads VQ-VAE codes: shipping its VQ-VAE is not supported; ship a slots or "
                          f"attributes run")
    savi, bf16 = ds.savi_of_slots(cfg.object_slots or cfg.slots_name) if sees_slots else (None, False)
    raster = RasterConfig.from_params(ds.raster_params(cfg.bev_name))
    stages = ds.manifest().data["stages"]
    with atomic_dir(Path(folder) / name) as tmp:
        shutil.copyfile(ckpt_path, tmp / "carformer.pt")
        if savi is not None:
            shutil.copyfile(savi, tmp / "savi.pt")
        torch.save(_probe(root, policy, savi, bf16, raster), tmp / "probe.pt")
        files = {p.name: file_hash(p) for p in sorted(tmp.iterdir())}
        record = {
            "format": FORMAT, "name": name, "description": description, "bevkit_version": __version__,
            "made_by": code_version(), "representation": cfg.representation, "files": files,
            "raster": raster.params(), "palette": BEVStore(root, cfg.bev_name).palette.tolist(),
            "savi_bf16": bool(bf16),
            "run": {"name": run, "epoch": policy.checkpoint.get("epoch"), "val": policy.checkpoint.get("val"),
                    "train_config": policy.checkpoint.get("train_config"), "trained_by": policy.checkpoint.get("version")},
            "data": {"dataset": root.name, "stages": {k: v.get("params") for k, v in stages.items()}},
            "drives": _drives(root, file_hash(ckpt_path)),
        }
        (tmp / "model.json").write_text(json.dumps(record, indent=1, default=str) + "\n")
    return resolve(PREFIX + name)


__all__ = ["FORMAT", "ModelMismatch", "PREFIX", "ShippedModel", "available", "checkpoint_file", "is_pretrained",
           "package", "resolve", "search_path"]
