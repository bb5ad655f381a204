"""GPU check: each part of bevkit that runs on a CUDA device, run once at its real size, in
under 10 minutes on one GPU, and a table of what each gave (`scripts/gpu-check.sh` runs it):

    scripts/gpu-check.sh [--dataset DATASET] [--steps N]   # on a CUDA machine
    scripts/gpu-check.sh --cpu [--dataset DATASET]         # the same steps, tiny, on the CPU

Steps, each in child processes (a CUDA error in one is reported and the next still starts):

  device     what it is (GPUs, memory, torch and CUDA, the autocast dtype training picks) and a
             fp32 matmul's rate on it [GFLOP/s], from a child: this process holds no CUDA context
  dataset    without --dataset, a small one made in a temporary folder (`bevkit collect`,
             `rasterize --enlarge`, `fit-tokenizers`; 8 routes of 400 m, ~2,300 frames; --cpu: 2 of
             150 m); with it, a copy of DATASET less its models, slots and results (DATASET itself is
             never written to). Every episode is extracted and training runs whole epochs: beyond
             ~10k frames the 10 minutes grow
  savi       `bevkit slots train` for a few steps (SAVi-30-light at 192 px; --cpu: the cpu preset at
             32 px), `bevkit slots extract` into the slots store the next steps read, then the
             extraction rate: `encode_windows` (extraction's code, bf16 autocast on CUDA) over one
             episode's frames after a warm-up pass, the clock synchronised with the GPU [frames/s]
  carformer  `bevkit train` of the paper preset on those slots for at least --steps optimizer steps
             of batch 128 (no accumulation), CUDA mixed precision (bf16 where the GPU has it, else
             fp16 with loss scaling); --cpu: the quickstart preset, batch 16. [ms/step: loading,
             forward, backward and optimizer, from the run's result.json; its whole time beside it]
  ddp        the same epochs under torchrun, one process per GPU over NCCL, batch 128 each; skipped
             on one GPU (NCCL takes one rank per device); --cpu: 2 processes over gloo
  latency    one closed-loop agent step at batch 1: the agent's rasteriser + SAVi (`LiveSlotEncoder`)
             + CarFormer (`Policy.predict`), medians (`bevkit.eval.timing.measure`) [ms]; reference:
             the paper's 14.02 ms for CarFormer with SAVi-30-light on an RTX 3090 (SAVi + CarFormer)

Prints the table (step | device | figure | reference | status), then one line per failed step
naming its error. Exit 0: every step passed or was skipped; 1: a step failed; 2: no CUDA device
without --cpu, or a --dataset that is not rasterised and tokenised.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
NAME = "gpu-check"  # the SAVi run, slots store and CarFormer runs this check writes
PAPER_MS = 14.02  # [ms] CarFormer + SAVi-30-light, batch 1, RTX 3090 (paper, supplement)
# what a copied dataset leaves behind: models, slots and results are rebuilt by the check
NOT_COPIED = {"savi", "slots", "carformer", "vqvae", "results", "viz"}
# lines of a child's output that name a device error, before any other error line
DEVICE_ERROR = re.compile(r"CUDA error|CUDA out of memory|CUDNN_STATUS|CUBLAS_STATUS|NCCL error|ncclInvalid"
                          r"|AcceleratorError|DistBackendError")
ERROR_LINE = re.compile(r"^[\w.]*(Error|Exception)\b|^(bevkit: )?error:|^Error:")
# torchrun's own closing line names no cause: the rank's exception above it does
LAUNCHER_LINE = re.compile(r"ChildFailedError")


@dataclass(frozen=True)
class Sizes:
    routes: int  # of the dataset made without --dataset
    route_length: float  # [m]
    split: str  # train/val/test shares by route
    savi_preset: str
    savi_steps: int
    savi_batch: int  # clips per SAVi training step
    carformer_preset: str
    batch: int  # CarFormer samples per process and step
    steps: int  # CarFormer optimizer steps (at least)
    latency_frames: int


SIZES = {"cuda": Sizes(routes=8, route_length=400.0, split="75/25/0", savi_preset="light", savi_steps=20,
                       savi_batch=16, carformer_preset="paper", batch=128, steps=300, latency_frames=40),
         "cpu": Sizes(routes=2, route_length=150.0, split="50/50/0", savi_preset="cpu", savi_steps=2,
                      savi_batch=4, carformer_preset="quickstart", batch=16, steps=5, latency_frames=10)}


class StepFailed(Exception):
    """A step's child process failed; the message is the line that names why."""


