"""`bevkit models`: the shipped models (list, package)."""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, cli, plain_name_option, require_dataset


@cli.group("models")
def models() -> None:
    """Models shipped with bevkit: drive one with `bevkit eval drive DATASET --checkpoint
    pretrained:NAME` on any dataset folder (it brings its own raster settings and SAVi)."""


@models.command("list")
def list_cmd() -> None:
    """Each shipped model: what it reads, the data it was trained on, its validation waypoint
    error and its recorded drives."""
    from bevkit.agent.pretrained import available, resolve, search_path

    names = available()
    if not names:
        click.echo(f"no shipped models under {', '.join(map(str, search_path()))}")
    for name in names:
        m = resolve(name)
        r = m.record
        val = (r["run"].get("val") or {}).get("waypoint_l1")
        stages = r["data"]["stages"]
        towns = ", ".join((stages.get("collect") or {}).get("towns", [])) or "?"
        reads = r["representation"] + (" (attributes read off SAVi slots)" if m.savi and
                                        r["representation"] == "attributes" else "")
        l1 = f", val waypoint L1 {val:.2f} m" if val is not None else ""
        click.echo(f"pretrained:{name}  {reads}, run {r['run']['name']} of dataset {r['data']['dataset']} "
                   f"(towns {towns}){l1}")
        if r.get("description"):
            click.echo(f"  {r['description']}")
        for d in r.get("drives", []):
            bench = d["benchmark"]["name"] if isinstance(d["benchmark"], dict) else d["benchmark"]
            click.echo(f"  {bench}: "
                       f"DS {d['DS']['mean']:.1f} ± {d['DS']['std']:.1f}, RC {d['RC']['mean']:.1f}, "
                       f"IS {d['IS']['mean']:.3f} ({d['runs']} runs)")
        click.echo(f"  made by bevkit {r['made_by']}, {m.folder}")


@models.command("package")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.argument("run")
@click.option("--name", callback=plain_name_option, required=True, help="The shipped model's name (pretrained:NAME).")
@click.option("--description", default="", help="One line saying what the model is.")
@click.option("--out", type=click.Path(path_type=Path), help="Folder of shipped models [default: the package's].")
def package_cmd(dataset: Path, run: str, name: str, description: str, out: Path | None) -> None:
    """Package the CarFormer run DATASET/carformer/RUN as a shipped model: its best.pt, the
    SAVi of a slot-reading run, a probe (a few test samples with the model's answers, checked
    whenever it loads), and a record of the data, pipeline and drives that made it."""
    from bevkit.agent.pretrained import PACKAGED, package
    from bevkit.stores.schema import SchemaError

    require_dataset(dataset)
    try:
        m = package(dataset, run, name, description, folder=out or PACKAGED)
    except (SchemaError, ValueError, FileNotFoundError) as e:
        raise UserError(str(e).splitlines()[0]) from None
    size = sum(p.stat().st_size for p in m.folder.iterdir()) / 2**20
    click.echo(f"pretrained:{m.name}: {', '.join(sorted(m.record['files']))} ({size:.1f} MiB) -> {m.folder}")
