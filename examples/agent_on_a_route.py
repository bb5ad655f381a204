"""Drive a trained CarFormer over one route of the `sumo-smoke` benchmark, closed loop, and score it.

Shows the Python side of `bevkit eval drive`: a `DriveConfig` names the policy and checkpoint,
the benchmark plans its routes and gives each (route, run) its traffic seed, and `drive_task`
runs one episode exactly as an evaluation worker does (the checkpoint loaded into a
`CarFormerPolicy`, an `AgentDriver` feeding its waypoints to the controller, the shared
`run_episode` loop and `DrivingScorer`). Nothing is written to the dataset.

    bevkit run pipelines/quickstart.toml        # builds data/quickstart and its checkpoints once
    python examples/agent_on_a_route.py         # the attributes model on route smoke-a
    python examples/agent_on_a_route.py --checkpoint data/quickstart/carformer/slots-quickstart/best.pt

A slots checkpoint also needs the frozen SAVi that extracted the dataset's slots: it is found
under DATASET/savi/ by hash (`--savi PATH` overrides it).
"""
import argparse
from pathlib import Path

import torch

from bevkit.backends import make_backend
from bevkit.eval.benchmarks import get_benchmark
from bevkit.eval.drive import DriveConfig, DriveTask, drive_task

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--dataset", default="data/quickstart", help="the dataset the checkpoint was trained on")
parser.add_argument("--checkpoint", help="default: DATASET/carformer/attributes-quickstart/best.pt")
parser.add_argument("--savi", help="SAVi checkpoint for a slots model (default: found under DATASET/savi/)")
parser.add_argument("--route", default="smoke-a", help="a route id of the benchmark")
parser.add_argument("--run", type=int, default=0, help="which run's traffic seed")
args = parser.parse_args()
torch.set_num_threads(1)  # batch-1 inference: one thread is fastest (DriveConfig.threads says the same)

checkpoint = args.checkpoint or str(Path(args.dataset) / "carformer" / "attributes-quickstart" / "best.pt")
cfg = DriveConfig(policy="carformer", checkpoint=checkpoint, savi=args.savi, benchmark="sumo-smoke", runs=1)
bench = get_benchmark(cfg.benchmark)

# Plan the one route (deterministic: the same edges on every machine) and its traffic seed.
route = next((r for r in bench.routes if r.route_id == args.route), None)
if route is None:
    parser.error(f"{bench.name} has routes {', '.join(r.route_id for r in bench.routes)}")
spec = route.plan(make_backend(bench.backend, **bench.backend_options()))
seed = bench.traffic_seed(spec.route_id, args.run)
print(f"{bench.name} / {spec.route_id}: {spec.town}, {spec.length:.0f} m, run {args.run} (traffic seed {seed})")

# One closed-loop episode through the evaluation harness; a failure comes back as a row too.
row = drive_task(DriveTask(args.dataset, cfg, bench.name, spec.to_dict(), args.run, seed, threads=cfg.threads))
if row["status"] != "ok":
    raise SystemExit(f"episode failed: {row['error']}\n{row['traceback']}")

print(f"{cfg.variant()}: {row['termination']} after {row['sim_time']:.1f} s, {row['distance_driven']:.0f} m")
print(f"  DS {row['driving_score']:.1f}   RC {row['route_completion']:.1f}   IS {row['infraction_score']:.3f}")
print("  infractions:", ", ".join(f"{k} {v}" for k, v in row["counts"].items()))
print(f"  policy steps {row['policy_steps']} ({row['policy_ms_per_step']:.1f} ms each), creeps {row['creeps']}, "
      f"wall {row['wall_time']:.1f} s")