@dataclass
class Row:
    step: str
    device: str
    figure: str = ""
    reference: str = "-"
    status: str = "ok"
    error: str = ""


@dataclass
class Context:
    mode: str  # "cuda" or "cpu"
    sizes: Sizes
    ds: Path
    env: dict
    start: float  # time.monotonic() at the start
    budget: float  # [s] every step must have ended this long after the start
    gpus: int = 0
    device_name: str = "cpu"
    amp: str = ""
    done: set = field(default_factory=set)  # steps that passed: what later steps need

    @property
    def deadline(self) -> float:
        return self.start + self.budget


def error_line(output: str, code: int) -> str:
    """The line of a failed child's output that says why: a CUDA / NCCL error first, then the
    last exception line, then its last line."""
    lines = [x.strip() for x in output.splitlines() if x.strip()]
    errors = [x for x in lines if ERROR_LINE.search(x) and not LAUNCHER_LINE.search(x)]
    pick = [x for x in lines if DEVICE_ERROR.search(x)] or errors or lines[-1:]
    return f"exit {code}: " + (pick[-1][:300] if pick else "no output")


def call(ctx: Context, args: list[str]) -> str:
    """Run a child process in the repository root within the time left; -> its stdout."""
    left = ctx.deadline - time.monotonic()
    if left <= 1:
        raise StepFailed("not started: no time left of --budget")
    # a process group of its own (start_new_session), so that a timeout or Ctrl-C ends the child's children too
    # (torchrun's ranks, collect's simulations), not the child alone
    with subprocess.Popen(args, cwd=REPO, env=ctx.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as p:
        try:
            out, err = p.communicate(timeout=left)
        except BaseException as e:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
            if isinstance(e, subprocess.TimeoutExpired):
                raise StepFailed(f"timed out: --budget ran out after {left:.0f} s of it") from None
            raise
    if p.returncode != 0:
        raise StepFailed(error_line(err + "\n" + out, p.returncode))
    return out


def bevkit(*args) -> list[str]:
    return [sys.executable, "-m", "bevkit", *map(str, args)]


def measure_child(ctx: Context, *args) -> dict:
    """This script's --measure in a child process; -> the JSON it prints last."""
    out = call(ctx, [sys.executable, str(Path(__file__).resolve()), "--measure", *map(str, args)])
    return json.loads(out.strip().splitlines()[-1])


def make_dataset(ctx: Context, source: Path | None) -> Row:
    row = Row("dataset", "cpu")
    t0 = time.perf_counter()
    if source is not None:
        shutil.copytree(source, ctx.ds, ignore=lambda d, names: NOT_COPIED & set(names) if Path(d) == source else ())
    else:
        s, workers = ctx.sizes, str(min(8, os.cpu_count() or 1))
        call(ctx, bevkit("collect", ctx.ds, "--town", "grid", "--routes", s.routes, "--route-length",
                         s.route_length, "--workers", workers, "--quiet"))
        call(ctx, bevkit("rasterize", ctx.ds, "--enlarge", "--workers", workers, "--quiet"))
        call(ctx, bevkit("fit-tokenizers", ctx.ds, "--split", s.split, "--quiet"))
    counts = json.loads((ctx.ds / "manifest.json").read_text())["stages"]["rasterize:bev"]["counts"]
    how = f"copy of {source}" if source is not None else f"{ctx.sizes.routes} routes made"
    row.figure = f"{counts['frames']} frames, {counts['episodes']} episodes ({how} in {time.perf_counter() - t0:.0f} s)"
    return row


def savi_step(ctx: Context) -> Row:
    s = ctx.sizes
    row = Row("savi", ctx.device_name)
    ckpt = ctx.ds / "savi" / NAME / "best.pt"
    call(ctx, bevkit("slots", "train", ctx.ds, "--preset", s.savi_preset, "--steps", s.savi_steps, "--batch-size",
                     s.savi_batch, "--set", "eval_clips=8", "--name", NAME, "--quiet"))
    call(ctx, bevkit("slots", "extract", ctx.ds, "--checkpoint", ckpt, "--name", NAME, "--quiet"))
    ctx.done.add("slots")
    r = measure_child(ctx, "savi", ctx.ds, ckpt, ctx.mode)
    row.figure = (f"{s.savi_preset} ({r['slots']} slots, {r['resolution']} px): {r['fps']:.0f} frames/s "
                  f"({r['frames']} frames, batch {r['batch']}{', bf16 autocast' if ctx.mode == 'cuda' else ''})")
    return row


def train_samples(ds: Path, sizes: Sizes) -> int:
    """Training samples of the slots run `carformer` trains (sets its epochs)."""
    from bevkit.carformer.config import TrainConfig
    from bevkit.data.carformer import CarFormerDataset
    cfg = TrainConfig.from_values({"preset": sizes.carformer_preset, "representation": "slots",
                                   "slots": {"store": NAME}})
    return len(CarFormerDataset(ds, "train", cfg.sample_config()))


def train_step(ctx: Context, world: int) -> Row:
    """`bevkit train` (world 1) or torchrun over `world` processes, for the epochs that give one
    process at least sizes.steps optimizer steps of sizes.batch samples: over `world` processes
    the same samples in 1 / world of the steps (and of the epochs' checkpoints: at the paper's
    size each writes ~0.7 GB)."""
    s = ctx.sizes
    ddp = world > 1
    name = f"{NAME}-ddp" if ddp else NAME
    epochs = max(1, math.ceil(s.steps / math.ceil(train_samples(ctx.ds, s) / s.batch)))
    args = ["train", ctx.ds, "--preset", s.carformer_preset, "--representation", "slots", "--slots-name", NAME,
            "--epochs", epochs, "--batch-size", s.batch, "--set", f"effective_batch={s.batch * world}",
            "--name", name, "--quiet", "--force"]
    if ddp:
        launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(world),
                    "-m", "bevkit"]
        out = call(ctx, launcher + [str(a) for a in args])
        if f"{world} process(es)" not in out:
            raise StepFailed(f"the run did not report {world} processes")
    else:
        call(ctx, bevkit(*args))
        ctx.done.add("carformer")
    r = json.loads((ctx.ds / "carformer" / name / "result.json").read_text())
    ms = 1000.0 * r["step_seconds_this_run"] / r["steps"]
    procs = f"{world} processes x " if ddp else ""
    amp = f", AMP {ctx.amp}" if ctx.amp else ""
    return Row("ddp" if ddp else "carformer", device_for(ctx, world),
               f"{s.carformer_preset}, {r['steps']} steps of {procs}batch {s.batch}{amp}: {ms:.1f} ms/step "
               f"({r['train_seconds_this_run']:.1f} s in all: {epochs} epoch(s) with validation and checkpoints)")


