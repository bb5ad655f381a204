"""What every `bevkit` command shares: the click group, the errors that set its exit code
(`bevkit.cli.main`), the end-of-stage report and the checks of a command's dataset and names.
The commands import it; `bevkit.cli` imports the commands (so that they register) and runs
the group."""
from __future__ import annotations

import functools
import os
from pathlib import Path

import click

from bevkit import __version__
from bevkit.failures import failure_report
from bevkit.stages.base import StageResult
from bevkit.stores.dataset import Dataset
from bevkit.stores.names import plain_name
from bevkit.stores.runs import existing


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


def report(result: StageResult, unit: str = "episode") -> None:
    """The end of every stage command: the result's lines, then, where tasks failed, the
    failures grouped by cause on stderr and exit 1 (WorkFailed)."""
    for line in result.lines:
        click.echo(line)
    if result.errors:
        raise WorkFailed(failure_report(list(result.errors), unit))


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


BOOKKEEPING = (".locks", ".manifest.lock")  # what a run killed before its first record leaves


def run_file_option(ctx: click.Context, param: click.Parameter, value):
    """Click callback for a checkpoint path: DATASET/savi/NAME/best.pt of a run made before the
    common file names is found under its old name (`bevkit.stores.runs.existing`)."""
    return None if value is None else existing(value)


def config_options(config_class, table: str, example: str):
    """--config FILE.toml, --set KEY=VALUE and --list-keys for a command whose run is one config
    dataclass (`config_class()` returns it, imported only when used): its keys are those of a
    pipeline's `table`, so that the command and a pipeline record the same run."""
    def list_keys(ctx: click.Context, param: click.Parameter, value: bool) -> None:
        if not value or ctx.resilient_parsing:
            return
        from bevkit.pipeline_config import key_lines
        rows = key_lines(config_class())
        width = max(len(k) for k, *_ in rows)
        for key, kind, default, help in rows:
            click.echo(f"{key:<{width}}  {kind:<15} {default:<18} {help}")
        ctx.exit(0)

    def decorate(f):
        f = click.option("--list-keys", is_flag=True, expose_value=False, is_eager=True, callback=list_keys,
                         help="Print every key with its type, default and help, and exit.")(f)
        f = click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
                         help=f"Set one key (TOML value: --set {example}); repeatable; `--list-keys` shows "
                              f"them all.")(f)
        return click.option("--config", "config_file", type=click.Path(path_type=Path, exists=True, dir_okay=False),
                            metavar="FILE.toml", help=f"Keys from a TOML file (those of a pipeline's {table}).")(f)
    return decorate


def config_from_options(config_class: type, config_file: Path | None, sets: tuple[str, ...], options: dict):
    """The config dataclass of a command with `config_options`: the --config file's keys, then
    the named options given (None: not given), then each --set; a bad key or value is a
    UserError naming the key where it is known."""
    from bevkit.pipeline_config import build_dataclass, command_values
    try:
        return build_dataclass(config_class, command_values(config_class, config_file, sets, options))
    except ValueError as e:
        raise UserError(keyed(e)) from None


def keyed(e: ValueError) -> str:
    """A bad value's message, after the key it is about where it names one (a ConfigError)."""
    return f"{e.key}: {e}" if getattr(e, "key", None) else str(e)


def build_stage(kind: type, values: dict):
    """The stage a command runs, built from its options as a pipeline builds it from its table
    (`Stage.from_values`: the same keys and checks); a bad value is a UserError naming its key."""
    try:
        return kind.from_values(values)
    except ValueError as e:
        raise UserError(keyed(e)) from None


def executor_options(f):
    """--executor and --ray-address for a command whose work is per-episode tasks: the command
    runs under that executor (`bevkit.executor.using`). Without Ray installed, `--executor ray`
    is refused with the line that installs it."""
    @click.option("--executor", type=click.Choice(["local", "ray"]), default=None,
                  help="Where the episodes run: local processes, or tasks on a Ray cluster "
                       "(pip install 'bevkit[ray]'; the dataset on a filesystem every node shares) "
                       "[default: local].")
    @click.option("--ray-address", metavar="ADDR",
                  help="The Ray cluster to join [default: RAY_ADDRESS if set, else the one `ray start` runs on "
                       "this machine, else a Ray of its own here].")
    @functools.wraps(f)
    def command(*args, executor: str | None, ray_address: str | None, **kwargs):
        from bevkit.executor import using
        with using(executor_spec(executor, ray_address)):
            return f(*args, **kwargs)
    return command


def executor_spec(kind: str | None, address: str | None, default=None):
    """The ExecutorSpec of --executor / --ray-address (`default` where neither is given)."""
    from bevkit.executor import ExecutorSpec
    if kind is None and address is None and default is not None:
        return default
    try:
        return ExecutorSpec(kind or ("ray" if address else "local"), address)
    except (ValueError, ImportError) as e:
        raise UserError(str(e)) from None


def log_option(f):
    """--log jsonl|tensorboard, for a command that trains a model."""
    return click.option("--log", "log_to", type=click.Choice(["jsonl", "tensorboard"]), default="jsonl",
                        show_default=True, help="Training curves: RUN/metrics.jsonl (always); tensorboard: also "
                        "TensorBoard events in RUN/tensorboard/ (needs the `tensorboard` extra).")(f)


def tensorboard_wanted(log_to: str) -> bool:
    """Whether --log asks for TensorBoard; a UserError (exit 2, before any work) where it does
    and the package is missing."""
    if log_to != "tensorboard":
        return False
    from bevkit.stores.jsonlog import MissingTensorBoard, check_tensorboard
    try:
        check_tensorboard()
    except MissingTensorBoard as e:
        raise UserError(str(e)) from None
    return True


def check_output_dir(path: Path) -> None:
    """Refuse what cannot hold a dataset: files, folders we cannot write (tried for real,
    since permission bits say little to root), non-empty folders that are not datasets."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path} exists and is not a folder")
    if path.exists() and any(p.name not in BOOKKEEPING for p in path.iterdir()) and not Dataset(path).exists():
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


def require_dataset(path: Path) -> None:
    """A command that reads a dataset refuses a folder without one, in one line."""
    if not Dataset(path).exists():
        raise UserError(f"{path} holds no bevkit dataset (no manifest.json)")
