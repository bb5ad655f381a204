"""`bevkit eval timing`: per-step latency of what the closed-loop agent runs, and parameter counts
(the paper's Table "Inference time"), measured on recorded frames through the agent's own parts:

    rasterise  the per-frame rasteriser (`FrameRasterizer`, via the rasterize stage's episode loop)
    SAVi       `LiveSlotEncoder.encode`: one frame with its 2-frame context, batch 1 (slots only)
    CarFormer  `Policy.predict` on one sample (batch 1), GRU head (and LM decoding on request)

Medians over `frames` consecutive frames of one test episode, after a warm-up. On a CUDA
`device` SAVi and CarFormer run there (the rasteriser stays on the CPU, as in closed loop).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from bevkit.agent.carformer import CarFormerPolicy
from bevkit.carformer.infer import load_policy
from bevkit.data.carformer import CarFormerDataset
from bevkit.raster.render import EpisodeRasterizer, colour_seed, episode_tables, map_raster_for


def _median_ms(fn, items, warmup: int = 3, sync=lambda: None) -> float:
    """`sync` waits for the device's queued work: CUDA kernels return before they finish, so
    the clock starts on an idle GPU and stops once this call's kernels are done."""
    for it in items[:warmup]:
        fn(it)
    times = []
    for it in items:
        sync()
        t0 = time.perf_counter()
        fn(it)
        sync()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def measure(root: Path, checkpoint: Path, savi: Path | None = None, frames: int = 40, lm: bool = False,
            threads: int | None = 1, device: str = "cpu") -> dict:
    if threads:
        torch.set_num_threads(threads)
    root = Path(root)
    policy = load_policy(checkpoint, device=device)
    agent = CarFormerPolicy(root, checkpoint, policy=policy, savi=savi, device=device)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    split = "test"
    ds = CarFormerDataset(root, split, policy.sample_config, tokenizers=policy.tokenizers)
    if len(ds) == 0:
        split = "val"
        ds = CarFormerDataset(root, split, policy.sample_config, tokenizers=policy.tokenizers)
    n = min(frames, len(ds))
    samples = [ds.__getitems__([i]) for i in range(n)]
    row = {"run": Path(checkpoint).parent.name, "representation": policy.representation,
           "context": policy.sample_config.context,
           "carformer_parameters": policy.model.num_parameters(), "frames": n, "split": split,
           "threads": torch.get_num_threads()}
    row["carformer_ms"] = _median_ms(lambda b: policy.predict(b), samples, sync=sync)
    if lm:
        row["carformer_lm_ms"] = _median_ms(lambda b: policy.predict(b, mode="lm"), samples, sync=sync)
    episode = ds.episodes[0]
    if agent.raster_config is not None:  # slots / bev: the agent rasterises every policy step
        cfg = agent.raster_config
        tables, town = episode_tables(root, episode)
        rasterizer = EpisodeRasterizer(cfg, map_raster_for(root, town, cfg))
        count = tables[0].num_rows
        t0 = time.perf_counter()
        raster = rasterizer.run(*tables, episode_seed=colour_seed(cfg, episode))
        row["rasterise_ms"] = 1000.0 * (time.perf_counter() - t0) / max(count, 1)
        if agent.slots is not None:
            enc = agent.slots
            enc.reset()
            images = list(raster.savi[:n])
            row["savi_ms"] = _median_ms(enc.encode, images, sync=sync)
            row["savi_parameters"] = sum(p.numel() for p in enc.model.parameters())
            row["savi_resolution"] = enc.model.config.resolution
            row["slots"] = enc.model.config.num_slots
    row["total_ms"] = row["carformer_ms"] + row.get("rasterise_ms", 0.0) + row.get("savi_ms", 0.0)
    row["fps"] = 1000.0 / row["total_ms"]
    return row


def markdown(rows: list[dict], command: str = "") -> str:
    lines = ["# Inference time per policy step (batch 1, this machine's CPU)", ""]
    if command:
        lines += ["Reproduce with:", "", f"    {command}", ""]
    lines += ["| model | params (M) | rasterise [ms] | SAVi [ms] | CarFormer [ms] | total [ms] | FPS |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        # several runs of one representation get a row each: name them (rows recorded before lack it)
        name = (f"{r['run']}: " if "run" in r else "") + r["representation"] + \
            (f" ({r['slots']} slots, SAVi {r['savi_resolution']} px)" if "slots" in r else "")
        params = r["carformer_parameters"] + r.get("savi_parameters", 0)
        f = lambda k: f"{r[k]:.1f}" if k in r else "-"  # noqa: E731
        lines.append(f"| {name} | {params / 1e6:.2f} ({r['carformer_parameters'] / 1e6:.2f}) | {f('rasterise_ms')} | "
                     f"{f('savi_ms')} | {f('carformer_ms')} | {r['total_ms']:.1f} | {r['fps']:.0f} |")
    lines += ["", "params: all (trainable CarFormer in parentheses; SAVi is frozen). Paper (i9-10900K + RTX 3090): "
              "every variant above 60 FPS, about half the time in slot extraction."]
    return "\n".join(lines) + "\n"
