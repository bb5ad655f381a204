"""`bevkit eval drive`: benchmarks, real SUMO closed-loop runs on sumo-smoke, results, bad input."""
from __future__ import annotations

import json

import pytest

from bevkit.cli import main
from bevkit.backends.base import RouteSpec
from bevkit.eval.benchmarks import BENCHMARKS, LONGEST, BenchmarkRoute, get_benchmark, seen_towns


def test_benchmarks_by_name_and_a_clear_error_otherwise():
    b = get_benchmark("sumo-longest6")
    # Longest6: six routes in each of six towns, each ranked from one pool of plans per town
    assert len(b.routes) == 36 and len(b.towns) == 6 and b.backend == "sumo"
    assert len({r.route_id for r in b.routes}) == 36
    for town in b.towns:
        assert sorted(r.rank for r in b.routes if r.town == town) == list(range(6))
    # held out: no plain town name (what datasets collect in), all towns different nets
    assert all("@" in t and not t.endswith("@0") for t in b.towns)
    assert seen_towns(b, ["grid", "spider", "random"]) == []
    assert seen_towns(b, ["grid@1", "random"]) == ["grid@1"]
    assert b.density > 10.0  # denser than collection's default
    lite = get_benchmark("sumo-longest6-lite")  # one route per town, as sumo-longest6 was before
    assert len(lite.routes) == 6 and lite.towns == b.towns and lite.density == b.density
    assert {r.plan_seeds for r in lite.routes} == {(0, 1, 2)}
    assert {"sumo-longest6", "sumo-longest6-lite", "sumo-smoke"} <= set(BENCHMARKS)
    with pytest.raises(ValueError, match="unknown benchmark 'nope': use one of .*sumo-longest6.*sumo-smoke"):
        get_benchmark("nope")


def test_longest_routes_are_ranked_distinct_and_none_part_of_a_longer_one():
    def spec(edges, length):
        return RouteSpec(route_id="planned", town="t@1", edges=tuple(edges), length=length)

    pool = [spec("abc", 300.0), spec("abcd", 400.0), spec("abcd", 400.0), spec("xy", 400.0),
            spec("bc", 250.0), spec("pq", 100.0)]

    def pick(rank):
        return BenchmarkRoute("t@1", f"r{rank}", LONGEST, tuple(range(len(pool))), rank).pick(pool)

    # the repeat of abcd counts once; ties keep the seeds' order; abc and bc lie along abcd
    assert [pick(k).edges for k in range(3)] == [tuple("abcd"), tuple("xy"), tuple("pq")]
    assert pick(1).route_id == "r1"
    with pytest.raises(ValueError, match="give 3 distinct routes in t@1, rank 3 asked"):
        pick(3)


def test_traffic_seeds_are_stable_and_differ_per_route_and_run():
    b = get_benchmark("sumo-smoke")
    seeds = {b.traffic_seed(r.route_id, run) for r in b.routes for run in range(3)}
    assert len(seeds) == 6 and b.traffic_seed("smoke-a", 1) == b.traffic_seed("smoke-a", 1)


def test_longest6_lite_plans_the_longest_route_of_each_town():
    from bevkit.backends import make_backend

    b = get_benchmark("sumo-longest6-lite")
    backend = make_backend("sumo", **b.backend_options())
    r = b.routes[0]
    spec = r.plan(backend)
    others = [backend.plan_route(r.town, r.route_id, 400.0, seed=s).length for s in r.plan_seeds]
    assert spec.town == r.town and spec.length >= max(others) and spec.length > 500.0
    assert spec == r.plan(backend)  # the same routes on every run and machine


