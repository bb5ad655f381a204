"""The `bevkit` command: a thin layer over the Python API.

Every command ends with one of four exit codes (README, "Conventions and exit codes"), all set
here in `main`: 0 everything asked for is done; 1 some work failed (the summary names what and
why, and the stage stays resumable); 2 bad input (one line naming the file or option, nothing
written); 130 interrupted (one line). None of them prints a traceback.
"""
from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import click

from bevkit import __version__
from bevkit.backends.base import SimulationError
from bevkit.failures import failure_report
from bevkit.stores.manifest import StageConflict
from bevkit.stores.names import BadName, plain_name
from bevkit.stores.schema import SchemaError


class UserError(click.ClickException):
    """Bad input: a file or option that cannot be used as given. Exit 2."""
    exit_code = 2


class StageFailed(click.ClickException):
    """Some of the work asked for failed; what was done is kept. Exit 1."""
    exit_code = 1


class WorkFailed(Exception):
    """Some tasks of a stage failed: `lines` name them, grouped by cause. Exit 1."""

    def __init__(self, lines: list[str]):
        super().__init__(lines[0] if lines else "")
        self.lines = lines


def report(summary, unit: str = "episode") -> None:
    """The end of every stage command: the summary's lines, then, where tasks failed, the
    failures grouped by cause on stderr and exit 1 (WorkFailed)."""
    for line in summary.lines():
        click.echo(line)
    errors = list(getattr(summary, "errors", None) or [])
    if errors:
        raise WorkFailed(failure_report(errors, unit))


def plain_name_option(ctx: click.Context, param: click.Parameter, value):
    """Click callback for an option naming a run, round or store: one plain folder name inside
    the dataset (`bevkit.stores.names`), refused before any work otherwise."""
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if v is not None:
            try:
                plain_name(v, "")
            except ValueError as e:
                raise click.BadParameter(str(e).strip(), ctx=ctx, param=param) from None
    return value


def check_output_dir(path: Path) -> None:
    """Refuse what cannot hold a dataset: files, folders we cannot write (tried for real,
    since permission bits say little to root), non-empty folders that are not datasets."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path} exists and is not a folder")
    if path.exists() and any(path.iterdir()) and not (path / "manifest.json").exists():
        raise UserError(f"{path} is not empty and holds no bevkit dataset; choose another output folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".bevkit-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(f"cannot write to {path}: {e.strerror or e}") from None


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="bevkit")
def cli() -> None:
    """bevkit: open traffic simulators -> a CarFormer research pipeline.

    Each command is one stage; `bevkit COMMAND --help` explains it.
    """


def main(argv: list[str] | None = None) -> int:
    try:
        rv = cli.main(args=argv, prog_name="bevkit", standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except click.exceptions.Exit as e:
        return e.exit_code
    except click.UsageError as e:  # bad option or value: one line, exit 2
        cmd = e.ctx.command_path if e.ctx else "bevkit"
        click.echo(f"{cmd}: error: {e.format_message()}", err=True)
        return 2
    except click.ClickException as e:
        click.echo(f"bevkit: error: {e.format_message()}", err=True)
        return e.exit_code
    except WorkFailed as e:
        for line in e.lines:
            click.echo(line, err=True)
        return 1
    except (BadName, StageConflict, SchemaError) as e:  # bad input a command did not catch itself
        click.echo(f"bevkit: error: {one_line(e)}", err=True)
        return 2
    except (OSError, SimulationError) as e:  # disk full, a simulator that cannot start: no traceback either
        click.echo(f"bevkit: error: {one_line(e)}", err=True)
        return 1
    except (KeyboardInterrupt, click.exceptions.Abort):
        click.echo("\nbevkit: interrupted; run the same command again to resume", err=True)
        return 130


def one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def interrupt_on_sigterm() -> None:
    """`kill` (SIGTERM: what `timeout` and job schedulers send) ends a command as Ctrl-C does:
    its stage record stays resumable and its worker processes stop with it."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, interrupt)


def entry() -> None:
    interrupt_on_sigterm()
    sys.exit(main())


from bevkit.cli import collect as _collect, info as _info, rasterize as _rasterize, run as _run, slots as _slots, tokenize as _tokenize, viz as _viz, vqvae as _vqvae, eval as _eval  # noqa: E402,F401,E501
from bevkit.cli import train as _train  # noqa: E402,F401
from bevkit.cli import eval_models as _eval_models  # noqa: E402,F401
from bevkit.cli import dagger as _dagger  # noqa: E402,F401
