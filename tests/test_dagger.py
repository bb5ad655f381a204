"""DAgger rounds on the tiny dataset: SUMO's expert fork, the relabelled episodes, and that
they join training only when asked."""
import contextlib
import json
import shutil

import numpy as np
import pytest

from bevkit.cli import main


def test_the_expert_fork_leaves_the_simulation_as_it_was():
    from bevkit.backends.sumo.backend import SumoBackend
    from bevkit.control import Control

    b = SumoBackend(density=10)
    spec = b.plan_route("grid", "fork", 300.0, seed=1)
    b.start(spec, 0, expert=False)
    for _ in range(30):
        st = b.step(Control(0.0, 0.6, 0.0))
    before = (st.ego.x, st.ego.y, st.ego.speed)
    first = b.expert_waypoints(4, 5)
    again = b.expert_waypoints(4, 5)
    after = b.step(Control(0.0, 0.0, 0.5))
    b.close()
    assert first.shape == (4, 2) and np.allclose(first, again, atol=1e-3)
    # 2 s of the expert ahead of an ego going ~5 m/s: forward, along its heading
    ahead = (first - np.array(before[:2])) @ np.array([np.cos(st.ego.yaw), np.sin(st.ego.yaw)])
    assert np.all(np.diff(ahead) > 0) and ahead[-1] > 3.0
    # the episode went on from the saved state: the ego is where the vehicle model put it
    moved = np.hypot(after.ego.x - before[0], after.ego.y - before[1])
    assert moved == pytest.approx(before[2] * 0.1, abs=0.05)
    assert st.actor_ids and after.actor_ids  # the context subscription came back after the load


@contextlib.contextmanager
def _ego_under_way():
    """A SUMO backend whose external ego has driven 3 s along a grid route: (backend, route spec, state)."""
    from bevkit.backends.sumo.backend import SumoBackend
    from bevkit.control import Control

    b = SumoBackend(density=10)
    spec = b.plan_route("grid", "fork", 300.0, seed=1)
    b.start(spec, 0, expert=False)
    try:
        for _ in range(30):
            st = b.step(Control(0.0, 0.6, 0.0))
        yield b, spec, st
    finally:
        b.close()


def test_the_expert_fork_drives_on_along_the_plan_when_sumo_maps_the_ego_off_it():
    # An ego swerving left is mapped by SUMO onto the lane of the other direction (the fork's
    # expert then turned back); an ego pushed off the network was never inserted in the fork
    # (the expert stood still, and the `expert-waypoints` policy with it, to the timeout).
    import libsumo

    from bevkit.backends.sumo.backend import EGO
    from bevkit.control import Control

    with _ego_under_way() as (b, spec, st):
        heading = np.array([np.cos(st.ego.yaw), np.sin(st.ego.yaw)])
        planned = libsumo.vehicle.getRoadID(EGO)
        for k in range(40):  # swerve left until SUMO puts the ego on another edge
            st = b.step(Control(0.15 if k < 14 else -0.15, 0.2, 0.0))
            if libsumo.vehicle.getRoadID(EGO) != planned:
                break
        assert libsumo.vehicle.getRoadID(EGO) not in spec.edges
        ahead = (b.expert_waypoints(4, 5) - (st.ego.x, st.ego.y)) @ heading  # [m] along the plan
        assert len(ahead) == 4 and np.all(np.diff(ahead) > 0) and ahead[-1] > 5.0


def test_the_expert_fork_drives_on_from_the_lane_centre():
    # SUMO's expert keeps the lateral offset it starts with: an ego beside its lane centre got
    # waypoints beside it for good, and the `expert-waypoints` policy drifted off its lane.
    import libsumo

    from bevkit.backends.sumo.backend import EGO
    from bevkit.control import Control

    with _ego_under_way() as (b, spec, st):
        for k in range(16):  # a small swerve left, then straight on
            st = b.step(Control(0.08 if k < 8 else -0.08, 0.3, 0.0))
        assert libsumo.vehicle.getRoadID(EGO) in spec.edges and libsumo.vehicle.getLateralLanePosition(EGO) > 0.3
        line = np.asarray(libsumo.lane.getShape(libsumo.vehicle.getLaneID(EGO)))  # a straight grid lane
        a, d = line[0], (line[-1] - line[0]) / np.linalg.norm(line[-1] - line[0])

        def off_centre(p):  # [m] from the lane's centre line
            r = np.asarray(p) - a
            return abs(d[0] * r[1] - d[1] * r[0])
        assert off_centre((st.ego.x, st.ego.y)) > 0.3
        wp = b.expert_waypoints(4, 5)
        assert len(wp) == 4 and max(off_centre(p) for p in wp) < 0.1