def test_expert_and_constant_velocity_drive_sumo_smoke_and_are_scored(dataset):
    from bevkit.eval.drive import DriveConfig, evaluate
    from bevkit.eval.report import write_results

    expert = evaluate(dataset, DriveConfig(policy="expert", benchmark="sumo-smoke", runs=1), progress=False)
    cv = evaluate(dataset, DriveConfig(policy="constant-velocity", benchmark="sumo-smoke", runs=1, creep=False),
                  progress=False)
    for res in (expert, cv):
        assert res.summary["episodes"] == 2 and res.summary["errors"] == 0
        for e in res.episodes:
            assert e["status"] == "ok" and 0 <= e["driving_score"] <= 100 and e["distance_driven"] > 50
            assert e["driving_score"] == pytest.approx(e["route_completion"] * e["infraction_score"])
        assert [r["route_id"] for r in res.per_route] == ["smoke-a", "smoke-b"]
        assert res.per_km["km_driven"] > 0.1
    assert expert.summary["DS"]["mean"] >= 90 and expert.summary["RC"]["mean"] == 100
    assert all(e["policy_steps"] == 0 for e in expert.episodes)  # the simulator's expert drove
    assert all(e["policy_steps"] > 10 for e in cv.episodes)  # the agent drove, at 2 Hz
    assert cv.variant == "constant-velocity-nocreep"
    write_results(dataset, expert.to_dict())
    paths = write_results(dataset, cv.to_dict())
    saved = json.loads(paths["json"].read_text())
    assert saved["summary"]["DS"]["mean"] == pytest.approx(cv.summary["DS"]["mean"])
    table = paths["table"].read_text()
    assert "| expert |" in table and "| constant-velocity-nocreep |" in table
    assert "DS" in paths["markdown"].read_text() and paths["plot"].stat().st_size > 1000
    # a result of the same name made before its routes changed is another benchmark's: not in the table
    old = {**cv.to_dict(), "variant": "before-the-change",
           "benchmark": {**cv.benchmark, "routes": cv.benchmark["routes"][:1]}}
    (paths["json"].parent / "drive-sumo-smoke-before-the-change.json").write_text(json.dumps(old))
    table = write_results(dataset, cv.to_dict())["table"].read_text()
    assert "| constant-velocity-nocreep |" in table and "before-the-change" not in table


def test_the_lateral_controller_is_part_of_the_variant_and_validated():
    from bevkit.eval.drive import DriveConfig

    assert DriveConfig(policy="expert-waypoints").variant() == "expert-waypoints"
    assert DriveConfig(policy="expert-waypoints", lateral="pursuit").variant() == "expert-waypoints-pursuit"
    with pytest.raises(ValueError, match="lateral"):
        DriveConfig(policy="constant-velocity", lateral="stanley")


def test_the_expert_waypoints_through_the_controller_complete_the_route(dataset):
    # smoke-a, run 0: with the fork reloaded into the episode a vehicle froze inside the
    # junction ahead and this episode timed out at RC 37
    from bevkit.eval.drive import DriveConfig, DriveTask, drive_task

    bench = get_benchmark("sumo-smoke")
    from bevkit.backends import make_backend

    spec = bench.plan(make_backend(bench.backend, **bench.backend_options()))[0]
    cfg = DriveConfig(policy="expert-waypoints", benchmark="sumo-smoke", runs=1)
    row = drive_task(DriveTask(root=str(dataset), config=cfg, benchmark="sumo-smoke", route=spec.to_dict(), run=0,
                               seed=bench.traffic_seed(spec.route_id, 0)))
    assert row["status"] == "ok" and row["termination"] == "completed"
    assert row["driving_score"] >= 90 and row["policy_steps"] > 10