def device_for(ctx: Context, world: int) -> str:
    if world == 1:
        return ctx.device_name
    return f"{world} x GPU (nccl)" if ctx.mode == "cuda" else f"cpu, {world} processes (gloo)"


def ddp_step(ctx: Context) -> Row:
    world = ctx.gpus if ctx.mode == "cuda" else 2
    if world < 2:
        return Row("ddp", ctx.device_name, "1 GPU: NCCL needs one GPU per process, 2 or more", status="skip")
    return train_step(ctx, world)


def latency_step(ctx: Context) -> Row:
    ck = ctx.ds / "carformer" / NAME / "best.pt"
    r = measure_child(ctx, "latency", ctx.ds, ck, ctx.mode, ctx.ds / "savi" / NAME / "best.pt",
                      ctx.sizes.latency_frames)
    figure = (f"raster {r['rasterise_ms']:.2f} + SAVi {r['savi_ms']:.2f} + CarFormer {r['carformer_ms']:.2f} "
              f"= {r['total_ms']:.2f} ms ({r['carformer_parameters'] / 1e6:.1f}M + SAVi "
              f"{r['savi_parameters'] / 1e6:.1f}M params)")
    ref = f"{PAPER_MS} ms (RTX 3090, SAVi + CarFormer)" if ctx.mode == "cuda" else f"{PAPER_MS} ms (paper sizes)"
    return Row("latency", ctx.device_name, figure, ref)


STEPS = (("savi", savi_step, ()), ("carformer", lambda c: train_step(c, 1), ("slots",)),
         ("ddp", ddp_step, ("slots",)), ("latency", latency_step, ("slots", "carformer")))


