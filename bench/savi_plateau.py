"""Does a SAVi recipe leave the all-black plateau? Trains SAVi variants of the `cpu` preset
on the very same batches and prints validation FG-ARI and loss every --every steps.

    python bench/savi_plateau.py data/cpu-ref --steps 1000

Variants: `plain` (absolute decoder grid, learned initial slots: the preset before
slot_position), `position` (slot_position, learned initial slots) and `position-gaussian`
(the preset now), and `stride1` / `stride1-iter3` (the preset with a stride-1 encoder, and 3
slot-attention rounds). The `foreground*` variants have slot attention read only the cells of
non-black patches (`SAViConfig.attend_foreground`, the `cpu-fg` preset), alone or with another
change; `-learned` has learned initial slots, `-nopos` no position embedding in the encoder,
`-pointwise` 1 x 1 convs at full resolution (`foreground-learned-nopos-pointwise-empty` is the
`cpu-colour` preset); `pixel*` decode every slot at full resolution with 1 x 1 convs. `--fg-weight` weighs
the vehicle pixels in the loss. Each variant gets one thread; run it on an otherwise idle machine.
"""
import argparse
import json
import time
from dataclasses import replace

import numpy as np
import torch

from bevkit.slots.data import FrameBank
from bevkit.slots.model import SAVi, preset
from bevkit.slots.train import SlotTrainConfig, evaluate_model, train_step

POINTWISE = dict(enc_kernel=1, enc_strides=(1, 1, 1, 1))  # 1 x 1 convs at full resolution: one input per pixel
COLOUR = dict(attend_foreground=True, encoder_position=False, **POINTWISE)  # inputs that differ by colour only

