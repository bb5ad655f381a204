"""Train / eval parity: what the closed-loop agent feeds CarFormer equals the dataset's samples.

Recorded episodes are replayed frame by frame through the agent's live path (state ->
recorder fields -> live raster -> SAVi -> inputs) and every batch is compared with the
`CarFormerDataset` sample that ends at the same frame.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bevkit.agent.policies import AgentFrame, EpisodeInfo
from bevkit.backends.base import Observation
from bevkit.records import CLASS_ID, EgoState, Route, SimState, StopLine
from bevkit.stores import layout
from bevkit.stores.io import read_json, read_parquet

INPUT_KEYS = ("target_point", "target_point_xy", "light", "speed", "speed_value", "route", "scene")


class TableBackend:
    """Only what the agent asks of a backend outside the loop: the town's map geometry,
    here from the dataset's stored map (as the rasterize stage reads it)."""

    dt = 0.1

    def __init__(self, root):
        self.root = root

    def map_geometry(self, town):
        from bevkit.raster.render import map_from_tables
        return map_from_tables(town, read_parquet(layout.map_path(self.root, town), "map_lanes"))


def replay(root, episode):
    """A recorded episode -> (route, town, [(SimState, Observation, progress)]) per frame."""
    d = layout.episode_dir(root, episode)
    frames, actors, lights, route_t = (read_parquet(d / f"{n}.parquet", n).to_pydict()
                                       for n in ("frames", "actors", "lights", "route"))
    route = Route(np.column_stack([route_t["x"], route_t["y"]]), route_t["left"], route_t["right"],
                  route_t["in_junction"])
    cls_id = {**CLASS_ID, "static": -1}
    out = []
    for f in range(len(frames["frame"])):
        rows = [i for i, fr in enumerate(actors.get("frame", [])) if fr == f]
        arr = np.array([[actors[k][i] for k in ("x", "y", "yaw", "length", "width", "speed")] for i in rows],
                       dtype=np.float64).reshape(-1, 6)
        ego = EgoState(*(frames[k][f] for k in ("ego_x", "ego_y", "ego_yaw", "ego_speed", "ego_length", "ego_width")))
        state = SimState(time=frames["time"][f], ego=ego, actor_ids=[actors["actor_id"][i] for i in rows],
                         actor_classes=np.array([cls_id[actors["cls"][i]] for i in rows], np.int8), actors=arr)
        lines = [StopLine(lights["id"][i], lights["x1"][i], lights["y1"][i], lights["x2"][i], lights["y2"][i],
                          lights["state"][i]) for i, fr in enumerate(lights.get("frame", [])) if fr == f]
        gt = np.array([[frames[f"wp{k}_x"][f], frames[f"wp{k}_y"][f]] for k in range(1, 5)])
        out.append((state, Observation(stop_lines=lines, light_hazard=frames["light_hazard"][f]), frames["progress"][f], gt))
    return route, read_json(d / "episode.json")["route"]["town"], out


@pytest.mark.parametrize("representation", ["slots", "slots+nearest", "slots+velocity+nearest",
                                            "slots+velocity+match", "attributes", "attributes+slots",
                                            "attributes+slots+match", "bev"])
@pytest.mark.parametrize("context", [1, 2])
def test_live_inputs_equal_the_dataset_samples(pipeline_dataset, fake_policy, representation, context):
    from bevkit.agent.carformer import CarFormerPolicy
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    from bevkit.data.slot_features import VELOCITY_SCALE
    from bevkit.raster.store import BEVStore

    root = pipeline_dataset
    # the slots nearest an ego first (their numbers -4..-1 here: any); each slot's ground velocity
    # attributes+slots: object vectors read off the slots (SampleConfig.object_slots); +match:
    # unknown slot velocities from the nearest object slot before (SampleConfig.velocity_match)
    nearest, velocity, off_slots, match = ("+" + w in representation for w in ("nearest", "velocity", "slots", "match"))
    representation = representation.split("+")[0]
    grid = (0.2, -0.1, 37.0)  # the ego's grid (y, x) and metres per grid unit
    cfg = SampleConfig(representation=representation, context=context,
                       slot_ego=grid[:2] if nearest else None, slot_grid=grid if velocity or off_slots else None,
                       object_slots="default" if off_slots else None, velocity_match=match)
    checked = objects = 0
    for split in ("train", "val"):
        ds = CarFormerDataset(root, split, cfg)
        for e, episode in enumerate(ds.episodes):
            route, town, frames = replay(root, episode)
            fake = fake_policy(cfg, ds.tokenizers, answers=[gt for *_, gt in frames])
            agent = CarFormerPolicy(root, policy=fake)
            agent.reset(EpisodeInfo(episode=episode, town=town, route=route, backend=TableBackend(root), sim_dt=0.1))
            savi = BEVStore(root).read(episode, arrays=("savi",))["savi"]
            for f, (state, obs, progress, _gt) in enumerate(frames):
                agent.act(AgentFrame(index=f, state=state, obs=obs, progress=progress, route=route, sim_dt=0.1))
                if agent.last_raster is not None:  # the live SAVi image is the stored one, colours included
                    assert np.array_equal(agent.last_raster[1], savi[f]), f"{episode} frame {f}"
            ends = ds.index[(ds.index >= ds.offsets[e]) & (ds.index < ds.offsets[e + 1])]
            for i in np.flatnonzero(np.isin(ds.index, ends)):
                want = ds.__getitems__([i])
                got = fake.batches[int(ds.index[i] - ds.offsets[e])]
                extra = ("scene_mask",) if representation == "attributes" else \
                    ("scene_velocity",) * velocity
                for k in INPUT_KEYS + extra:
                    assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
                    if k == "scene" and off_slots:  # metres off fp16 slots, standardised
                        assert torch.allclose(got[k], want[k], atol=2e-3 * grid[2] * np.sqrt(12) / 0.5), k
                    elif k in ("scene", "scene_velocity") and representation == "slots":
                        # one frame at a time vs extraction's batches: float rounding, then fp16
                        # (the velocity: in metres over the 0.5 s between frames, times VELOCITY_SCALE)
                        tol = 2e-3 * {"scene": 1, "scene_velocity": 2 * grid[2] * VELOCITY_SCALE / 0.5}[k]
                        assert torch.allclose(got[k].float(), want[k].float(), atol=tol), k
                    else:
                        assert torch.equal(got[k], want[k]), (k, episode, i)
                if context > 1:  # earlier steps: the agent's own (here: the expert's) waypoints
                    assert torch.equal(got["waypoint_tokens"][:, :-1], want["waypoint_tokens"][:, :-1])
                checked += 1
                objects += int(want["scene_mask"].sum()) if representation == "attributes" else 0
    assert checked > 20
    assert objects > 0 or representation != "attributes"