def test_cli_drives_and_writes_the_report(dataset, capsys):
    assert main(["eval", "drive", str(dataset), "--policy", "constant-velocity", "--benchmark", "sumo-smoke",
                 "--runs", "2", "--workers", "2", "--quiet", "--video", "--set", "min_speed=4.0"]) == 0
    out = capsys.readouterr().out
    assert "constant-velocity on sumo-smoke: DS" in out and "(2 runs, 4 episodes" in out
    res = json.loads((dataset / "results" / "drive-sumo-smoke-constant-velocity.json").read_text())
    assert res["command"].startswith("bevkit eval drive") and "--runs 2" in res["command"]
    assert res["config"]["min_speed"] == 4.0 and "--set min_speed=4.0" in res["command"]
    assert sorted({e["run"] for e in res["episodes"]}) == [0, 1]
    videos = sorted((dataset / "results" / "videos" / "drive-sumo-smoke-constant-velocity").glob("*.mp4"))
    assert len(videos) == 4 and all(v.stat().st_size > 0 for v in videos)


def test_an_episode_that_fails_to_run_makes_the_command_exit_1_naming_it(dataset, monkeypatch, capsys):
    from bevkit.eval import drive as drive_mod

    real = drive_mod.run_episode

    def crash_on_the_first_route(backend, spec, *args, **kwargs):
        if spec.route_id == get_benchmark("sumo-smoke").routes[0].route_id:
            raise RuntimeError("the simulator fell over")
        return real(backend, spec, *args, **kwargs)

    monkeypatch.setattr(drive_mod, "run_episode", crash_on_the_first_route)  # one worker: this very process
    argv = ["eval", "drive", str(dataset), "--policy", "constant-velocity", "--benchmark", "sumo-smoke", "--runs", "1",
            "--name", "crashing", "--quiet"]
    assert main(argv) == 1
    out, err = capsys.readouterr()
    assert "crashing on sumo-smoke: DS" in out  # the result is written and shown
    assert "1 of 2 episodes failed to run" in err and "RuntimeError: the simulator fell over" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("args,message", [
    (["--policy", "expert", "--benchmark", "nope"], "unknown benchmark 'nope'"),
    (["--policy", "nope", "--benchmark", "sumo-smoke"], "unknown policy 'nope'"),
    (["--policy", "carformer", "--benchmark", "sumo-smoke"], "needs --checkpoint"),
    (["--policy", "carformer", "--checkpoint", "/no/such.pt"], "no such checkpoint"),
    (["--policy", "expert", "--runs", "0"], "runs"),
    (["--policy", "expert", "--set", "min_sped=1"], "min_sped: unknown key (did you mean min_speed?)"),
    (["--policy", "expert", "--set", "threads=0"], "threads"),
])
def test_cli_bad_input_is_one_line_and_exit_2(dataset, capsys, args, message):
    assert main(["eval", "drive", str(dataset), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_results_command_line_drives_the_same_config(dataset, tmp_path, monkeypatch):
    """The line a report prints reproduces its run: read back, every key is as it was."""
    import shlex

    import bevkit.eval.drive as drive_mod
    from bevkit.eval.drive import DriveConfig, drive_command

    cfg = DriveConfig(policy="constant-velocity", benchmark="sumo-smoke", runs=2, creep=False, min_speed=3.0,
                      lateral="pursuit", threads=2, name="cv3")
    seen = []

    def evaluate(root, c, **kw):
        seen.append(c)
        raise FileNotFoundError("stop here")
    monkeypatch.setattr(drive_mod, "evaluate", evaluate)
    assert main(shlex.split(drive_command(dataset, cfg, 1))[1:]) == 2
    config = tmp_path / "drive.toml"
    config.write_text('policy = "constant-velocity"\nbenchmark = "sumo-smoke"\nmin_speed = 3.0\nruns = 4')
    assert main(["eval", "drive", str(dataset), "--config", str(config), "--runs", "2", "--no-creep",
                 "--lateral", "pursuit", "--threads", "2", "--name", "cv3"]) == 2
    assert seen == [cfg, cfg]


def test_cli_refuses_a_folder_that_is_no_dataset(tmp_path, capsys):
    assert main(["eval", "drive", str(tmp_path), "--policy", "expert"]) == 2
    assert "no bevkit dataset" in capsys.readouterr().err