VARIANTS = {
    "plain": dict(slot_position=False, slot_init="learned"),
    "position": dict(slot_position=True, slot_init="learned"),
    "position-gaussian": dict(slot_position=True, slot_init="gaussian"),
    # the preset with a full-resolution (32 x 32) encoder map: a car covers ~7 cells, not ~2
    "stride1": dict(slot_position=True, slot_init="gaussian", enc_strides=(1, 1, 1, 1)),
    "stride1-iter3": dict(slot_position=True, slot_init="gaussian", enc_strides=(1, 1, 1, 1), iterations=3),
    # slot attention reads only the cells of non-black patches (SAViConfig.attend_foreground)
    "foreground": dict(attend_foreground=True),
    "foreground-stride1": dict(attend_foreground=True, enc_strides=(1, 1, 1, 1), enc_kernel=3),
    "foreground-bilevel": dict(attend_foreground=True, slot_init="learned", bilevel=True),
    "foreground-iter3": dict(attend_foreground=True, iterations=3),
    "foreground-share": dict(attend_foreground=True, slot_share=True),
    # 1 x 1 convs at full resolution: each slot-attention input is one pixel's colour and position,
    # so two touching vehicles of different colours never share an input's receptive field
    "foreground-pointwise": dict(attend_foreground=True, **POINTWISE),
    # the decoder's grid at 16 x 16 (2 px per cell, a car about 2 x 1 cells) instead of 8 x 8
    "foreground-b16": dict(attend_foreground=True, dec_broadcast=16, dec_channels=(16, 8), dec_strides=(2, 1)),
    # four learned position-free inputs for the slots left over once every vehicle has one
    "foreground-empty": dict(attend_foreground=True, empty_inputs=4),
    # fewer slots: fewer left over to split a vehicle, but a crowded frame must merge some
    "foreground-k7": dict(attend_foreground=True, num_slots=7),
    "foreground-k10": dict(attend_foreground=True, num_slots=10),
    # learned (K, D) initial slots: a slot may specialise to one palette colour, and on these
    # images each colour is one vehicle of the frame
    "foreground-learned": dict(attend_foreground=True, slot_init="learned"),
    "foreground-learned-pointwise": dict(attend_foreground=True, slot_init="learned", **POINTWISE),
    "foreground-learned-iter3": dict(attend_foreground=True, slot_init="learned", iterations=3),
    # no position embedding in the encoder: slot attention tells the cells apart by colour only
    "foreground-nopos": dict(attend_foreground=True, encoder_position=False),
    "foreground-nopos-pointwise": dict(COLOUR),
    "foreground-learned-nopos-pointwise": dict(COLOUR, slot_init="learned"),
    # and learned position-free inputs, which a slot whose colour is not in the frame takes
    # instead of copying a vehicle another slot holds
    "foreground-nopos-pointwise-empty": dict(COLOUR, empty_inputs=4),
    "foreground-nopos-pointwise-empty-share": dict(COLOUR, empty_inputs=4, slot_share=True),
    "foreground-learned-nopos-pointwise-empty": dict(COLOUR, empty_inputs=4, slot_init="learned"),  # cpu-colour
    # cpu-colour whose slots also carry the share of the inputs they won: tells CarFormer which
    # slots hold a vehicle (a slot whose colour is absent still has a centroid somewhere)
    "foreground-learned-nopos-pointwise-empty-share": dict(COLOUR, empty_inputs=4, slot_init="learned",
                                                           slot_share=True),
    # sharper competition between slots (logits x 4)
    "foreground-sharp": dict(attend_foreground=True, attention_temperature=0.25),
    "foreground-empty-sharp": dict(attend_foreground=True, empty_inputs=4, attention_temperature=0.25),
    # a per-pixel decoder: each slot broadcast to the full 32 x 32 grid (relative to its own
    # centroid and spread) and read out by 1 x 1 convs, so a mask edge can fall on any pixel
    # rather than being interpolated from an 8 x 8 grid in which a car is one cell
    "pixel": dict(dec_broadcast=32, dec_channels=(64, 64), dec_kernel=1, dec_strides=(1, 1)),
    "pixel-stride1": dict(dec_broadcast=32, dec_channels=(64, 64), dec_kernel=1, dec_strides=(1, 1),
                          enc_strides=(1, 1, 1, 1), enc_kernel=3),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--fg-weight", type=float, default=1.0, help="weight of the non-black pixels in the loss")
    ap.add_argument("--resolution", type=int, help="input size [px] (default: the preset's 32); the decoder grid scales")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = SlotTrainConfig(preset="cpu", steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup=200,
                          fg_weight=args.fg_weight)
    base = preset("cpu", resolution=args.resolution)
    bank = FrameBank(args.dataset, "train", base.resolution)
    val = FrameBank(args.dataset, "val", base.resolution, with_instances=True)
    print(f"{len(bank)} training frames at {base.resolution} px; vehicles cover "
          f"{(bank.images > 0).mean():.1%} of their pixels", flush=True)
    models, opts = {}, {}
    for name in args.variants:
        torch.manual_seed(0)
        variant = dict(VARIANTS[name])
        if args.resolution and "dec_broadcast" in variant:  # a full grid of its own: scale it with the input
            variant["dec_broadcast"] = variant["dec_broadcast"] * args.resolution // preset("cpu").resolution
        models[name] = SAVi(replace(base, **variant))
        opts[name] = torch.optim.Adam(models[name].parameters(), lr=args.lr)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    spent = dict.fromkeys(models, 0.0)  # [s] training time of each variant
    for step in range(1, args.steps + 1):
        video = bank.sample(rng, args.batch_size)  # one batch for every variant
        row = {"step": step}
        for name, model in models.items():
            t = time.perf_counter()
            loss, _ = train_step(model, opts[name], video, step - 1, cfg)
            spent[name] += time.perf_counter() - t
            row[f"{name} loss"] = round(loss.item(), 5)
        if step % args.every == 0:
            for name, model in models.items():
                row[f"{name} val FG-ARI"] = round(evaluate_model(model, val, 64)["fg_ari"]["mean"], 3)
            row["seconds"] = round(time.perf_counter() - t0)
            row.update({f"{name} s/step": round(spent[name] / step, 3) for name in models})
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