def test_the_backends_map_geometry_rasterises_like_the_stored_map(pipeline_dataset):
    """The agent draws a town from the backend; the rasterize stage from the stored tables."""
    from bevkit.backends import make_backend
    from bevkit.raster.bev import BEVConfig, MapRaster

    root = pipeline_dataset
    live = MapRaster(make_backend("sumo").map_geometry("grid"), BEVConfig())
    stored = MapRaster(TableBackend(root).map_geometry("grid"), BEVConfig())
    assert np.array_equal(live.layers, stored.layers) and (live.x0, live.y0) == (stored.x0, stored.y0)


@pytest.mark.parametrize("town", ["roundabout", "intersection"])
def test_a_highway_scenarios_map_rasterises_like_its_stored_map(tmp_path, town):
    """highway-env: the scenario's map as collect stores it (`write_map`) and reads it back
    rasterises exactly as the live backend's geometry, which the agent draws."""
    from bevkit.backends import make_backend
    from bevkit.raster.bev import BEVConfig, MapRaster
    from bevkit.stages.collect import write_map

    geometry = make_backend("highway").map_geometry(town)
    write_map(tmp_path, geometry)
    live = MapRaster(geometry, BEVConfig())
    stored = MapRaster(TableBackend(tmp_path).map_geometry(town), BEVConfig())
    assert live.layers.any() and np.array_equal(live.layers, stored.layers)
    assert (live.x0, live.y0) == (stored.x0, stored.y0)


# (backend, town, route length [m], density, plan seed, traffic seed); highway-env's roundabout
# has its own fixed traffic (density unused); intersection traffic crosses the ego's path
LIVE_RUNS = [("sumo", "grid", 150.0, 12.0, 5, 11), ("highway", "roundabout", 150.0, None, 1, 11),
             ("highway", "intersection", 150.0, 16.0, 2, 7)]


@pytest.mark.parametrize("backend_name,town,length,density,plan_seed,seed", LIVE_RUNS,
                         ids=[f"{r[0]}-{r[1]}" for r in LIVE_RUNS])
def test_live_raster_of_a_real_run_equals_the_offline_rasterisation_of_its_recording(
        pipeline_dataset, backend_name, town, length, density, plan_seed, seed):
    """Closed loop in SUMO and highway-env: the rasters the agent drew live, frame by frame,
    are exactly what the rasterize stage makes of the same run's recording."""
    from bevkit.agent.loop import AgentDriver
    from bevkit.agent.policies import ConstantVelocityPolicy
    from bevkit.agent.raster import LiveRasterizer
    from bevkit.raster.store import recorded_raster_config
    from bevkit.backends import make_backend
    from bevkit.episode import run_episode
    from bevkit.raster.bev import MapRaster
    from bevkit.raster.render import EpisodeRasterizer, colour_seed

    cfg = recorded_raster_config(pipeline_dataset)
    assert cfg.enlarge and cfg.seed == 3  # what the fixture rasterised with, not the defaults
    backend = make_backend(backend_name, density=density)
    spec = backend.plan_route(town, "live", length, seed=plan_seed)

    class Watching(ConstantVelocityPolicy):
        def reset(self, episode):
            self.raster = LiveRasterizer(cfg, episode.backend.map_geometry(episode.town))
            self.raster.reset(episode.episode)
            self.seen = []

        def act(self, frame):
            self.seen.append(self.raster.frame(frame.state, frame.obs, frame.route, frame.progress))
            return super().act(frame)

    policy = Watching()
    ep = run_episode(backend, spec, seed=seed, driver=AgentDriver(policy, "live-run0", town))
    offline = EpisodeRasterizer(cfg, MapRaster(backend.map_geometry(town), cfg.bev)).run(
        ep.frames, ep.actors, ep.lights, ep.route, colour_seed(cfg, "live-run0"))
    assert len(policy.seen) == ep.frames.num_rows > 10
    assert offline.savi.any()  # there was traffic to draw
    for f, (bev, savi, inst) in enumerate(policy.seen):
        assert np.array_equal(bev, offline.bev[f]) and np.array_equal(savi, offline.savi[f]), f
        assert np.array_equal(inst, offline.instances[f]), f
