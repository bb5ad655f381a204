"""`bevkit eval forecast`: CarFormer as a world model (paper Table "Forecasting Results").

The forecasting head's slots for t + f are decoded by the frozen SAVi decoder; the argmax of
the alpha masks gives per-pixel slot ids, scored against the ground-truth instance ids of
frame t + f with FG-ARI and Hungarian mIoU (`bevkit.metrics.objects`). Two reference rows
come from the same samples: Input-Copy (the slots of t decoded, as if nothing moved) and SAVi
on the true frame t + f (the upper bound: it sees the frame being predicted).
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from bevkit.carformer.infer import load_policy
from bevkit.data.carformer import CarFormerDataset
from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, miou_batch, paired_difference, summarise
from bevkit.progress import progress_bar
from bevkit.raster.store import BEVStore
from bevkit.slots.grid import downsample
from bevkit.slots.model import savi_for
from bevkit.stores.schema import SchemaError
from bevkit.viz import grid_png

if TYPE_CHECKING:
    from bevkit.carformer.model import CarFormerConfig

ROWS = ("CarFormer", "Input-Copy", "SAVi (true frame)")
DRAWN = 0.3  # a decoded pixel brighter than this (summed over RGB) shows something


def drawn(recon: torch.Tensor) -> np.ndarray:
    """(B, 3, h, w) decoded frames -> (B, h, w) bool, where something was drawn."""
    return recon.sum(dim=1).numpy() > DRAWN


def _truth(store, ds, rows: np.ndarray, resolution: int) -> np.ndarray:
    """Instance ids (B, h, w) of global dataset rows at the SAVi resolution (nearest, as in
    training), read with one store access per episode of the batch."""
    ep = np.searchsorted(ds.offsets, rows, side="right") - 1
    out = np.zeros((len(rows), resolution, resolution), np.uint8)
    for e in np.unique(ep):
        sel = np.flatnonzero(ep == e)
        ins = store.read(ds.episodes[e], rows[sel] - ds.offsets[e], ("instances",))["instances"]
        s = ins.shape[-1] // resolution
        out[sel] = downsample(ins, s)
    return out


@dataclass
class ForecastBatch:
    rows: np.ndarray  # (B,) global dataset rows of frame t
    batch: dict  # the CarFormer samples
    now: torch.Tensor  # (B, K, D) the slots of frame t (Input-Copy)
    forecast: torch.Tensor  # (B, K, D) CarFormer's slots for t + f
    future: torch.Tensor  # (B, K, D) SAVi's slots of frame t + f
    truth: np.ndarray  # (B, h, w) instance ids of frame t + f at the SAVi resolution


class ForecastSamples:
    """`samples` evenly spread samples of `split` (val when a tiny dataset has no test routes),
    the frozen SAVi and the instance masks: what `bevkit eval forecast` and the forecasting
    benches score, batch by batch."""

    def __init__(self, root: Path, policy, savi: Path | None = None, split: str = "test", samples: int = 256,
                 checkpoint: Path | str = "the checkpoint"):
        self.root, self.policy = Path(root), policy
        sc = self.sc = policy.sample_config
        if sc.representation != "slots" or sc.forecast < 1:
            raise SchemaError(f"{checkpoint}: forecasting is evaluated on slots models trained with a forecast horizon "
                              f"(this one: {sc.representation}, forecast {sc.forecast})")
        self.savi = savi_for(self.root, sc.slots_name, savi)
        try:
            ds = CarFormerDataset(self.root, split, sc, tokenizers=policy.tokenizers)
            if len(ds) == 0:
                raise SchemaError("empty")
        except SchemaError:
            if split != "test":
                raise
            split = "val"
            ds = CarFormerDataset(self.root, split, sc, tokenizers=policy.tokenizers)
        self.ds, self.split = ds, split
        self.store = BEVStore(self.root, sc.bev_name)
        self.pick = np.unique(np.linspace(0, len(ds) - 1, min(samples, len(ds))).round().astype(int))

    def truth(self, rows: np.ndarray) -> np.ndarray:
        """Instance ids (B, h, w) of global dataset rows at the SAVi resolution."""
        return _truth(self.store, self.ds, rows, self.savi.config.resolution)

    @torch.inference_mode()
    def batches(self, batch: int = 32) -> Iterator[ForecastBatch]:
        for i in range(0, len(self.pick), batch):
            idx = self.pick[i:i + batch]
            b = self.ds.__getitems__(idx)
            pred = self.policy.model(self.policy._inputs(b), heads=("forecast",))["forecast"][:, -1].float().cpu()
            rows = self.ds.index[idx]
            yield ForecastBatch(rows=rows, batch=b, now=b["scene"][:, -1].float(), forecast=pred,
                                future=b["scene_future"][:, -1].float(), truth=self.truth(rows + self.sc.forecast))


@torch.inference_mode()
def evaluate_forecast(root: Path, checkpoint: Path, savi: Path | None = None, split: str = "test",
                      samples: int = 256, batch: int = 32, keep_overlays: int = 0, policy=None,
                      progress: bool = False) -> dict:
    """FG-ARI / mIoU of the three rows at the checkpoint's horizon f on `samples` evenly spread
    samples of `split` (val when a tiny dataset has no test routes). `policy`: the checkpoint
    already loaded (`load_policy`), if the caller has it."""
    policy = policy or load_policy(checkpoint)
    fs = ForecastSamples(root, policy, savi, split, samples, checkpoint)
    scores = {r: {"fg_ari": [], "miou": []} for r in ROWS}
    overlays, spare = [], []
    bar = progress_bar(total=len(fs.pick), desc="eval forecast", unit="sample", enabled=progress)
    for fb in fs.batches(batch):
        bar.update(len(fb.rows))
        slots = {"CarFormer": fb.forecast, "Input-Copy": fb.now, "SAVi (true frame)": fb.future}
        recons = {}
        for row, z in slots.items():
            recon, _, masks = fs.savi.decode(z)
            ids = masks_to_ids(masks)  # (B, h, w)
            scores[row]["fg_ari"].append(fg_ari_batch(fb.truth, ids))
            scores[row]["miou"].append(miou_batch(fb.truth, ids))
            recons[row] = drawn(recon)  # (B, h, w)
        for j in range(len(fb.rows)):  # samples with vehicles first: an empty frame's overlay shows nothing
            keep = overlays if fb.truth[j].any() else spare
            if len(keep) < keep_overlays:
                keep.append(np.stack([fb.truth[j] > 0, recons["SAVi (true frame)"][j], recons["CarFormer"][j]], -1))
    bar.close()
    overlays = (overlays + spare)[:keep_overlays]
    table = {r: {m: summarise(np.concatenate(v)) for m, v in s.items()} for r, s in scores.items()}
    # above Input-Copy or not: per sample, since both rows' spread over the samples is ~0.3
    paired = {m: paired_difference(np.concatenate(scores["CarFormer"][m]), np.concatenate(scores["Input-Copy"][m]))
              for m in ("fg_ari", "miou")}
    return {"checkpoint": str(checkpoint), "split": fs.split, "horizon": fs.sc.forecast, "samples": int(len(fs.pick)),
            "resolution": fs.savi.config.resolution, "forecast": forecast_kind(policy.model.config), "rows": table,
            "vs_input_copy": paired, "overlays": overlays}


def forecast_kind(cfg: CarFormerConfig) -> str:
    """What a slots model's forecast is, in words, from its CarFormerConfig."""
    if not cfg.forecast_residual:
        return "the slots predicted whole"
    change = "of its place (centroid and spread), its vector kept" if cfg.forecast_place_only else ""
    return f"each slot as at t plus a learned change {change}".rstrip()


