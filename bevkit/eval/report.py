"""Eval results on disk: JSON (everything), Markdown (the tables), PNG (DS / RC / IS per variant).

    DATASET/results/drive-BENCHMARK-VARIANT.json   one evaluation, every episode
    DATASET/results/drive-BENCHMARK-VARIANT.md     its tables and the command that made it
    DATASET/results/drive-BENCHMARK.md             all variants evaluated on BENCHMARK so far
    DATASET/results/drive-BENCHMARK.png            their DS / RC / IS bars (mean +- std)

The plot is drawn with OpenCV, a dependency already (matplotlib is not one).
"""
from __future__ import annotations

import math
import textwrap
from pathlib import Path

import cv2
import numpy as np

from bevkit.stores.dataset import Dataset
from bevkit.stores.io import atomic_write_bytes, atomic_write_json, atomic_write_png, read_json

METRICS = ("DS", "RC", "IS")


def _pm(d: dict, scale: float = 1.0, digits: int = 1) -> str:
    if not d or d.get("n", 0) == 0 or math.isnan(d["mean"]):
        return "-"
    return f"{d['mean'] * scale:.{digits}f} ± {d['std'] * scale:.{digits}f}"


def markdown(result: dict) -> str:
    b, s = result["benchmark"], result["summary"]
    cfg = result["config"]
    lines = [f"# Closed-loop driving: {result['variant']} on {b['name']}", "",
             f"{b['description']}.", "",
             f"Command: `{result['command']}`" if result.get("command") else "", "",
             f"Policy `{cfg['policy']}`" + (f", checkpoint `{cfg['checkpoint']}`" if cfg.get("checkpoint") else "")
             + (f" (sha256 {result['checkpoint_sha']}…)" if result.get("checkpoint_sha") else "")
             + f", creeping {'on' if cfg['creep'] else 'off'}, {s['runs']} run(s), {s['episodes']} episodes"
             + (f", **{s['errors']} failed to run**" if s["errors"] else "")
             + f"; wall time {result['wall_time']:.0f} s; scorer {result.get('scorer', 1)} "
             "(`bevkit.metrics.driving.SCORER_VERSION`).", ""]
    for w in result.get("warnings", []):
        lines += [f"> warning: {w}", ""]
    lines += ["| | DS | RC | IS |", "|---|---|---|---|",
              f"| mean ± std over runs | {_pm(s['DS'])} | {_pm(s['RC'])} | {_pm(s['IS'], digits=3)} |", ""]
    paper = result.get("paper")
    if paper:
        ds, rc, is_ = _paper_figures(paper)
        lines += [f"The paper's row of this setting ({paper['label']}, CARLA Longest6, 3 runs): DS {ds}, "
                  f"RC {rc}, IS {is_}.", ""]
    lines += ["## Per route (mean ± std over runs)", "",
              "| route | town | length [m] | DS | RC | IS | terminations | infractions | creeps |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in result["per_route"]:
        lines.append(f"| {r['route_id']} | {r['town']} | {r['length']:.0f} | {_pm(r['DS'])} | {_pm(r['RC'])} | "
                     f"{_pm(r['IS'], digits=3)} | {', '.join(r['terminations'])} | {r['infractions']} | {r['creeps']} |")
    k = result["per_km"]
    lines += ["", f"## Infractions and failures per km ({k['km_driven']:.2f} km driven)", "",
              "| kind | count | per km |", "|---|---|---|"]
    for name, per in k["per_km"].items():
        lines.append(f"| {name} | {k['counts'][name]} | {per:.3f} |")
    lines.append(f"| outside route lanes [km] | {k['counts']['outside_route_km']:.3f} | |")
    errors = [e for e in result["episodes"] if e["status"] != "ok"]
    if errors:
        lines += ["", "## Episodes that failed to run (scored DS 0)", ""]
        lines += [f"- {e['route_id']} run {e['run']}: {e['error']}" for e in errors]
    return "\n".join(lines) + "\n"


def variant_table(results: list[dict]) -> str:
    b = results[0]["benchmark"]
    lines = [f"# Closed-loop driving on {b['name']}", "", f"{b['description']}.", "",
             "| variant | DS | RC | IS | runs | paper, CARLA Longest6: DS / RC / IS (row) | command |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        s = r["summary"]
        lines.append(f"| {r['variant']} | {_pm(s['DS'])} | {_pm(s['RC'])} | {_pm(s['IS'], digits=3)} | {s['runs']} | "
                     f"{_paper(r.get('paper'))} | `{r.get('command', '')}` |")
    return "\n".join(lines) + "\n"


def _paper_figures(row: dict) -> tuple[str, str, str]:
    """DS, RC and IS of a paper row (`bevkit.eval.paper`), each "mean ± std"."""
    return tuple(f"{row[k][0]:.{d}f} ± {row[k][1]:.{d}f}" for k, d in (("DS", 1), ("RC", 1), ("IS", 2)))


def _paper(row: dict | None) -> str:
    """The paper's figures of the drive's setting, or "-"."""
    return f"{' / '.join(_paper_figures(row))} ({row['label']})" if row else "-"


LABEL_WIDTH, LABEL_LINES = 16, 3  # [characters] that fit under a variant's bars, [lines] per label


def label_lines(variant: str) -> list[str]:
    """A variant's name broken at its hyphens into lines that fit under its bars: one line cut to
    width would drop the end of carformer-slot-attributes-cpu-reference-d2 and its like."""
    lines = textwrap.wrap(variant, LABEL_WIDTH, break_on_hyphens=True)
    if len(lines) > LABEL_LINES:  # the end stays: it is where runs of one recipe differ (-d1, -d2)
        rest = "".join(lines[LABEL_LINES - 1:])
        lines = lines[:LABEL_LINES - 1] + [".." + rest[-(LABEL_WIDTH - 2):]]
    return lines


def bar_plot(results: list[dict], path: Path) -> Path:
    """Grouped bars: per variant DS, RC (0..100) and IS x 100, whiskers at +- std."""
    colours = {"DS": (200, 90, 40), "RC": (70, 160, 60), "IS": (40, 120, 220)}  # BGR
    n = len(results)
    group = 3 * 34 + 30  # [px] width per variant
    left, top, height = 60, 40, 300
    w, h = max(left + n * group + 20, 420), top + height + 40 + 16 * LABEL_LINES + 40
    img = np.full((h, w, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for v in range(0, 101, 20):  # y axis, 0..100
        y = top + height - int(v / 100 * height)
        cv2.line(img, (left - 5, y), (w - 10, y), (225, 225, 225), 1)
        cv2.putText(img, str(v), (left - 40, y + 5), font, 0.45, (80, 80, 80), 1, cv2.LINE_AA)
    for i, r in enumerate(results):
        x0 = left + i * group + 15
        for j, m in enumerate(METRICS):
            d = r["summary"][m]
            scale = 100.0 if m == "IS" else 1.0
            mean, std = (d["mean"] * scale, d["std"] * scale) if d["n"] else (0.0, 0.0)
            x = x0 + j * 34
            y = top + height - int(np.clip(mean, 0, 100) / 100 * height)
            cv2.rectangle(img, (x, y), (x + 28, top + height), colours[m], -1)
            lo = top + height - int(np.clip(mean - std, 0, 100) / 100 * height)
            hi = top + height - int(np.clip(mean + std, 0, 100) / 100 * height)
            cv2.line(img, (x + 14, lo), (x + 14, hi), (0, 0, 0), 1)
            cv2.putText(img, f"{mean:.0f}", (x + 2, y - 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for k, line in enumerate(label_lines(r["variant"])):
            cv2.putText(img, line, (x0, top + height + 20 + 16 * k), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    for j, m in enumerate(METRICS):  # legend
        cv2.rectangle(img, (left + j * 110, h - 35), (left + j * 110 + 14, h - 21), colours[m], -1)
        cv2.putText(img, m + (" x100" if m == "IS" else ""), (left + j * 110 + 20, h - 23), font, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(img, f"{results[0]['benchmark']['name']}: mean +- std over runs", (left, 25), font, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    path = Path(path)
    atomic_write_png(path, img)
    return path


def write_results(root: Path, result: dict) -> dict[str, Path]:
    """Write one evaluation's JSON and Markdown, then refresh the benchmark's variant table and plot."""
    ds = Dataset(root)
    ds.results_dir.mkdir(parents=True, exist_ok=True)
    bench = result["benchmark"]["name"]
    paths = {"json": ds.drive_result(bench, result["variant"]), "markdown": ds.drive_result(bench, result["variant"], ".md")}
    atomic_write_json(paths["json"], result)
    atomic_write_bytes(paths["markdown"], markdown(result).encode())
    everything = []
    for p in ds.drive_results(bench):
        try:
            d = read_json(p)
        except (OSError, ValueError):
            continue
        # the same definition, not only the name: a result from before a benchmark's routes changed is left out;
        # so is one scored by an earlier DrivingScorer (bevkit.metrics.driving.SCORER_VERSION), not comparable
        same_scorer = d.get("scorer", 1) == result.get("scorer", 1)
        if d.get("benchmark") == result["benchmark"] and "summary" in d and same_scorer:
            everything.append(d)
    table = ds.drive_summary(bench)
    atomic_write_bytes(table, variant_table(everything).encode())
    plot = bar_plot(everything, ds.drive_summary(bench, ".png"))
    return {**paths, "table": table, "plot": plot}