def _traffic_after(steps: int, fork_every: int | None) -> dict:
    """Background vehicle positions after `steps` steps of a braking-then-driving ego, with
    the expert's fork asked every `fork_every` steps (None: never)."""
    from bevkit.backends.sumo.backend import SumoBackend
    from bevkit.control import Control

    b = SumoBackend(density=15)
    spec = b.plan_route("grid", "fork-traffic", 300.0, seed=2)
    b.start(spec, 3, expert=False)
    try:
        for k in range(steps):
            st = b.step(Control(0.0, 0.5, 0.0) if k % 60 < 30 else Control(0.0, 0.0, 1.0))
            if fork_every and k % fork_every == 0:
                b.expert_waypoints(4, 5)
        return {vid: tuple(xy) for vid, xy in zip(st.actor_ids, st.actors[:, :2].tolist())}
    finally:
        b.close()


def test_the_expert_fork_does_not_change_how_the_traffic_moves():
    # Reloading the saved state into the episode's own simulation made vehicles inside
    # junctions freeze and the traffic drift from what it does without forks.
    plain, forked = _traffic_after(240, None), _traffic_after(240, 5)
    assert plain and plain.keys() == forked.keys()
    for vid, xy in plain.items():
        assert forked[vid] == pytest.approx(xy, abs=1e-6), vid


def test_relabel_holds_the_last_expert_waypoint_past_a_short_fork():
    import pyarrow as pa

    from bevkit.stages.dagger_round import relabel

    frames = pa.table({"frame": [0, 1], **{f"wp{k}_{a}": [9.0, 9.0] for k in range(1, 5) for a in "xy"},
                       "waypoints_valid": pa.array([4, 4], pa.int32())})
    labels = [np.array([[1.0, 0], [2, 0], [3, 0], [4, 0]]), np.array([[1.0, 0.5]])]
    out = relabel(frames, labels)
    assert out["waypoints_valid"].to_pylist() == [4, 1]
    assert out["wp4_x"].to_pylist() == [4.0, 1.0] and out["wp3_y"].to_pylist() == [0.0, 0.5]
    with pytest.raises(RuntimeError):
        relabel(frames, labels[:1])


