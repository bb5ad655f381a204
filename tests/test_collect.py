"""`bevkit collect` end to end, on real SUMO episodes (no mocks)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bevkit.cli import main
from bevkit.stages.collect import CollectConfig, attempt_seed, collect
from bevkit.records import to_ego_frame
from bevkit.stores import layout
from bevkit.stores.io import TMP_PREFIX

REPO = Path(__file__).resolve().parent.parent
SCHEMAS = REPO / "schemas"
CLI = [sys.executable, "-c", "from bevkit.cli import entry; entry()"]
TINY_ARGS = ["--routes", "2", "--route-length", "150", "--quiet"]


def _schema_columns(name: str) -> dict[str, str]:
    return json.loads((SCHEMAS / f"{name}.json").read_text())["columns"]


def _attempts(root: Path) -> list[dict]:
    return pq.read_table(layout.attempts_path(root)).to_pylist()


def _frames(root: Path, episode: str):
    return pq.read_table(layout.episode_dir(root, episode) / "frames.parquet")


def _tmp_leftovers(root: Path) -> list[Path]:
    return [p for p in Path(root).rglob(f"{TMP_PREFIX}*")]


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


# ---- the episode index -------------------------------------------------------------------

def test_attempts_index_one_row_per_attempt(small_dataset):
    root, cfg, summary = small_dataset
    rows = _attempts(root)
    assert len(rows) == summary.counts["attempts"] == 2
    cols = _schema_columns("attempts")
    assert set(cols) <= set(rows[0])
    assert sorted(r["episode_id"] for r in rows) == ["grid-r000-s00", "grid-r001-s00"]
    entries = sorted(p.stem for p in (root / "index").glob("*.json"))
    assert entries == sorted({r["episode_id"] for r in rows})
    for r in rows:
        assert r["status"] == "kept" and r["reason"] == "" and r["attempt"] == 0
        assert r["seed"] == attempt_seed(cfg.seed, r["route_id"], r["seed_index"], r["attempt"])
        assert 0 <= r["route_completion"] <= 100 and 0 <= r["infraction_score"] <= 1
        assert r["driving_score"] == pytest.approx(r["route_completion"] * r["infraction_score"])
        assert r["driving_score"] >= cfg.min_ds
        assert r["termination"] == "completed"
        assert isinstance(json.loads(r["infractions"]), list)
        assert r["frames"] == _frames(root, r["episode_id"]).num_rows > 10
        assert r["steps"] > r["frames"]
        assert r["sim_time"] == pytest.approx(r["steps"] * cfg.step_length, abs=2 * cfg.step_length)
        assert r["distance_driven"] > 0.8 * r["route_length"]
        assert r["wall_time"] > 0
    ep = json.loads((layout.episode_dir(root, rows[0]["episode_id"]) / "episode.json").read_text())
    assert ep["attempt"]["seed"] == rows[0]["seed"]
    manifest = json.loads((root / "manifest.json").read_text())
    st = manifest["stages"]["collect"]
    assert st["status"] == "complete" and st["params"] == cfg.params()
    assert st["counts"]["episodes"] == 2 and st["counts"]["frames"] == summary.counts["frames"]


def test_info_prints_episodes_frames_and_ds(small_dataset, capsys):
    root, _cfg, summary = small_dataset
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    n_frames = sum(r["frames"] for r in _attempts(root))
    assert "episodes 2: kept 2" in out
    assert f"frames {n_frames}" in out and n_frames == summary.counts["frames"]
    ds = np.mean([r["driving_score"] for r in _attempts(root)])
    assert f"expert DS: kept episodes {ds:.1f}" in out
    assert "stage collect: complete" in out


def test_info_on_a_folder_without_dataset(tmp_path, capsys):
    assert main(["info", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


# ---- frames contract ---------------------------------------------------------------------

def test_frames_contract(small_dataset):
    root, cfg, _ = small_dataset
    cols = _schema_columns("frames")
    for ep in layout.kept_episodes(root):
        t = _frames(root, ep)
        assert set(t.column_names) == set(cols), set(t.column_names) ^ set(cols)
        f = t.to_pydict()
        n = t.num_rows
        assert f["frame"] == list(range(n))
        assert np.allclose(np.diff(f["time"]), 1.0 / cfg.fps, atol=1e-6)  # 2 fps
        assert all(isinstance(v, bool) for v in f["light_hazard"])
        x, y, yaw = (np.array(f[k]) for k in ("ego_x", "ego_y", "ego_yaw"))
        assert np.all(np.diff(f["progress"]) >= -1e-9)  # progress never goes back
        # waypoints: wpk of frame i is frame i+k's ego position in frame i's ego frame
        for k in range(1, 5):
            wp = np.stack([f[f"wp{k}_x"], f[f"wp{k}_y"]], axis=1)
            for i in range(n - k):
                expect = to_ego_frame(np.array([x[i + k], y[i + k]]), x[i], y[i], yaw[i])
                assert wp[i] == pytest.approx(expect, abs=1e-6), (ep, i, k)
        assert f["waypoints_valid"] == [min(4, n - 1 - i) for i in range(n)]
        # while moving, waypoints lie ahead (x forward in the ego frame)
        moving = np.array(f["ego_speed"]) > 2.0
        assert moving.sum() > 5
        moving[n - 4:] = False  # the last waypoints hold the final position
        assert np.all(np.array(f["wp2_x"])[moving] > 0)
        # the target point is ahead of the ego
        tx = np.array(f["target_x"])
        assert np.mean(tx > 0) > 0.9
        assert np.all(np.hypot(tx, f["target_y"]) < 60)
        assert np.all(np.array(f["ego_length"]) > np.array(f["ego_width"]))


def test_other_tables_of_an_episode(small_dataset):
    root, cfg, _ = small_dataset
    from bevkit.stores.io import read_parquet

    for ep in layout.kept_episodes(root):
        d = layout.episode_dir(root, ep)
        for name in ("frames", "actors", "lights", "route"):
            read_parquet(d / f"{name}.parquet", name)  # tagged and valid
        actors = pq.read_table(d / "actors.parquet").to_pydict()
        if actors["frame"]:
            n = _frames(root, ep).num_rows
            assert 0 <= min(actors["frame"]) and max(actors["frame"]) < n
            assert np.all(np.hypot(actors["ego_x"], actors["ego_y"]) <= cfg.radius + 15)
    assert layout.map_path(root, "grid").exists()
    assert pq.read_table(layout.routes_path(root)).num_rows == cfg.routes


# ---- determinism -------------------------------------------------------------------------

def test_collect_is_deterministic(small_dataset, tmp_path):
    root, cfg, _ = small_dataset
    again = tmp_path / "again"
    collect(again, cfg, workers=1, progress=False)
    assert layout.kept_episodes(again) == layout.kept_episodes(root)
    for ep in layout.kept_episodes(root):
        for name in ("frames", "actors", "lights", "route"):
            a = pq.read_table(layout.episode_dir(root, ep) / f"{name}.parquet")
            b = pq.read_table(layout.episode_dir(again, ep) / f"{name}.parquet")
            assert a.equals(b), (ep, name)
    a, b = pq.read_table(layout.attempts_path(root)), pq.read_table(layout.attempts_path(again))
    assert a.drop(["wall_time"]).equals(b.drop(["wall_time"]))
    assert pq.read_table(layout.routes_path(root)).equals(pq.read_table(layout.routes_path(again)))


def test_another_seed_gives_other_episodes(small_dataset, tmp_path, make_config):
    root, cfg, _ = small_dataset
    other = tmp_path / "other"
    collect(other, make_config(seed=1, routes=1), workers=1, progress=False)
    a = _attempts(other)[0]
    assert a["seed"] != _attempts(root)[0]["seed"]
    assert not _frames(other, a["episode_id"]).equals(_frames(root, a["episode_id"]))


def test_two_workers_give_the_same_frames(small_dataset, tmp_path):
    root, _cfg, _ = small_dataset
    par = tmp_path / "par"
    r = subprocess.run(CLI + ["collect", str(par), *TINY_ARGS, "--workers", "2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert layout.kept_episodes(par) == layout.kept_episodes(root)
    for ep in layout.kept_episodes(root):
        assert _frames(par, ep).equals(_frames(root, ep)), ep
    a, b = pq.read_table(layout.attempts_path(root)), pq.read_table(layout.attempts_path(par))
    assert a.drop(["wall_time"]).equals(b.drop(["wall_time"]))


# ---- seed-repeat filtering ---------------------------------------------------------------

def test_sabotaged_attempts_are_discarded_and_repeated(small_dataset, tmp_path, make_config, sabotage):
    root, _cfg, _ = small_dataset
    # Standing still ends as 'blocked' after 180 s only on routes whose timeout
    # (0.8 s/m + 5 s) is longer than that, i.e. longer than ~220 m.
    cfg = make_config(routes=1, route_length=300.0)  # one episode: the slowest test
    sabotage(1)
    out = tmp_path / "sabotage"
    summary = collect(out, cfg, workers=1, progress=False)
    rows = _attempts(out)
    assert min(r["route_length"] for r in rows) > (180.0 - 5.0) / 0.8, "routes too short to be blocked"
    by_ep: dict[str, list[dict]] = {}
    for r in rows:
        by_ep.setdefault(r["episode_id"], []).append(r)
    assert sorted(by_ep) == layout.kept_episodes(root)[:1]  # the kept dataset keeps its size
    assert layout.kept_episodes(out) == layout.kept_episodes(root)[:1]
    for ep, ep_rows in by_ep.items():
        assert len(ep_rows) == 2
        first, second = ep_rows
        assert (first["attempt"], second["attempt"]) == (0, 1)
        assert first["status"] == "discarded" and first["termination"] == "blocked"
        assert first["driving_score"] < cfg.min_ds and "blocked" in first["reason"]
        assert first["sim_time"] >= 180.0 - 1.0 and first["frames"] > 0
        assert first["distance_driven"] < 1.0
        assert second["status"] == "kept" and second["driving_score"] >= cfg.min_ds
        assert second["seed"] != first["seed"]
        ep_json = json.loads((layout.episode_dir(out, ep) / "episode.json").read_text())
        assert ep_json["attempt"]["attempt"] == 1 and ep_json["attempt"]["seed"] == second["seed"]
        assert _frames(out, ep).num_rows == second["frames"]
    assert summary.counts["kept"] == 1 and summary.counts["retried"] == 1 and summary.counts["failed"] == 0 and summary.counts["attempts"] == 2


def test_episode_with_no_good_attempt_is_failed(tmp_path, make_config, sabotage):
    cfg = make_config(routes=1, max_attempts=1)
    sabotage(1)
    out = tmp_path / "failed"
    summary = collect(out, cfg, workers=1, progress=False)
    assert summary.counts["kept"] == 0 and summary.counts["failed"] == 1
    assert layout.kept_episodes(out) == []
    (row,) = _attempts(out)
    assert row["status"] == "discarded"
    assert json.loads((out / "manifest.json").read_text())["stages"]["collect"]["status"] == "complete"


# ---- resume ------------------------------------------------------------------------------

def _default_sigint() -> None:
    # a shell starting pytest in the background (`cmd &`) hands its children SIGINT ignored,
    # and Python then installs no KeyboardInterrupt handler: give the CLI a terminal's Ctrl-C
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(CLI + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)


def _wait_for_index(root: Path, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (root / "index").exists() and any(p for p in (root / "index").glob("*.json")
                                             if not p.name.startswith(TMP_PREFIX)):
            return
        if proc.poll() is not None:
            pytest.fail(f"collect ended before the first episode was indexed: {proc.communicate()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail("no index entry appeared")


def _check_complete(root: Path, n: int) -> None:
    rows = _attempts(root)
    keys = [(r["episode_id"], r["attempt"]) for r in rows]
    assert len(keys) == len(set(keys))  # every attempt exactly once
    eps = sorted({r["episode_id"] for r in rows})
    assert len(eps) == n
    assert layout.kept_episodes(root) == eps
    assert sorted(p.stem for p in (root / "index").glob("*.json")) == eps
    assert _tmp_leftovers(root) == []
    assert json.loads((root / "manifest.json").read_text())["stages"]["collect"]["status"] == "complete"


def _collect_until_first_episode(root: Path) -> tuple[list[str], subprocess.Popen]:
    """Start a 3-route collect and return (its arguments, the process) once an episode is indexed."""
    args = ["collect", str(root), "--routes", "3", "--route-length", "100", "--workers", "1", "--quiet"]
    proc = _start(args)
    _wait_for_index(root, proc)
    return args, proc


def test_resume_after_kill(tmp_path):
    root = tmp_path / "ds"
    args, proc = _collect_until_first_episode(root)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done_before = len([p for p in (root / "index").glob("*.json") if not p.name.startswith(TMP_PREFIX)])
    assert 1 <= done_before < 3, "the run finished before it could be killed; the test proves nothing"
    assert json.loads((root / "manifest.json").read_text())["stages"]["collect"]["status"] == "running"
    r = subprocess.run(CLI + args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"(3 attempts; {done_before} already done)" in r.stdout, r.stdout
    _check_complete(root, 3)
    # a third run has nothing left to do and changes no episode
    before = _tree(root / "episodes")
    r = subprocess.run(CLI + args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "3 already done" in r.stdout, r.stdout
    assert _tree(root / "episodes") == before


def test_interrupt_exits_130_with_one_line(tmp_path):
    root = tmp_path / "ds"
    args, proc = _collect_until_first_episode(root)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0], err
    # and the interrupted run resumes
    r = subprocess.run(CLI + args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "already done" in r.stdout and "; 0 already done" not in r.stdout, r.stdout
    _check_complete(root, 3)


# ---- bad input ---------------------------------------------------------------------------

def _one_line_error(capsys) -> str:
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert "Traceback" not in cap.err and "Traceback" not in cap.out
    assert len(err.splitlines()) == 1, cap.err
    return err


@pytest.mark.parametrize("extra, words", [
    (["--backend", "nope"], "backend"),
    (["--town", "nowhere"], "town"),
    (["--town", "grid@x"], "town"),
    (["--routes", "0"], "routes"),
    (["--route-length", "-5"], "route-length"),
    (["--density", "-1"], "density"),
    (["--min-ds", "150"], "min-ds"),
    (["--workers", "0"], "workers"),
])
def test_bad_options_exit_2_and_write_nothing(tmp_path, capsys, extra, words):
    root = tmp_path / "ds"
    assert main(["collect", str(root), "--routes", "1", "--quiet", *extra]) == 2
    err = _one_line_error(capsys)
    assert words in err
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []


def test_other_parameters_are_refused_then_force_redoes(tmp_path, capsys):
    root = tmp_path / "ds"
    base = ["collect", str(root), "--routes", "1", "--route-length", "150", "--quiet"]
    assert main(base) == 0
    capsys.readouterr()
    before = _tree(root)
    assert main([*base, "--seed", "7"]) == 2
    err = _one_line_error(capsys)
    assert "other parameters" in err and "seed" in err and "--force" in err
    assert _tree(root) == before  # manifest and everything else untouched
    # the same parameters again: nothing to do, nothing changes but the manifest's times
    assert main(base) == 0
    assert "1 already done" in capsys.readouterr().out
    # --force redoes it with the new parameters
    assert main([*base, "--seed", "7", "--force"]) == 0
    out = capsys.readouterr().out
    assert "0 already done" in out
    m = json.loads((root / "manifest.json").read_text())["stages"]["collect"]
    assert m["params"]["seed"] == 7 and m["status"] == "complete"
    (row,) = _attempts(root)
    assert row["seed"] == attempt_seed(7, row["route_id"], 0, 0)
    assert _tmp_leftovers(root) == []


def test_path_under_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "a-file"
    f.write_text("x")
    for target in (f, f / "ds"):
        assert main(["collect", str(target), "--routes", "1", "--quiet"]) == 2
        err = _one_line_error(capsys)
        assert str(f) in err
    assert f.read_text() == "x" and sorted(tmp_path.iterdir()) == [f]


def test_unwritable_folder_is_refused(tmp_path, capsys):
    if os.geteuid() == 0:
        pytest.skip("root writes anywhere")
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        assert main(["collect", str(d / "ds"), "--routes", "1", "--quiet"]) == 2
        assert "cannot write" in _one_line_error(capsys)
        assert list(d.iterdir()) == []
    finally:
        d.chmod(0o700)


def test_non_empty_non_dataset_folder_is_refused(tmp_path, capsys):
    d = tmp_path / "stuff"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    for extra in ([], ["--force"]):
        assert main(["collect", str(d), "--routes", "1", "--quiet", *extra]) == 2
        assert "not empty" in _one_line_error(capsys)
        assert sorted(p.name for p in d.iterdir()) == ["notes.txt"]


def test_config_validation():
    with pytest.raises(ValueError):
        CollectConfig(backend="nope")
    with pytest.raises(ValueError):
        CollectConfig(routes=0)
    with pytest.raises(ValueError):
        CollectConfig(towns=())
    with pytest.raises(ValueError):
        CollectConfig(fps=20.0, step_length=0.1)


def test_the_expert_drives_along_the_route_polyline(small_dataset):
    """The policies get the route polyline and no lane markings: an expert a lane beside it
    would teach them that a lane's offset is as good as none (bench/route_offset.py)."""
    from bevkit.stores.io import read_parquet
    from bevkit.stores.layout import episode_dir, kept_episodes

    root, _cfg, _summary = small_dataset
    far = total = 0
    for ep in kept_episodes(root):
        frames = read_parquet(episode_dir(root, ep) / "frames.parquet", "frames").to_pandas()
        route = read_parquet(episode_dir(root, ep) / "route.parquet", "route").to_pandas()
        ego = frames[["ego_x", "ego_y"]].to_numpy()
        d = np.sqrt(((ego[:, None] - route[["x", "y"]].to_numpy()[None]) ** 2).sum(-1)).min(1)
        far, total = far + int((d > 1.5).sum()), total + len(d)
    assert far <= 0.02 * total, f"{far} of {total} frames more than 1.5 m from the route polyline"


