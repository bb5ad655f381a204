"""Drive a trained CarFormer through the Gymnasium env on `sumo-smoke` and print its DS.

Every (run, route) of the benchmark is one episode, as `bevkit eval drive` runs them; the
policy reads the env's frame (`env.unwrapped.frame`) and answers waypoints, the action. The
DS is the mean over runs of each run's mean over routes, as eval drive reports it.

    python examples/gym_drive.py data/quickstart --checkpoint data/quickstart/carformer/attributes-quickstart/best.pt
    python examples/gym_drive.py data/quickstart --policy constant-velocity
"""
import argparse

import gymnasium as gym
import numpy as np
import torch

import bevkit.envs  # noqa: F401  (registers the bevkit/... ids)
from bevkit.agent.policies import make_policy

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("dataset", help="the dataset the checkpoint was trained on")
parser.add_argument("--checkpoint", help="a CarFormer checkpoint (best.pt): the carformer policy")
parser.add_argument("--policy", default="carformer", help="or constant-velocity, expert-waypoints")
parser.add_argument("--runs", type=int, default=1, help="repetitions of every route (eval drive's --runs)")
args = parser.parse_args()
if args.policy == "carformer" and not args.checkpoint:
    parser.error("the carformer policy needs --checkpoint")
torch.set_num_threads(1)  # batch-1 inference: one thread is fastest (eval drive's default too)

options = dict(dataset=args.dataset, checkpoint=args.checkpoint) if args.policy == "carformer" else {}
policy = make_policy(args.policy, **options)
env = gym.make("bevkit/sumo-smoke-v0", dataset=args.dataset)
runs = []
for run in range(args.runs):
    scores = []
    for route in range(len(env.unwrapped.routes)):
        env.reset(options={"route": route, "run": run})
        policy.reset(env.unwrapped.episode)
        done = False
        while not done:
            _obs, _reward, terminated, truncated, info = env.step(policy.act(env.unwrapped.frame))
            done = terminated or truncated
        print(f"{env.unwrapped.episode.episode} {info['termination']}: DS {info['DS']:.3f} RC {info['RC']:.3f} "
              f"IS {info['IS']:.4f}")
        scores.append(info["DS"])
    runs.append(float(np.mean(scores)))
env.close()
print(f"DS {float(np.mean(runs))}")  # in full: the figure eval drive writes
