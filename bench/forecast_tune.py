"""A pipeline's `[train.forecast_tune]` with other settings, trained as a run of its own beside
the pipeline's (`DATASET/carformer/NAME`), for `bevkit eval forecast` and `bench/forecast_parts.py`:

    python bench/forecast_tune.py pipelines/cpu-reference.toml f1-kin base=kinematic
    python bench/forecast_tune.py pipelines/cpu-reference.toml f1-kin-zero base=kinematic --zero-head
    python bench/forecast_tune.py pipelines/cpu-reference.toml f1-place-s1 place_only=true --seed 1

KEY=VALUE pairs override the tune's fields (horizon, decoded, forecast_weight, epochs, lr,
warmup_epochs, base, place_only, decoded_pixels), each VALUE read as a TOML value (a bare
word as a string). `--zero-head` starts the forecast head's last layer at zero, so that the
forecast starts as its base (Input-Copy, or each slot moved at its velocity) instead of from
the driving run's t + 4 change. The pipeline's first slots run is the one fine-tuned. With the
pipeline's own run name and no overrides it is the pipeline's run; `--force` trains it again
(after a change of the code the manifest's parameters do not see).
"""
import argparse
import dataclasses
import tempfile
import tomllib
from dataclasses import replace
from pathlib import Path

import torch

from bevkit.carformer.train import train
from bevkit.pipeline import load_pipeline


def _value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pipeline", type=Path)
    ap.add_argument("name", help="the run's name: DATASET/carformer/NAME")
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    ap.add_argument("--zero-head", action="store_true")
    ap.add_argument("--threads", type=int, default=None, help="torch threads [default: torch's]")
    ap.add_argument("--seed", type=int, default=None, help="the fine-tune's seed [default: the run's]")
    ap.add_argument("--force", action="store_true", help="train from scratch over a run of that name")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    p = load_pipeline(args.pipeline)
    st = p.stage("train").config
    if st.forecast_tune is None:
        raise SystemExit(f"{args.pipeline} has no [train.forecast_tune]")
    keys = [f.name for f in dataclasses.fields(st.forecast_tune)]
    over = {}
    for kv in args.overrides:
        k, _, v = kv.partition("=")
        if k not in keys:
            raise SystemExit(f"unknown key {k!r}: one of {', '.join(keys)}")
        over[k] = _value(v)
    st = replace(st, forecast_tune=replace(st.forecast_tune, **over))  # validated as a pipeline's are
    (_, cfg, base), *_ = st.tune_runs(p.dataset)
    if args.seed is not None:
        cfg = replace(cfg, seed=args.seed)
    print(f"{args.name}: {st.forecast_tune}, from {base}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        if args.zero_head:
            ck = torch.load(cfg.init, map_location="cpu", weights_only=True)
            for k in ("forecast_head.1.weight", "forecast_head.1.bias"):
                ck["state_dict"][k] = torch.zeros_like(ck["state_dict"][k])
            torch.save(ck, Path(tmp) / "init.pt")
            cfg = replace(cfg, init=str(Path(tmp) / "init.pt"))
        train(p.dataset, cfg, name=args.name, force=args.force, progress=False, log=print)


if __name__ == "__main__":
    main()
