"""highway-env benchmarks: held-out traffic seeds, and a real closed-loop run of highway-4-lite."""
from __future__ import annotations

import json

from bevkit.backends import BEHAVIOUR
from bevkit.cli import main
from bevkit.eval.benchmarks import HIGHWAY_SCENARIOS, get_benchmark, seen_seeds, seen_towns
from bevkit.stages.collect import attempt_seed


def test_highway_benchmarks_cover_every_scenario_and_hold_out_the_collected_seeds():
    full, lite = get_benchmark("highway-4"), get_benchmark("highway-4-lite")
    assert full.backend == lite.backend == "highway" and full.held_out == lite.held_out == "seeds"
    assert full.towns == lite.towns == sorted(HIGHWAY_SCENARIOS)
    assert len(full.routes) == 40 and len({r.route_id for r in full.routes}) == 40
    assert all(sum(r.town == s for r in full.routes) == 10 for s in HIGHWAY_SCENARIOS)
    assert set(lite.routes) <= set(full.routes) and len(lite.routes) == 8  # lite: a screening subset
    # the scenarios are the collected towns by design: held out are the traffic seeds
    assert seen_towns(full, list(HIGHWAY_SCENARIOS)) == []
    collected = {attempt_seed(base, f"{s}-r{i:03d}", j, a) for base in range(4) for s in HIGHWAY_SCENARIOS
                 for i in range(32) for j in range(2) for a in range(5)}  # collect's plan and traffic seeds
    assert seen_seeds(full, 5, collected) == []
    planted = full.traffic_seed("hw-merge-03", 1)
    assert seen_seeds(full, 3, collected | {planted}) == ["hw-merge-03-run1"]
    assert seen_seeds(get_benchmark("sumo-smoke"), 3, {planted}) == []  # SUMO holds out towns
    assert "held_out" not in get_benchmark("sumo-smoke").to_dict()  # SUMO results stored before still match


def test_cli_drives_highway_4_lite_and_scores_it(dataset, capsys):
    assert main(["eval", "drive", str(dataset), "--policy", "constant-velocity", "--benchmark", "highway-4-lite",
                 "--runs", "1", "--workers", "2"]) == 0
    assert "constant-velocity on highway-4-lite: DS" in capsys.readouterr().out
    res = json.loads((dataset / "results" / "drive-highway-4-lite-constant-velocity.json").read_text())
    assert res["backend_behaviour"] == BEHAVIOUR["highway"] and res["benchmark"]["held_out"] == "seeds"
    assert res["warnings"] == []  # a SUMO dataset's seeds are not the benchmark's
    eps = res["episodes"]
    assert len(eps) == 8 and all(e["status"] == "ok" for e in eps)
    assert {e["town"] for e in eps} == set(HIGHWAY_SCENARIOS)
    assert all(0.0 <= e["driving_score"] <= 100.0 and e["policy_steps"] > 5 for e in eps)
    # the highway's routes are the length asked; the others end at their scenario's exit
    assert all(abs(r["length"] - 400.0) < 1.0 for r in res["routes"] if r["town"] == "highway")
    assert len({tuple(r["edges"]) for r in res["routes"] if r["town"] == "highway"}) == 2  # other start lanes
    s = res["summary"]
    assert s["episodes"] == 8 and s["errors"] == 0 and 0.0 < s["DS"]["mean"] <= 100.0
    assert (dataset / "results" / "drive-highway-4-lite-constant-velocity.md").exists()


def test_expert_waypoints_on_highway_env_is_one_clear_error(dataset, capsys):
    """The one SUMO policy highway-env cannot take: its labels fork the simulation."""
    assert main(["eval", "drive", str(dataset), "--policy", "expert-waypoints", "--benchmark", "highway-4-lite"]) == 2
    assert "forks the simulation for the expert's labels, which the highway backend of highway-4-lite cannot" in \
        capsys.readouterr().err
