"""`bevkit eval forecast`: CarFormer as a world model (paper Table "Forecasting Results").

The forecasting head's slots for t + f are decoded by the frozen SAVi decoder; the argmax of
the alpha masks gives per-pixel slot ids, scored against the ground-truth instance ids of
frame t + f with FG-ARI and Hungarian mIoU (`bevkit.metrics.objects`). Two reference rows
come from the same samples: Input-Copy (the slots of t decoded, as if nothing moved) and SAVi
on the true frame t + f (the upper bound: it sees the frame being predicted).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from bevkit.stores.schema import SchemaError

ROWS = ("CarFormer", "Input-Copy", "SAVi (true frame)")


def savi_for(root: Path, slots_name: str, savi: Path | None = None):
    """The frozen SAVi the slots store was extracted with (found by hash, or checked if given)."""
    from bevkit.agent.savi import check_savi_checkpoint, find_savi_checkpoint
    from bevkit.slots.model import load_checkpoint

    if savi is None:
        path, _ = find_savi_checkpoint(root, slots_name)
    else:
        path = Path(savi)
        check_savi_checkpoint(root, path, slots_name)
    return load_checkpoint(path)[0].eval()


def _truth(store, ds, rows: np.ndarray, resolution: int) -> np.ndarray:
    """Instance ids (B, h, w) of global dataset rows at the SAVi resolution (nearest, as in
    training), read with one store access per episode of the batch."""
    ep = np.searchsorted(ds.offsets, rows, side="right") - 1
    out = np.zeros((len(rows), resolution, resolution), np.uint8)
    for e in np.unique(ep):
        sel = np.flatnonzero(ep == e)
        ins = store.read(ds.episodes[e], rows[sel] - ds.offsets[e], ("instances",))["instances"]
        s = ins.shape[-1] // resolution
        out[sel] = ins[:, s // 2::s, s // 2::s]
    return out


@torch.inference_mode()
def evaluate_forecast(root: Path, checkpoint: Path, savi: Path | None = None, split: str = "test",
                      samples: int = 256, batch: int = 32, keep_overlays: int = 0, policy=None) -> dict:
    """FG-ARI / mIoU of the three rows at the checkpoint's horizon f on `samples` evenly spread
    samples of `split` (val when a tiny dataset has no test routes). `policy`: the checkpoint
    already loaded (`load_policy`), if the caller has it."""
    from bevkit.carformer.infer import load_policy
    from bevkit.data.carformer import CarFormerDataset
    from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, miou_batch, summarise
    from bevkit.raster.store import BEVStore

    root = Path(root)
    policy = policy or load_policy(checkpoint)
    sc = policy.sample_config
    if sc.representation != "slots" or sc.forecast < 1:
        raise SchemaError(f"{checkpoint}: forecasting is evaluated on slots models trained with a forecast horizon "
                          f"(this one: {sc.representation}, forecast {sc.forecast})")
    model = savi_for(root, sc.slots_name, savi)
    try:
        ds = CarFormerDataset(root, split, sc, tokenizers=policy.tokenizers)
        if len(ds) == 0:
            raise SchemaError("empty")
    except SchemaError:
        if split != "test":
            raise
        split = "val"
        ds = CarFormerDataset(root, split, sc, tokenizers=policy.tokenizers)
    store = BEVStore(root, sc.bev_name)
    pick = np.unique(np.linspace(0, len(ds) - 1, min(samples, len(ds))).round().astype(int))
    scores = {r: {"fg_ari": [], "miou": []} for r in ROWS}
    overlays = []
    for i in range(0, len(pick), batch):
        idx = pick[i:i + batch]
        b = ds.__getitems__(idx)
        pred = policy.model(policy._inputs(b), heads=("forecast",))["forecast"][:, -1].float().cpu()  # (B, K, D)
        slots = {"CarFormer": pred, "Input-Copy": b["scene"][:, -1].float(),
                 "SAVi (true frame)": b["scene_future"][:, -1].float()}
        gt = _truth(store, ds, ds.index[idx] + sc.forecast, model.config.resolution)
        recons = {}
        for row, z in slots.items():
            recon, _, masks = model.decode(z)
            ids = masks_to_ids(masks)  # (B, h, w)
            scores[row]["fg_ari"].append(fg_ari_batch(gt, ids))
            scores[row]["miou"].append(miou_batch(gt, ids))
            recons[row] = recon.sum(dim=1).numpy() > 0.3  # (B, h, w) where something was drawn
        for j in range(min(len(idx), keep_overlays - len(overlays))):
            overlays.append(np.stack([gt[j] > 0, recons["SAVi (true frame)"][j], recons["CarFormer"][j]], axis=-1))
    table = {r: {m: summarise(np.concatenate(v)) for m, v in s.items()} for r, s in scores.items()}
    return {"checkpoint": str(checkpoint), "split": split, "horizon": sc.forecast, "samples": int(len(pick)),
            "resolution": model.config.resolution, "rows": table, "overlays": overlays}


def overlay_png(overlays: list[np.ndarray], path: Path, size: int = 192) -> Path:
    """The paper's R/G/B overlay: red the true vehicles at t + f, green SAVi's reconstruction of
    that frame, blue CarFormer's forecast; white where all three agree."""
    import cv2

    from bevkit.viz import grid_png
    tiles = [cv2.resize((o * 255).astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST) for o in overlays]
    return grid_png(tiles, path, columns=4)


def markdown(result: dict, command: str = "") -> str:
    f = result["horizon"]
    lines = [f"# Forecasting: t+{f}", "", f"{result['samples']} samples of the {result['split']} split, "
             f"SAVi at {result['resolution']} px; checkpoint `{result['checkpoint']}`.", ""]
    if command:
        lines += ["Reproduce with:", "", f"    {command}", ""]
    lines += [f"| | FG-ARI t+{f} | mIoU t+{f} |", "|---|---|---|"]
    for row, m in result["rows"].items():
        lines.append(f"| {row} | {m['fg_ari']['mean']:.3f} | {m['miou']['mean']:.3f} |")
    lines += ["", "Paper (CARLA, SAVi-30-light): t+1 0.795 / 0.702 (Input-Copy 0.641 / 0.561), "
              "t+4 0.540 / 0.454 (0.412 / 0.375); SAVi 0.924 / 0.874."]
    return "\n".join(lines) + "\n"
