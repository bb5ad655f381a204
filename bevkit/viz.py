"""Pictures of what the stages produced: BEV channels in colour beside the SAVi input, their
videos (H.264, for browsers), and the loss curves of a training run."""
from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from bevkit.raster.bev import BEVConfig, CHANNELS
from bevkit.stores.io import atomic_file, atomic_write_png
from bevkit.stores.jsonlog import flat_numbers

# Drawn in this order, later over earlier (RGB).
CHANNEL_COLOURS: dict[str, tuple[int, int, int]] = {
    "road": (70, 70, 70), "route": (40, 70, 150), "lane_markings": (210, 210, 210),
    "vehicles": (0, 190, 255), "pedestrians": (255, 0, 200),
    "light_green": (0, 220, 0), "light_yellow": (255, 220, 0), "light_red": (255, 30, 30)}
EGO_COLOUR = (255, 255, 255)


def colour_bev(bev: np.ndarray, cfg: BEVConfig = BEVConfig()) -> np.ndarray:
    """(8, H, W) 0/1 -> (H, W, 3) uint8 RGB, the ego drawn as a white box."""
    h, w = bev.shape[1:]
    img = np.zeros((h, w, 3), np.uint8)
    for name, colour in CHANNEL_COLOURS.items():
        img[bev[CHANNELS.index(name)].astype(bool)] = colour
    cx, cy = cfg.centre
    k = cfg.pixels_per_metre
    hl, hw = 4.9 / 2 * k, 2.12 / 2 * k  # the ego's size is the same in every backend's record
    cv2.rectangle(img, (int(cx - hw), int(cy - hl)), (int(cx + hw), int(cy + hl)), EGO_COLOUR, -1)
    return img