@pytest.fixture(scope="module")
def round_one(rastered_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger") / "ds"
    shutil.copytree(rastered_dataset, root)
    assert main(["train", str(root), "--representation", "attributes", "--epochs", "1", "--quiet",
                 "--batch-size", "16"]) == 0
    ckpt = root / "carformer" / "attributes-quickstart" / "best.pt"
    assert main(["dagger", str(root), "--checkpoint", str(ckpt), "--beta", "0.5", "--quiet"]) == 0
    return root, ckpt


def test_a_round_writes_relabelled_episodes_on_the_training_routes(round_one, capsys):
    from bevkit.stages.dagger_round import dagger_episodes
    from bevkit.stores.manifest import Manifest

    root, _ = round_one
    split = json.loads((root / "split.json").read_text())["routes"]
    eps = dagger_episodes(root, "d1")
    assert eps == [f"{r}-d1-s00" for r in sorted(split) if split[r] == "train"]
    meta = json.loads((root / "episodes" / eps[0] / "episode.json").read_text())
    d = meta["driver"]
    assert d["kind"] == "dagger" and d["beta"] == 0.5 and 0 < d["expert_steps"] < d["policy_steps"]
    import pyarrow.parquet as pq
    f = pq.read_table(root / "episodes" / eps[0] / "frames.parquet")
    assert f.num_rows == d["policy_steps"]
    # the labels are the expert's fork, not the learner's own future (the recorder's labels)
    from bevkit.records import to_ego_frame
    x, y, yaw = (np.asarray(f[c]) for c in ("ego_x", "ego_y", "ego_yaw"))
    own = np.array([to_ego_frame(np.array([[x[i + 1], y[i + 1]]]), x[i], y[i], yaw[i])[0] for i in range(len(x) - 1)])
    label = np.column_stack([np.asarray(f["wp1_x"]), np.asarray(f["wp1_y"])])[:-1]
    assert np.sum(np.linalg.norm(label - own, axis=1) > 0.2) >= 3
    assert Manifest.load(root).stage("dagger:d1")["status"] == "complete"
    assert (root / "index").is_dir() and not any("d1" in p.name for p in (root / "index").iterdir())


def test_rounds_join_training_only_when_named(round_one, capsys):
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    from bevkit.stores.dataset import Dataset

    root, ckpt = round_one
    plain = Dataset(root).episode_routes()
    assert not any("-d1-" in e for e in plain)
    with_round = Dataset(root).episode_routes(("d1",))
    assert set(with_round) - set(plain) and all("-d1-" in e for e in set(with_round) - set(plain))
    cfg = SampleConfig(representation="attributes")
    assert len(CarFormerDataset(root, "train", cfg, dagger=("d1",))) > len(CarFormerDataset(root, "train", cfg))
    # dagger_standing thins only the round's samples in which the learner stands
    full = CarFormerDataset(root, "train", cfg, dagger=("d1",))
    thin = CarFormerDataset(root, "train", cfg, dagger=("d1",), dagger_standing=0.0)
    episode = np.searchsorted(full.offsets, full.index, side="right") - 1
    learner_standing = full.learner_driven[episode] & (full.speed_value[full.index] < 0.1)
    assert learner_standing.any() and len(thin) == len(full) - learner_standing.sum()
    assert main(["train", str(root), "--representation", "attributes", "--epochs", "1", "--quiet",
                 "--batch-size", "16", "--dagger", "d1", "--name", "att-d1"]) == 0
    params = json.loads((root / "manifest.json").read_text())["stages"]["train:att-d1"]["params"]
    assert params["dagger"] == ["d1"] and "d1" in params["dagger_rounds"]
    # the run trained before the round records no round and stays current
    assert "dagger" not in json.loads((root / "manifest.json").read_text())["stages"]["train:attributes-quickstart"]["params"]
    assert main(["train", str(root), "--representation", "attributes", "--epochs", "1", "--quiet",
                 "--batch-size", "16", "--dagger", "d9", "--name", "att-d9"]) == 2
    assert "no complete DAgger round 'd9'" in capsys.readouterr().err


def test_a_second_run_of_the_round_is_skipped_and_bad_input_exits_2(round_one, capsys, tmp_path):
    root, ckpt = round_one
    assert main(["dagger", str(root), "--checkpoint", str(ckpt), "--beta", "0.5", "--quiet"]) == 0
    assert "episodes 1 (1 already done)" in capsys.readouterr().out
    assert main(["dagger", str(root), "--checkpoint", str(ckpt), "--beta", "0.2", "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["dagger", str(root), "--checkpoint", str(bad), "--name", "d2", "--quiet"]) == 2
    assert main(["dagger", str(root), "--checkpoint", str(ckpt), "--name", "s1", "--quiet"]) == 2


def test_lane_change_states_that_sumo_doubles_per_fork_are_cut_back(tmp_path):
    from bevkit.backends.sumo.backend import _trim_lane_change_states

    p = tmp_path / "state.xml"
    grown = " ".join(["262144.000000"] * 1000)
    p.write_text(f'<v id="a" lcStateBase="9.000000" x="1"/>\n<v id="b" lcStateBase="2316.000000 1.2 {grown}" y="2"/>\n')
    _trim_lane_change_states(str(p))
    assert p.read_text() == '<v id="a" lcStateBase="9.000000" x="1"/>\n<v id="b" lcStateBase="2316.000000" y="2"/>\n'
