"""bevkit.envs: the Gymnasium env over real SUMO and highway-env, checked by Gymnasium's own
env checker, reproducible from its seed, scored as `bevkit eval drive` scores."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import bevkit.envs  # noqa: E402,F401  (registers the ids)
from bevkit.agent.policies import ConstantVelocityPolicy  # noqa: E402
from bevkit.cli import main  # noqa: E402
from bevkit.metrics.driving import PENALTY  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "gym_drive.py"


def test_without_gymnasium_the_import_names_the_extra():
    code = "import sys; sys.modules['gymnasium'] = None; import bevkit.envs"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "ImportError: bevkit.envs needs gymnasium: pip install 'bevkit[gym]'" in out.stderr


def test_every_benchmark_town_kind_and_scenario_has_an_id():
    assert {"bevkit/sumo-smoke-v0", "bevkit/sumo-longest6-v0", "bevkit/sumo-grid-v0", "bevkit/sumo-random-v0",
            "bevkit/highway-merge-v0", "bevkit/highway-intersection-v0", "bevkit/highway-4-v0",
            "bevkit/highway-4-lite-v0"} <= set(bevkit.envs.ENV_IDS)
    assert all(i in gym.registry for i in bevkit.envs.ENV_IDS)


@pytest.mark.parametrize("env_id", ["bevkit/sumo-smoke-v0", "bevkit/highway-merge-v0"])
def test_gymnasium_env_checker_passes(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, render_mode="rgb_array")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        assert [str(w.message) for w in caught] == []  # the checker warns of what it finds doubtful
        obs, info = env.reset(seed=0)
        assert obs in env.observation_space and obs["bev"].shape == (8, 192, 192)
        assert obs["bev"][0].any() and obs["bev"][2].any()  # road and route drawn around the ego
        frame = env.render()
        assert frame.shape == (192, 192, 3) and frame.dtype == np.uint8
    finally:
        env.close()
        env.close()  # a second close is harmless


def test_reset_seed_repeats_the_episode_and_other_seeds_differ():
    env = gym.make("bevkit/sumo-grid-v0", route_length=150.0)
    try:
        def rollout(seed):
            obs, info = env.reset(seed=seed)
            steps = [env.step(np.stack([np.arange(1, 5) * 1.5, np.zeros(4)], axis=-1)) for _ in range(6)]
            return obs, info, steps

        a, b = rollout(3), rollout(3)
        assert a[1]["episode"] == b[1]["episode"]
        for key in a[0]:
            assert np.array_equal(a[0][key], b[0][key])
        for sa, sb in zip(a[2], b[2]):
            assert all(np.array_equal(sa[0][k], sb[0][k]) for k in sa[0]) and sa[1:] == sb[1:]
        assert a[2][-1][0]["speed"][0] > 1.0  # the waypoints (3 m/s ahead) set it moving
        assert rollout(4)[1]["episode"] != a[1]["episode"]  # another route and traffic
        # an unseeded reset continues the seeded generator: reset(seed) then reset() repeats too
        env.reset(seed=3)
        after = env.reset()[1]["episode"]
        env.reset(seed=3)
        assert env.reset()[1]["episode"] == after != a[1]["episode"]
    finally:
        env.close()


def test_direct_control_holds_its_action_over_the_step():
    env = gym.make("bevkit/sumo-smoke-v0", action="control")
    try:
        obs, _ = env.reset(options={"route": "smoke-b", "run": 0})
        for _ in range(3):
            obs, *_ = env.step(np.array([0.0, 0.0, 1.0], np.float32))  # full brake
        assert obs["speed"][0] < 0.1
        for _ in range(3):
            obs, *_ = env.step(np.array([0.0, 0.6, 0.0], np.float32))
        assert obs["speed"][0] > 2.0
        with pytest.raises(ValueError, match="no route 'nope': use one of smoke-a, smoke-b"):
            env.reset(options={"route": "nope"})
    finally:
        env.close()


def test_infractions_reach_info_and_the_return_is_the_driving_score():
    # constant-velocity is blind to lights: on smoke-a's run 0 it drives through a red one
    env = gym.make("bevkit/sumo-smoke-v0")
    policy = ConstantVelocityPolicy()
    try:
        env.reset(options={"route": "smoke-a", "run": 0})
        policy.reset(env.unwrapped.episode)
        total, seen, done = 0.0, [], False
        while not done:
            _, reward, terminated, truncated, info = env.step(policy.act(env.unwrapped.frame))
            total += reward
            seen += info["infractions"]
            done = terminated or truncated
        assert terminated and info["termination"] == "completed" and info["RC"] == 100.0
        assert [i["kind"] for i in seen] == ["red_light"] and info["counts"]["red_light"] == 1
        assert info["IS"] == pytest.approx(PENALTY["red_light"]) and info["DS"] == pytest.approx(70.0)
        assert total == pytest.approx(info["DS"])  # rewards are the running DS's steps
        with pytest.raises(RuntimeError, match="call reset"):
            env.step(np.zeros((4, 2)))  # the episode is over
    finally:
        env.close()


def test_the_example_drives_a_checkpoint_to_eval_drives_ds(rastered_dataset, tmp_path, untrained_carformer):
    root = tmp_path / "ds"
    shutil.copytree(rastered_dataset, root)
    ckpt = untrained_carformer(root, root / "carformer" / "untrained" / "best.pt", "attributes", 2, None, 16, 6)
    assert main(["eval", "drive", str(root), "--policy", "carformer", "--checkpoint", str(ckpt),
                 "--benchmark", "sumo-smoke", "--runs", "1", "--workers", "1", "--quiet"]) == 0
    result = json.loads((root / "results" / "drive-sumo-smoke-carformer-untrained.json").read_text())
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, str(EXAMPLE), str(root), "--checkpoint", str(ckpt)],
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 3 and lines[-1].startswith("DS ")
    assert float(lines[-1].split()[1]) == result["summary"]["DS"]["mean"]  # the same to the last digit
    for line, episode in zip(lines, result["episodes"]):
        assert f"DS {episode['driving_score']:.3f}" in line and episode["termination"] in line
