"""`bevkit viz`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, cli, plain_name_option, run_file_option
from bevkit.stores.dataset import Dataset


@cli.command()
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--episode", help="Episode id (default: the first).")
@click.option("--bev", "store", callback=plain_name_option, default="bev", show_default=True,
              help="BEV store to draw: DATASET/NAME.")
@click.option("--frames", "n_frames", type=click.IntRange(min=1), default=12, show_default=True,
              help="Frames in the PNG grid, evenly spread over the episode.")
@click.option("--video", is_flag=True, help="Also write an MP4 of the whole episode (2 fps, H.264 yuv420p: plays "
                                           "in a browser).")
@click.option("--checkpoint", type=click.Path(path_type=Path), callback=run_file_option,
              help="A SAVi checkpoint: draw input | reconstruction | slot masks | true instances instead.")
@click.option("--out", type=click.Path(path_type=Path), help="Output folder (default DATASET/viz).")
def viz(dataset: Path, episode: str | None, store: str, n_frames: int, video: bool, checkpoint: Path | None,
        out: Path | None) -> None:
    """Draw an episode's BEV (channels in colour, ego in white) beside its SAVi input: a PNG
    grid of frames, and with --video an MP4 of every frame. With --checkpoint, SAVi's view of
    the same frames: its input, its reconstruction, the per-slot masks (argmax of the alphas,
    one colour per slot) and the ground-truth instances."""
    import numpy as np

    from bevkit.raster.store import BEVStore
    from bevkit.stores.schema import SchemaError
    from bevkit.viz import episode_video, frame_tile, grid_png

    try:
        bev_store = BEVStore(dataset, store)
    except SchemaError as e:
        raise UserError(str(e)) from None
    if not bev_store.episodes:
        raise UserError(f"{bev_store.dir} holds no rasterised episodes")
    episode = episode or bev_store.episodes[0]
    if episode not in bev_store.episodes:
        raise UserError(f"no episode {episode!r} in {bev_store.dir} (e.g. {bev_store.episodes[0]})")
    out = out or Dataset(dataset).viz_dir
    count = bev_store.frames(episode)
    idx = np.unique(np.linspace(0, count - 1, min(n_frames, count)).round().astype(int))
    palette = bev_store.palette
    if checkpoint is not None:
        _reconstructions(bev_store, episode, idx, checkpoint, out)
        return
    data = bev_store.read(episode, idx, ("bev", "savi"))
    tiles = [frame_tile(b, s, palette) for b, s in zip(data["bev"], data["savi"])]
    png = grid_png(tiles, out / f"{episode}.{store}.png", labels=[f"frame {i}" for i in idx],
                   panels=["BEV (channels in colour, ego white)", "SAVi input"])
    click.echo(f"wrote {png}")
    if video:
        chunk = 64

        def all_tiles():
            for start in range(0, count, chunk):
                d = bev_store.read(episode, slice(start, start + chunk), ("bev", "savi"))
                yield from (frame_tile(b, s, palette) for b, s in zip(d["bev"], d["savi"]))

        click.echo(f"wrote {episode_video(all_tiles(), out / f'{episode}.{store}.mp4')}")


def _reconstructions(bev_store, episode: str, idx, checkpoint: Path, out: Path) -> None:
    import numpy as np

    from bevkit.slots.grid import downsample
    from bevkit.slots.model import load_checkpoint
    from bevkit.viz import grid_png, reconstruction_tiles

    if not checkpoint.exists():
        raise UserError(f"{checkpoint}: no such SAVi checkpoint")
    model = load_checkpoint(checkpoint)[0].eval()  # a file that is not one: one line, exit 2
    size = int(bev_store.group(episode).attrs["height"])
    s = size // model.config.resolution
    if size % model.config.resolution:
        raise UserError(f"the model's {model.config.resolution} px does not divide the BEV size {size}")
    prev = downsample(bev_store.read(episode, np.maximum(idx - 1, 0), ("savi",))["savi"], s)
    cur = bev_store.read(episode, idx, ("savi", "instances"))
    tiles = reconstruction_tiles(model, prev, downsample(cur["savi"], s), downsample(cur["instances"], s),
                                 bev_store.palette)
    png = grid_png(tiles, out / f"{episode}.savi.png", columns=2, labels=[f"frame {i}" for i in idx],
                   panels=["input", "reconstruction", "slot masks", "true instances"])
    click.echo(f"wrote {png} (input | reconstruction | slot masks | true instances)")