def frame_tile(bev: np.ndarray, savi: np.ndarray, palette: np.ndarray, scale: int = 2) -> np.ndarray:
    """BEV in colour | SAVi input, side by side, upscaled."""
    tile = np.concatenate([colour_bev(bev), np.full((bev.shape[1], 4, 3), 255, np.uint8), palette[savi]], axis=1)
    return cv2.resize(tile, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


HEADER = 24  # [px] the band above a grid that names its panels


def grid_png(tiles: list[np.ndarray], path: Path, columns: int = 4, labels: list[str] | None = None,
             panels: list[str] | None = None) -> Path:
    """Save tiles (same size) as one PNG grid. `labels` name each tile (drawn in its corner);
    `panels` name the side-by-side pictures every tile is made of, in a band above each grid
    column (a tile of n panels is split into n equal parts)."""
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + columns - 1) // columns
    top = HEADER if panels else 0
    canvas = np.full((top + rows * (h + 6), columns * (w + 6), 3), 255, np.uint8)
    for c in range(columns if panels else 0):
        for k, name in enumerate(panels):
            x = c * (w + 6) + k * w // len(panels) + 4
            cv2.putText(canvas, name, (x, HEADER - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, t in enumerate(tiles):
        r, c = divmod(i, columns)
        y = top + r * (h + 6)
        canvas[y:y + h, c * (w + 6):c * (w + 6) + w] = t
        if labels:
            cv2.putText(canvas, labels[i], (c * (w + 6) + 6, y + 18), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, (255, 255, 255), 1, cv2.LINE_AA)
    path = Path(path)
    atomic_write_png(path, canvas[..., ::-1])
    return path


def episode_video(tiles, path: Path, fps: float = 2.0, crf: int = 18) -> Path:
    """Frames (iterable of same-size RGB tiles) -> an H.264 MP4 in yuv420p, the form every
    browser plays (OpenCV's mp4v, MPEG-4 Part 2, plays in none); the index (moov) goes first so
    that playback starts before the whole file has loaded. Odd sizes are padded to even ones
    (yuv420p halves the chroma planes). Written under a temporary name and renamed into place
    once whole: an interrupted rollout leaves no truncated video."""
    import av  # lazy: only the writers of videos load FFmpeg

    path = Path(path)
    with atomic_file(path) as tmp:
        container, stream = None, None
        try:
            for t in tiles:
                if container is None:
                    container = av.open(str(tmp), mode="w", format="mp4", options={"movflags": "+faststart"})
                    stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
                    stream.height, stream.width = t.shape[0] + t.shape[0] % 2, t.shape[1] + t.shape[1] % 2
                    stream.pix_fmt = "yuv420p"
                    stream.options = {"crf": str(crf)}  # near lossless: thin lane markings stay sharp
                frame = np.pad(t, ((0, stream.height - t.shape[0]), (0, stream.width - t.shape[1]), (0, 0)))
                container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
            if container is not None:
                container.mux(stream.encode())  # flush the frames the encoder holds back
        finally:
            if container is not None:
                container.close()
    return path


def id_colours(ids: np.ndarray, seed: int = 7) -> np.ndarray:
    """Integer id map (H, W) -> RGB (H, W, 3); id 0 black, every other id a fixed random colour."""
    table = np.random.default_rng(seed).integers(60, 256, (int(ids.max()) + 1, 3)).astype(np.uint8)
    table[0] = 0
    return table[ids]


def reconstruction_tiles(model, savi_prev: np.ndarray, savi_cur: np.ndarray, instances: np.ndarray,
                         palette: np.ndarray, size: int = 192) -> list[np.ndarray]:
    """Per frame: SAVi input | reconstruction | per-slot masks (argmax, one colour per slot) |
    ground-truth instances, at the model's resolution, upscaled to `size` px each.

    savi_prev / savi_cur (F, h, w) palette indices at the model's resolution (the clip
    (t - 1, t) the model sees), instances (F, h, w) the ids of frame t."""
    import torch

    pal = torch.from_numpy(palette.astype(np.float32) / 255.0)
    clip = torch.stack([pal[torch.from_numpy(savi_prev.astype(np.int64))],
                        pal[torch.from_numpy(savi_cur.astype(np.int64))]], dim=1).movedim(-1, -3)  # (F, 2, 3, h, w)
    with torch.inference_mode():
        out = model(clip)
    recon = (out["recon"][:, 1].clamp(0, 1).movedim(-3, -1).numpy() * 255).astype(np.uint8)  # (F, h, w, 3)
    slot_ids = out["masks"][:, 1, :, 0].argmax(dim=1).numpy() + 1  # (F, h, w)
    up = lambda img: cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    bar = np.full((size, 4, 3), 255, np.uint8)
    return [np.concatenate([up(palette[s]), bar, up(r), bar, up(id_colours(k)), bar, up(id_colours(g))], axis=1)
            for s, r, k, g in zip(savi_cur, recon, slot_ids, instances)]


NOT_CURVES = {"lr", "grad_norm"}  # numbers of a metrics row that are settings or diagnostics, not curves


def curve_series(rows: list[dict]) -> dict[str, tuple[list[float], list[float]]]:
    """metrics.jsonl rows -> name -> (steps, values) of every number that is not bookkeeping;
    nested tables are flattened ("train/loss", "val/waypoint_l1"). Rows without a step count by
    epoch (CarFormer logs both)."""
    out: dict[str, tuple[list[float], list[float]]] = {}
    for row in rows:
        x = row.get("step", row.get("epoch"))
        if not isinstance(x, (int, float)):
            continue
        for name, value in flat_numbers(row).items():
            if name not in NOT_CURVES:
                xs, ys = out.setdefault(name, ([], []))
                xs.append(float(x))
                ys.append(value)
    return out


def loss_curves(metrics: Path, path: Path) -> Path | None:
    """A run's metrics.jsonl -> PNG: the losses (log scale where all are positive) above the
    other metrics (validation FG-ARI, waypoint L1, ...), against the optimiser step. None (and no
    file) where the log holds no curve yet. Lines the log cannot parse are skipped."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # lazy: only the end of a run plots
    from matplotlib.figure import Figure

    rows = []
    for line in Path(metrics).read_text(errors="replace").splitlines() if Path(metrics).exists() else []:
        try:
            rows.append(json.loads(line))
        except ValueError:  # a last line a kill cut short
            continue
    series = curve_series([r for r in rows if isinstance(r, dict)])
    if not series:
        return None
    losses = {k: v for k, v in series.items() if "loss" in k or k.startswith("train/")}  # CarFormer: its loss parts
    others = {k: v for k, v in series.items() if k not in losses}
    groups = [g for g in (losses, others) if g]
    fig = Figure(figsize=(8, 3.2 * len(groups)), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    for i, group in enumerate(groups):
        ax = fig.add_subplot(len(groups), 1, i + 1)
        for name, (xs, ys) in sorted(group.items()):
            ax.plot(xs, ys, label=name, marker="." if len(xs) < 30 else None)
        if group is losses and all(y > 0 for _, ys in group.values() for y in ys):
            ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel("loss" if group is losses else "metric")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(Path(metrics).parent.name)
    path = Path(path)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return path
