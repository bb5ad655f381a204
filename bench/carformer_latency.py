"""Batch-1 inference latency of CarFormer, in the layout of the paper's timing table
(supplement, "Inference Time and Number of Parameters").

Rows per model size (cpu-reference, paper): object attributes, VQ-VAE codes, K slots with SAVi
and without (slots given): 7 / 14 / 30 slots of SAVi-K-light at 192 px beside the paper's sizes,
7 / 14 / 18 of the cpu-reference pipeline's `cpu-colour` SAVi (32 px) beside its sizes. With
SAVi, each step is what the closed-loop agent runs: `LiveSlotEncoder.encode` (one new frame
through the encoder, the 2-frame clip with the previous frame's kept features through slot
attention) on 192 px frames of vehicles drifting across the image, then `Policy.predict` (GRU head) on a batch of one; random weights
(timing only). Reported: median over --runs after --warmup calls, as wall time and as this
process's CPU time (CPU time is what a shared machine's load does not inflate), the step's
GFLOP (torch's FLOP counter: convolutions, matmuls, attention) and the GFLOP per CPU-second
reached, and whether --threads cores at that rate give 40 steps/s (the paper's 14 ms per step is
about 70), or the GFLOP/s it would need.
#Params: all (trainable in parentheses: SAVi / the VQ-VAE are frozen).

With --dataset and --run, also the agent step of that trained run exactly as `bevkit eval
timing` measures it: the dataset's own rasteriser on a recorded test episode + its SAVi (the
one its slots store was extracted with) + the run's CarFormer.

    python bench/carformer_latency.py [--runs 50] [--threads 1] [--sizes cpu-reference,paper]
    python bench/carformer_latency.py --dataset DATASET --run NAME [--sizes paper]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import asdict

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from bevkit.agent.savi import LiveSlotEncoder
from bevkit.carformer.infer import Policy
from bevkit.carformer.model import CarFormer, CarFormerConfig
from bevkit.carformer.config import PRESETS
from bevkit.data.carformer import SampleConfig
from bevkit.raster.instances import PALETTE_WITH_BG
from bevkit.tokenize.kmeans import AxisBins, Tokenizer, TokenizerSet

SIZE_KEYS = ("n_layer", "n_head", "n_embd", "n_inner")
# the SAVi beside each CarFormer size and its slot counts: the paper's SAVi-K-light at 192 px;
# the cpu-reference pipeline's colour-bound SAVi at 32 px (18 slots there)
SAVI_OF = {"cpu-reference": ("cpu-colour", (7, 14, 18)), "paper": ("light", (7, 14, 30))}


def tokenizers() -> TokenizerSet:
    """Paper bin counts (supplement): speed 14, light 2, waypoints 24 x 2, target point 16 x 2."""
    axes = lambda k, lo, hi: AxisBins(np.linspace(lo, hi, k))  # noqa: E731
    toks = {"speed": Tokenizer("speed", [axes(14, 0, 14)]), "light": Tokenizer("light", [AxisBins([0.0, 1.0])]),
            "waypoints": Tokenizer("waypoints", [axes(24, 0, 28), axes(24, -15, 15)]),
            "target_point": Tokenizer("target_point", [axes(16, -5, 32), axes(16, -30, 28)])}
    return TokenizerSet(toks, {"dataset": "bench"}, {})


def policy(size: str, rep: str, num_objects: int, scene_dim: int) -> Policy:
    cfg = CarFormerConfig(representation=rep, num_objects=num_objects, scene_dim=scene_dim, dropout=0.0,
                          **{k: PRESETS[size][k] for k in SIZE_KEYS})
    ckpt = {"sample_config": asdict(SampleConfig(representation=rep)), "tokenizers": tokenizers().to_json()}
    return Policy(CarFormer(cfg).eval().requires_grad_(False), ckpt, torch.device("cpu"))


def inputs(rep: str, num_objects: int, scene_dim: int) -> dict[str, torch.Tensor]:
    b = {"target_point": torch.randint(0, 16, (1, 1, 2)), "target_point_xy": torch.randn(1, 1, 2) * 10,
         "light": torch.zeros(1, 1, dtype=torch.long), "speed": torch.randint(0, 14, (1, 1)),
         "speed_value": torch.rand(1, 1) * 10, "route": torch.randn(1, 1, 2, 6)}
    if rep == "bev":
        b["scene"] = (torch.rand(1, 1, 8, 192, 192) > 0.9).to(torch.uint8)
    else:
        b["scene"] = torch.randn(1, 1, num_objects, scene_dim).half()  # slots are stored fp16
    if rep == "attributes":
        b["scene_mask"] = torch.ones(1, 1, num_objects, dtype=torch.bool)
    return b


def timed(fn, runs: int, warmup: int) -> tuple[float, float, float]:
    """-> (median wall ms, median CPU ms, GFLOP of one call) of fn()."""
    for _ in range(warmup):
        fn()
    with FlopCounterMode(display=False) as flops:
        fn()
    wall, cpu = [], []
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu), flops.get_total_flops() / 1e9


def drifting_frames(n: int, size: int = 192, vehicles: int = 12) -> np.ndarray:
    """(n, size, size) uint8 palette indices: vehicles of 9 x 20 px moving down the frame."""
    rng = np.random.default_rng(0)
    out = np.zeros((n, size, size), np.uint8)
    for k in range(vehicles):
        x, y, c = rng.integers(10, size - 30), rng.integers(10, size - 30), 1 + k % 14
        for t in range(n):
            out[t, y + t % 8:y + t % 8 + 20, x:x + 9] = c
    return out


def params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def rows_for(size: str, runs: int, warmup: int) -> list[tuple[str, float, float, float, str]]:
    from bevkit.slots.model import SAVi, preset as savi_preset
    from bevkit.vqvae import VQVAE, preset as vq_preset

    rows = []
    p = policy(size, "attributes", 16, 6)
    b = inputs("attributes", 16, 6)
    n = params(p.model)
    rows.append(("Obj. Attributes", *timed(lambda: p.predict(b), runs, warmup), f"{n / 1e6:.1f}M"))

    vq = VQVAE(vq_preset("paper" if size == "paper" else "cpu")).eval().requires_grad_(False)
    p = policy(size, "bev", vq.config.grid ** 2, vq.config.codebook_size)
    p.vqvae = vq  # Policy encodes the BEV with it, as load_policy would set up
    b = inputs("bev", 0, 0)
    n = params(p.model)
    rows.append(("VQ-VAE", *timed(lambda: p.predict(b), runs, warmup),
                 f"{(n + params(vq)) / 1e6:.1f}M ({n / 1e6:.1f}M)"))

    slot_rows, plain_rows = [], []
    name, counts = SAVI_OF[size]
    for k in counts:
        savi = SAVi(savi_preset(name, num_slots=k)).eval().requires_grad_(False)  # (the FLOP counter's hooks)
        d = savi.config.slot_dim  # the slot vector as stored and read (with its place numbers)
        p = policy(size, "slots", k, d)
        b = inputs("slots", k, d)
        encoder = LiveSlotEncoder(savi, PALETTE_WITH_BG, 192)
        images = iter(np.tile(drifting_frames(16), (1 + (runs + warmup + 1) // 16, 1, 1)))
        n, ns = params(p.model), params(savi)

        @torch.inference_mode()
        def with_savi():
            slots = encoder.encode(next(images))  # (K, D) float16, as the agent's step
            return p.predict({**b, "scene": torch.from_numpy(slots)[None, None]})

        label = f"{k} Slots"
        count = f"{(n + ns) / 1e6:.1f}M ({n / 1e6:.1f}M)"
        slot_rows.append((label, *timed(with_savi, runs, warmup), count))
        plain_rows.append((f"{label} w/o SAVi", *timed(lambda: p.predict(b), runs, warmup), count))
    return rows + slot_rows + plain_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (batch 1: 1 is usually best)")
    ap.add_argument("--sizes", default="cpu-reference,paper")
    ap.add_argument("--dataset", help="a dataset with a trained run (--run) to time the agent step of")
    ap.add_argument("--run", help="the CarFormer run under DATASET/carformer/")
    a = ap.parse_args()
    if bool(a.dataset) != bool(a.run):
        ap.error("--dataset and --run go together")
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {a.threads} thread(s), {os.cpu_count()} CPUs, load average {load:.1f}; "
          f"batch 1, GRU head, median of {a.runs} runs")
    for size in a.sizes.split(","):
        cfg = PRESETS[size]
        print(f"\n### CarFormer {size} (H {cfg['n_embd']}, {cfg['n_layer']} layers, {cfg['n_head']} heads, "
              f"MLP {cfg['n_inner']})\n")
        print(f"| Model | Time (ms) | CPU time (ms) | GFLOP | GFLOP per CPU-s | 40 steps/s on {a.threads} core(s) "
              f"| #Params |")
        print("|---|---:|---:|---:|---:|---:|---|")
        for label, wall, cpu, gflop, count in rows_for(size, a.runs, a.warmup):
            rate = gflop / (cpu / 1e3) if cpu > 0 else float("nan")  # per core
            # 40 steps/s leaves 25 ms of wall time a step: 25 ms of CPU time on each thread
            fits = "yes" if cpu <= 25.0 * a.threads else \
                f"needs {gflop * 40:.0f} GFLOP/s, these give {rate * a.threads:.0f}"
            print(f"| {label} | {wall:.2f} | {cpu:.2f} | {gflop:.2f} | {rate:.0f} | {fits} | {count} |")
    if a.dataset:
        from bevkit.eval.timing import measure
        from bevkit.stores.dataset import Dataset

        r = measure(a.dataset, Dataset(a.dataset).carformer_checkpoint(a.run), threads=a.threads)
        print(f"\n### Agent step of {a.run} ({a.dataset}): rasterise {r.get('rasterise_ms', 0):.2f} + SAVi "
              f"{r.get('savi_ms', 0):.2f} + CarFormer {r['carformer_ms']:.2f} = {r['total_ms']:.2f} ms "
              f"({r['fps']:.0f} steps/s; wall time, medians of {r['frames']} recorded frames)")

if __name__ == "__main__":
    main()
