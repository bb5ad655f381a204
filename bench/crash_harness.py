"""Kill -9 at random points of collect, rasterize, slots extract, train and `bevkit run`, resume,
and check that the resumed dataset holds what an uninterrupted run made.

A tiny dataset (3 routes of 150 m in the SUMO grid town, a 30-step SAVi, a 3-epoch CarFormer)
is first made stage by stage without interruption, with a copy kept after each stage, and once
more with `bevkit run` of the same stages. Each trial then starts from the copy before its
stage, runs the stage's command, kills its whole process group (SIGKILL: no clean-up runs) at
a random moment after the stage began (its manifest record names the process as running) and
within the work the uninterrupted stage did, sometimes twice, reruns the command until it
exits 0, and compares the dataset's content hash with the uninterrupted copy's.

The content hash is a sha256 over every file of the dataset by path, where a file counts by
what it holds, less what differs between two identical runs: JSON and JSON-lines files without
timings, timestamps (and the pipeline tokens made of them), pids, host names and versions;
Parquet tables without their timing columns (wall_time); torch checkpoints by their tensors and
values (the same keys left out); every other file (Zarr chunks and metadata) byte for byte.
Lock files are left out.

Prints one row per trial (stage, kills, where each landed, resume runs, hash equal) and a
summary; exits 1 if any trial's hash differs. Too slow for CI (about 15 minutes on 2 busy cores):

    nice python bench/crash_harness.py [--trials-per-stage 2] [--seed 0] [--work DIR] [--keep]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bevkit.stores.digest import content, content_hash


STAGES = {  # stage -> the command that makes it, in order
    "collect": ["collect", "{ds}", "--routes", "3", "--route-length", "150", "--quiet"],
    "rasterize": ["rasterize", "{ds}", "--enlarge", "--quiet"],
    "fit-tokenizers": ["fit-tokenizers", "{ds}", "--split", "50/50/0", "--speed-bins", "6", "--waypoint-bins", "8",
                       "--target-bins", "6"],
    "slots train": ["slots", "train", "{ds}", "--slots", "4", "--resolution", "32", "--steps", "30", "--batch-size",
                    "4", "--set", "warmup=5", "--set", "checkpoint_every=10", "--quiet"],
    "slots extract": ["slots", "extract", "{ds}", "--batch-size", "16", "--quiet"],
    "train": ["train", "{ds}", "--representation", "slots", "--epochs", "3", "--batch-size", "16", "--quiet"],
}
KILLED = ("collect", "rasterize", "slots extract", "train")
# the manifest record each command's stage begins (`bevkit run`: its first stage)
RECORDS = {"collect": "collect", "rasterize": "rasterize:bev", "fit-tokenizers": "tokenize",
           "slots train": "slots-train:default", "slots extract": "slots-extract:default",
           "train": "train:slots-quickstart", "run": "collect"}
PIPELINE = """name = "crash"
dataset = "unused"
workers = 1
[collect]
towns = ["grid"]
routes = 3
route_length = 150.0
[rasterize]
enlarge = true
[tokenize]
split = "50/50/0"
speed_bins = 6
waypoint_bins = 8
target_bins = 6
[slots]
[slots.train]
preset = "cpu"
num_slots = 4
resolution = 32
steps = 30
batch_size = 4
warmup = 5
checkpoint_every = 10
eval_clips = 16
[train]
representations = ["slots"]
[train.config]
preset = "quickstart"
epochs = 2
"""


# ------------------------------------------------------------------------------ content hash

# --------------------------------------------------------------------------------- running

def command(stage_argv: list[str], ds: Path) -> list[str]:
    return [sys.executable, "-m", "bevkit", *[a.replace("{ds}", str(ds)) for a in stage_argv]]


def begun(ds: Path, record: str, pid: int) -> bool:
    """Whether process `pid` has recorded stage `record` as running in the dataset's manifest."""
    try:
        st = json.loads((ds / "manifest.json").read_text())["stages"].get(record) or {}
    except (OSError, ValueError, KeyError):  # not written yet
        return False
    return st.get("pid") == pid and st.get("status") == "running"


def start(argv: list[str], env: dict, ds: Path, record: str) -> tuple[subprocess.Popen, float]:
    """Start `argv`; return it once it has begun `record` (or ended), with the seconds that took."""
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    while p.poll() is None and not begun(ds, record, p.pid):
        time.sleep(0.02)
    return p, time.perf_counter() - t0


def run(argv: list[str], env: dict, ds: Path, record: str) -> tuple[int, float, float]:
    """-> (exit code, seconds in all, seconds before the stage began)."""
    t0 = time.perf_counter()
    p, before = start(argv, env, ds, record)
    _, err = p.communicate()
    if p.returncode:
        print(err.decode(errors="replace")[-2000:], file=sys.stderr)
    return p.returncode, time.perf_counter() - t0, before