def started(ctx: Context, step: str) -> None:
    """A line as each step starts: the table comes only at the end, minutes later."""
    print(f"[{time.monotonic() - ctx.start:4.0f} s] {step}", flush=True)


def run_steps(ctx: Context, source: Path | None) -> list[Row]:
    started(ctx, "device")
    try:
        rows = [device_step(ctx)]
    except Exception as e:  # noqa: BLE001  the steps still run: each names its own error
        rows = [Row("device", ctx.device_name, status="FAIL", error=reason(e))]
    started(ctx, "dataset")
    try:
        rows.append(make_dataset(ctx, source))
    except Exception as e:  # noqa: BLE001
        return rows + [Row("dataset", "cpu", status="FAIL", error=reason(e))] + \
            [Row(n, ctx.device_name, status="not run", error="needs the dataset") for n, _, _ in STEPS]
    for name, fn, needs in STEPS:
        missing = [n for n in needs if n not in ctx.done]
        if missing:
            rows.append(Row(name, ctx.device_name, status="not run", error=f"needs {' and '.join(missing)}"))
            continue
        started(ctx, name)
        try:
            rows.append(fn(ctx))
        except Exception as e:  # noqa: BLE001  any error fails the step, named, and the next one starts
            rows.append(Row(name, ctx.device_name, status="FAIL", error=reason(e)))
    return rows


def reason(e: Exception) -> str:
    """A child's error line as it is; this process's own error with its type."""
    return str(e) if isinstance(e, StepFailed) else f"{type(e).__name__}: {e}"


def table(rows: list[Row]) -> str:
    cells = [("step", "device", "figure", "reference", "status")] + \
            [(r.step, r.device, r.figure or "-", r.reference, r.status) for r in rows]
    width = [max(len(c[i]) for c in cells) for i in range(5)]
    lines = ["| " + " | ".join(c[i].ljust(width[i]) for i in range(5)) + " |" for c in cells]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in width) + "|")
    return "\n".join(lines)


def child_env(mode: str) -> dict:
    env = dict(os.environ)
    # the venv's console scripts (SUMO's netgenerate) must be found by the children
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    if mode == "cpu":
        env["CUDA_VISIBLE_DEVICES"] = ""  # --cpu means the CPU even where a GPU is present
        env["OMP_NUM_THREADS"] = "1"  # the DDP step's 2 processes share the cores
    return env


def device_step(ctx: Context) -> Row:
    """What the device is, from a child that runs a matmul on it: the check itself holds no
    CUDA context (a GPU in exclusive-process mode would refuse the steps' children)."""
    r = measure_child(ctx, "device", ctx.mode)
    if ctx.mode == "cpu":
        return Row("device", "cpu", f"{r['cores']} cores, torch {r['torch']}, matmul {r['gflops']:.0f} GFLOP/s")
    ctx.amp = r["amp"]
    ctx.device_name = f"cuda:0 {r['name']}"
    return Row("device", ctx.device_name, f"{r['gpus']} GPU(s), {r['memory_gib']:.0f} GiB, torch {r['torch']} "
                                          f"(CUDA {r['cuda']}), AMP {r['amp']}, matmul {r['gflops']:.0f} GFLOP/s")


def check(args: argparse.Namespace) -> int:
    import torch
    mode = "cpu" if args.cpu else "cuda"
    if mode == "cuda" and not torch.cuda.is_available():
        print(f"gpu-check: no CUDA device (torch {torch.__version__}: torch.cuda.is_available() is False); "
              f"--cpu runs the same steps at tiny sizes on the CPU", file=sys.stderr)
        return 2
    source = Path(args.dataset).resolve() if args.dataset else None
    if source is not None and not ((source / "tokenizers.json").exists() and (source / "bev").is_dir()):
        print(f"gpu-check: {source} is not a rasterised, tokenised dataset (needs bev/ and tokenizers.json)",
              file=sys.stderr)
        return 2
    sizes = SIZES[mode]
    if args.steps:
        sizes = replace(sizes, steps=args.steps)
    work = Path(tempfile.mkdtemp(prefix="bevkit-gpu-check-"))
    t0 = time.monotonic()
    ctx = Context(mode, sizes, work / "ds", child_env(mode), t0, args.budget)
    if mode == "cuda":  # counting GPUs creates no CUDA context; the device step names them
        ctx.gpus, ctx.device_name = torch.cuda.device_count(), "cuda:0"
    try:
        rows = run_steps(ctx, source)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\nbevkit GPU check ({'--cpu, tiny sizes' if args.cpu else mode}), torch {torch.__version__}, "
          f"{time.monotonic() - t0:.0f} s\n")
    print(table(rows))
    failed = [r for r in rows if r.status in ("FAIL", "not run")]
    for r in failed:
        print(f"{r.step}: {r.status}: {r.error}", file=sys.stderr)
    return 1 if failed else 0