def overlay_png(overlays: list[np.ndarray], path: Path, size: int = 192) -> Path:
    """The paper's R/G/B overlay: red the true vehicles at t + f, green SAVi's reconstruction of
    that frame, blue CarFormer's forecast; white where all three agree."""
    import cv2

    tiles = [cv2.resize((o * 255).astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST) for o in overlays]
    return grid_png(tiles, path, columns=4)


def markdown(result: dict, command: str = "") -> str:
    f = result["horizon"]
    lines = [f"# Forecasting: t+{f}", "", f"{result['samples']} samples of the {result['split']} split, "
             f"SAVi at {result['resolution']} px; checkpoint `{result['checkpoint']}`."]
    if "forecast" in result:  # results written before it say nothing of it
        lines += [f"The forecast: {result['forecast']}."]
    lines += [""]
    if command:
        lines += ["Reproduce with:", "", f"    {command}", ""]
    lines += [f"| | FG-ARI t+{f} | mIoU t+{f} |", "|---|---|---|"]
    for row, m in result["rows"].items():
        lines.append(f"| {row} | {m['fg_ari']['mean']:.3f} | {m['miou']['mean']:.3f} |")
    if "vs_input_copy" in result:
        lines += ["", "CarFormer − Input-Copy, paired over the same samples (± standard error): " + ", ".join(
            f"{name} {result['vs_input_copy'][m]['mean']:+.3f} ± {result['vs_input_copy'][m]['se']:.3f}"
            for m, name in (("fg_ari", "FG-ARI"), ("miou", "mIoU")))]
    lines += ["", "Paper (CARLA, SAVi-30-light): t+1 0.795 / 0.702 (Input-Copy 0.641 / 0.561), "
              "t+4 0.540 / 0.454 (0.412 / 0.375); SAVi 0.924 / 0.874."]
    return "\n".join(lines) + "\n"