def run_killed(argv: list[str], env: dict, ds: Path, record: str, work: float) -> float | None:
    """Start `argv`, SIGKILL its process group `work` seconds after its stage began; the
    seconds after that at which it was killed, or None if it ended first."""
    p, _ = start(argv, env, ds, record)
    try:
        p.wait(timeout=work)
        return None
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        return work


def build_reference(work: Path, env: dict) -> tuple[dict[str, Path], dict[str, float]]:
    """The dataset made stage by stage without interruption; a copy after each stage; how long
    each stage worked (from the moment it began)."""
    ds, snaps, took = work / "ref", {}, {}
    for stage, argv in STAGES.items():
        rc, total, before = run(command(argv, ds), env, ds, RECORDS[stage])
        if rc != 0:
            raise SystemExit(f"reference {stage} failed (exit {rc})")
        took[stage] = total - before
        snaps[stage] = work / f"after-{stage.replace(' ', '-')}"
        shutil.copytree(ds, snaps[stage], symlinks=True)
    return snaps, took


def trial(name: str, argv: list[str], begin: Path | None, ds: Path, expected: dict[str, str], took: float,
          rng: random.Random, env: dict) -> dict:
    """One stage killed once or twice at random moments of its work, then resumed until it
    exits 0. A kill that comes after the stage ended starts the trial again, earlier."""
    kills, scale, landed = rng.choice((1, 1, 2)), 1.0, []
    for _ in range(6):
        shutil.rmtree(ds, ignore_errors=True)
        if begin is not None:
            shutil.copytree(begin, ds, symlinks=True)
        landed = []
        for _ in range(kills):
            at = run_killed(argv, env, ds, RECORDS[name], rng.uniform(0.05, 0.9) * took * scale)
            if at is None:
                break
            landed.append(at)
        if len(landed) == kills:
            break
        scale /= 2  # this machine ran it faster than the reference did
    resumes, rc = 0, 1
    while rc != 0 and resumes < 3:
        rc, _, _ = run(argv, env, ds, RECORDS[name])
        resumes += 1
    got = content(ds)
    diff = sorted(k for k in set(got) | set(expected) if got.get(k) != expected.get(k))
    return {"stage": name, "kills": len(landed), "at": ", ".join(f"{a:.1f}s" for a in landed), "resume_rc": rc,
            "resumes": resumes, "equal": not diff and rc == 0, "differs": diff[:3], "hash": content_hash(got)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials-per-stage", type=int, default=2, help="trials per stage (`run` gets one more)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the working folder")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bevkit-crash-"))
    work.mkdir(parents=True, exist_ok=True)
    # one thread: the same arithmetic in every run, and fair to a shared machine
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "BEVKIT_CACHE": str(work / "cache")}
    rng = random.Random(args.seed)
    t0 = time.perf_counter()
    snaps, took = build_reference(work, env)
    pipeline = work / "crash.toml"
    pipeline.write_text(PIPELINE)
    run_argv = ["run", str(pipeline), "--dataset", "{ds}", "--quiet"]
    rc, total, before = run(command(run_argv, work / "run-ref"), env, work / "run-ref", RECORDS["run"])
    took["run"] = total - before
    if rc != 0:
        raise SystemExit(f"reference `bevkit run` failed (exit {rc})")
    expected_run = content(work / "run-ref")
    order = list(STAGES)
    rows = []
    for stage in KILLED:
        before = snaps[order[order.index(stage) - 1]] if order.index(stage) else None
        expected = content(snaps[stage])
        for _ in range(args.trials_per_stage):
            rows.append(trial(stage, command(STAGES[stage], work / "trial"), before, work / "trial", expected,
                              took[stage], rng, env))
            print_row(rows[-1], flush=True)
    for _ in range(args.trials_per_stage + 1):
        rows.append(trial("run", command(run_argv, work / "trial"), None, work / "trial", expected_run, took["run"],
                          rng, env))
        print_row(rows[-1], flush=True)
    print()
    print_table(rows, took)
    print(f"\n{sum(r['kills'] for r in rows)} kills in {len(rows)} trials, "
          f"{sum(r['equal'] for r in rows)} resumed to the uninterrupted content; {time.perf_counter() - t0:.0f} s")
    if not args.keep and args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r["equal"] for r in rows) else 1


def print_row(r: dict, flush: bool = False) -> None:
    print(f"  {r['stage']}: killed {r['at']} after it began; resumed in {r['resumes']} run(s), exit {r['resume_rc']}; "
          f"content {'equal' if r['equal'] else 'DIFFERS ' + ', '.join(r['differs'])}", flush=flush)


def print_table(rows: list[dict], took: dict[str, float]) -> None:
    print("| stage | uninterrupted work [s] | kills | killed after it began | resume runs | resume exit | "
          "content hash | equal |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stage']} | {took[r['stage']]:.1f} | {r['kills']} | {r['at']} | {r['resumes']} | "
              f"{r['resume_rc']} | {r['hash']} | {'yes' if r['equal'] else 'NO: ' + ', '.join(r['differs'])} |")


if __name__ == "__main__":
    sys.exit(main())
