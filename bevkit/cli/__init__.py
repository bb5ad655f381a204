"""The `bevkit` command: a thin layer over the Python API.

Every command ends with one of four exit codes (README, "Conventions and exit codes"), all set
here in `main`: 0 everything asked for is done; 1 some work failed (the summary names what and
why, and the stage stays resumable); 2 bad input (one line naming the file or option, nothing
written); 130 interrupted (one line). None of them prints a traceback.
"""
from __future__ import annotations

import signal
import sys

import click

from bevkit.backends.base import SimulationError
from bevkit.cli.group import (StageFailed, UserError, WorkFailed, check_output_dir, cli,  # noqa: F401 (the API)
                              plain_name_option, report, require_dataset)
from bevkit.stores.lock import release_all
from bevkit.stores.manifest import StageConflict
from bevkit.stores.names import BadName
from bevkit.stores.schema import SchemaError

# the commands, imported so that they register with the group
from bevkit.cli import collect as _collect, dagger as _dagger, eval as _eval, eval_models as _eval_models  # noqa: F401
from bevkit.cli import export as _export  # noqa: F401
from bevkit.cli import info as _info, models as _models, rasterize as _rasterize, run as _run, slots as _slots  # noqa: F401
from bevkit.cli import tokenize as _tokenize, train as _train, viz as _viz, vqvae as _vqvae  # noqa: F401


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
    finally:
        release_all()  # the stage locks this command took (bevkit.stores.lock)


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