# ---- a simulator that fails every attempt ------------------------------------------------

def test_episodes_the_simulator_never_runs_fail_the_command_and_the_next_run_retries_them(tmp_path, monkeypatch,
                                                                                          capsys):
    import re

    from bevkit.backends.sumo.towns import build_town, checksum_path, parse_town

    monkeypatch.setenv("BEVKIT_CACHE", str(tmp_path / "cache"))  # the session's nets stay intact
    net = build_town(parse_town("grid"))
    good = net.read_bytes()
    # a net cached before checksums, edited where the parse check cannot see: libsumo refuses it
    checksum_path(net).unlink()
    net.write_text(re.sub(r'state="([GgyrRs]+)"', lambda m: 'state="' + "Q" * len(m[1]) + '"', good.decode(),
                          count=1))
    root = tmp_path / "ds"
    args = ["collect", str(root), "--routes", "1", "--seeds", "2", "--route-length", "100", "--max-attempts", "2",
            "--quiet"]
    assert main(args) == 1
    cap = capsys.readouterr()
    assert "given up 0, failed 2" in cap.out, cap.out
    causes = [line for line in cap.err.splitlines() if line.startswith("  ")]
    assert len(causes) == 1 and "Illegal character 'Q'" in causes[0] and "grid-r000-s00" in causes[0], cap.err
    assert "Traceback" not in cap.err
    assert json.loads((root / "manifest.json").read_text())["stages"]["collect"]["status"] != "complete"
    assert not list((root / "index").glob("*.json"))
    net.write_bytes(good)  # repaired
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "kept 2" in out and "0 already done" in out, out
    _check_complete(root, 2)