def measure_device(device: str) -> dict:
    """The device, and an fp32 n x n matmul's rate on it [GFLOP/s]."""
    import torch
    n = 4096 if device == "cuda" else 512  # 137 / 0.27 GFLOP: milliseconds on a GPU, on a CPU core
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    a = torch.randn(n, n, device=device)
    a @ a  # warm-up: the CUDA context, cuBLAS's handle
    sync()
    t0 = time.perf_counter()
    for _ in range(5):
        a @ a
    sync()
    seconds = time.perf_counter() - t0
    out = {"torch": torch.__version__, "cores": os.cpu_count(), "gflops": 5 * 2 * n ** 3 / seconds / 1e9}
    if device == "cuda":
        props = torch.cuda.get_device_properties(0)
        # the autocast dtype bevkit.carformer.train picks
        out.update(gpus=torch.cuda.device_count(), name=props.name, memory_gib=props.total_memory / 2 ** 30,
                   cuda=torch.version.cuda, amp="bf16" if torch.cuda.is_bf16_supported() else "fp16 + GradScaler")
    return out


def measure_savi(ds: str, checkpoint: str, device: str, batch: int = 64) -> dict:
    """Extraction frames/s of the SAVi checkpoint over the first episode's frames (`encode_windows`
    at extraction's default batch), after a warm-up pass over the same frames."""
    import torch
    from bevkit.slots.data import FrameBank
    from bevkit.slots.extract import encode_windows
    from bevkit.slots.model import load_checkpoint

    model, _ = load_checkpoint(checkpoint, map_location=device)
    model.eval()
    bank = FrameBank(ds, None, model.config.resolution, max_episodes=1)
    prev, cur = bank.windows(0)
    # kernels return before the GPU has run them: wait for it on both ends of the clock
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    encode_windows(model, bank, prev, cur, batch)  # warm-up: CUDA context, cuDNN and oneDNN kernel choice
    sync()
    t0 = time.perf_counter()
    encode_windows(model, bank, prev, cur, batch)
    sync()
    seconds = time.perf_counter() - t0
    return {"frames": len(cur), "fps": len(cur) / seconds, "batch": batch, "slots": model.config.num_slots,
            "resolution": model.config.resolution}


def measure(what: list[str]) -> int:
    """--measure device DEVICE | savi DATASET CHECKPOINT DEVICE | latency DATASET CARFORMER DEVICE SAVI FRAMES:
    what a measuring child runs; prints its figures as one JSON line."""
    if what[0] == "device":
        out = measure_device(what[1])
    elif what[0] == "savi":
        out = measure_savi(*what[1:4])
    else:
        from bevkit.eval.timing import measure as agent_step
        ds, carformer, device, savi, frames = what[1:6]
        out = agent_step(Path(ds), Path(carformer), Path(savi), frames=int(frames), device=device)
    print(json.dumps(out))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cpu", action="store_true", help="the same steps at tiny sizes on the CPU (no GPU needed)")
    ap.add_argument("--dataset", help="a rasterised, tokenised dataset to copy and use, best a few thousand frames "
                                       "[default: make a small one]")
    ap.add_argument("--steps", type=int, help=f"CarFormer optimizer steps, at least [default: "
                                              f"{SIZES['cuda'].steps}; --cpu: {SIZES['cpu'].steps}]")
    ap.add_argument("--budget", type=float, default=540.0,
                    help="[s] every step must end within this; one still running then fails [default: 540]")
    ap.add_argument("--measure", nargs="+", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.steps is not None and a.steps < 1:
        ap.error("--steps must be >= 1")
    try:
        return measure(a.measure) if a.measure else check(a)
    except KeyboardInterrupt:  # the running step's processes are ended, the temporary folder removed
        print("gpu-check: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
