"""Pictures of what the stages produced: BEV channels in colour beside the SAVi input."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bevkit.raster.bev import BEVConfig, CHANNELS
from bevkit.stores.io import atomic_file, atomic_write_png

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


def grid_png(tiles: list[np.ndarray], path: Path, columns: int = 4, labels: list[str] | None = None) -> Path:
    """Save tiles (same size) as one PNG grid."""
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + columns - 1) // columns
    canvas = np.full((rows * (h + 6), columns * (w + 6), 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, columns)
        canvas[r * (h + 6):r * (h + 6) + h, c * (w + 6):c * (w + 6) + w] = t
        if labels:
            cv2.putText(canvas, labels[i], (c * (w + 6) + 6, r * (h + 6) + 18), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, (255, 255, 255), 1, cv2.LINE_AA)
    path = Path(path)
    atomic_write_png(path, canvas[..., ::-1])
    return path


def episode_video(tiles, path: Path, fps: float = 2.0) -> Path:
    """Frames (iterable of same-size RGB tiles) -> MP4, written under a temporary name and
    renamed into place once whole: an interrupted rollout leaves no truncated video."""
    path = Path(path)
    with atomic_file(path, keep_suffix=True) as tmp:  # OpenCV picks the container by the suffix
        writer = None
        try:
            for t in tiles:
                if writer is None:
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (t.shape[1], t.shape[0]))
                    if not writer.isOpened():
                        raise OSError(f"could not open a video writer for {path}")
                writer.write(np.ascontiguousarray(t[..., ::-1]))
        finally:
            if writer is not None:
                writer.release()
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
