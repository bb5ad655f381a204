"""Open a bevkit dataset, summarise it, and iterate its CarFormer samples as a torch Dataset.

Shows: the collect summary `bevkit info` prints, the route-level split, building
`CarFormerDataset` for one scene representation (SAVi slots or object attributes), and
wrapping it in a torch DataLoader that fetches whole batches through `__getitems__`.

    bevkit run pipelines/quickstart.toml        # builds data/quickstart once
    python examples/iterate_dataset.py [DATASET] [--representation slots|attributes] [--split train]

A dataset without a slots store (e.g. one never run through `bevkit slots`) works with
`--representation attributes`, which needs only the collected episodes and the tokenizers.
"""
import argparse
from collections import Counter

import torch
from torch.utils.data import DataLoader

from bevkit.data.carformer import CarFormerDataset, SampleConfig
from bevkit.info import dataset_info
from bevkit.stores.dataset import Dataset
from bevkit.tokenize.split import load_split

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("dataset", nargs="?", default="data/quickstart")
parser.add_argument("--representation", choices=("slots", "attributes"), default="slots")
parser.add_argument("--split", choices=("train", "val", "test"), default="train")
parser.add_argument("--batch-size", type=int, default=8)
args = parser.parse_args()
torch.set_num_threads(1)

# 1. What the folder holds: the same lines as `bevkit info DATASET`, then the split by route.
print("\n".join(dataset_info(args.dataset)))
split = load_split(Dataset(args.dataset).split_path)["routes"]  # route id -> train / val / test
per_split = Counter(split[route] for route in Dataset(args.dataset).episode_routes().values())
print("episodes per split:", {s: per_split.get(s, 0) for s in ("train", "val", "test")})

# 2. The model-ready samples: a context window of 1 step (0.5 s), the scene 4 steps ahead as
# the forecast target. Slots are read from DATASET/slots/default (`slots_name`).
config = SampleConfig(representation=args.representation, context=1, forecast=4, slots_name="default")
ds = CarFormerDataset(args.dataset, args.split, config)
print(f"\n{args.split} split, {args.representation}: {len(ds.episodes)} episodes, "
      f"{int(ds.lengths.sum())} frames, {len(ds)} samples")

# 3. A DataLoader as the trainer builds one: `__getitems__` gathers the whole batch at once,
# so collate_fn (CarFormerDataset.collate) passes it through unchanged.
loader = DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=0, collate_fn=ds.collate,
                    generator=torch.Generator().manual_seed(0))
batch = next(iter(loader))
print(f"one batch of {len(batch['speed'])} samples:")
for key, value in batch.items():
    print(f"  {key:18s} {str(tuple(value.shape)):18s} {value.dtype}")
print(f"{len(loader)} batches per epoch")
