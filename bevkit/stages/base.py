"""What every stage shares: the result it returns, the context it runs in, and the stage
object's shape.

A stage is one config dataclass (validated in its `__post_init__`, the one place for its
rules) wrapped in a `Stage` object that knows the stage's manifest record, the parameters it
records there, how it runs, what it leaves in the dataset and the figures of the stage table.
`bevkit run` and the stage's own command both build the stage with `from_values` (a
pipeline table's keys, or the command's options under the same names), so validation exists
once.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar

from bevkit.pipeline_config import Key, build_dataclass, dataclass_keys


@dataclass
class StageResult:
    """What a stage's run returns: the summary lines to print, the per-item errors (any error
    means the stage failed; what succeeded stays on disk and resumes next time), and the counts
    its manifest entry records."""
    lines: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    counts: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RunContext:
    workers: int = 1  # parallel simulations / rasterisations (one process each)
    force: bool = False  # discard what the dataset holds of this stage first
    progress: bool = True
    changed: tuple[str, ...] | None = None  # with force for changed parameters: the keys that changed
    requested: bool = False  # with force: the user asked for it (--force STAGE), not the stages before
    # the stages this run of the pipeline ran before this one: (name, the parameters it was
    # redone for, None where it ran for any other reason)
    ran_before: tuple[tuple[str, tuple[str, ...] | None], ...] = ()
    log: Callable[..., None] = field(default=lambda *_: None, compare=False)  # a stage's running commentary


HashOf = Callable[[str], str]  # stage name -> the parameters hash that stage of the pipeline records


class Stage:
    """One stage over one config. Subclasses set `name`, `config_class`, `requires` and `unit`,
    and define `record`, `params`, `run`, `figures` and (where a complete stage leaves files)
    `outputs`."""
    name: ClassVar[str]
    config_class: ClassVar[type]
    requires: ClassVar[tuple[str, ...]] = ()  # stages whose outputs it reads: before it in a pipeline
    unit: ClassVar[str] = "episode"  # what one of its per-item errors is about
    # whether a pipeline may hold several (`[[NAME]]`, one table per store it makes)
    repeatable: ClassVar[bool] = False

    def __init__(self, config: Any):
        self.config = config
        # its name in a pipeline: the stage's, or its record where the pipeline holds several
        self.step: str = self.name

    @classmethod
    def keys(cls) -> dict[str, Key]:
        """The keys of its pipeline table, with their types."""
        return dataclass_keys(cls.config_class)

    @classmethod
    def from_values(cls, values: dict) -> "Stage":
        """Typed values (only the keys given) -> the stage; ValueError (ConfigError naming the
        key where it is known) for a bad value."""
        return cls(build_dataclass(cls.config_class, values))

    def record(self) -> str:
        """Its entry's name in the manifest (e.g. "rasterize:bev")."""
        return self.name

    def params(self, hash_of: HashOf) -> dict:
        """The parameters its manifest entry records, exactly as its run records them;
        `hash_of(stage)` gives an earlier stage's parameters hash where they name their inputs."""
        raise NotImplementedError

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        """Do or resume the work into dataset `root`; leaves the manifest entry "complete" when
        everything is done."""
        raise NotImplementedError

    def outputs(self, root: Path) -> list[Path]:
        """What a complete stage leaves in the dataset: one that is gone (deleted by hand)
        makes the stage, and so the stages after it, run again."""
        return []

    @staticmethod
    def figures(entry: dict) -> str:
        """Its manifest entry (params, counts, ...) -> the key figures of the stage table."""
        return "-"


def number(value: Any, digits: int = 3) -> str:
    """A count of a manifest entry as the stage table prints it ("-" where it is missing)."""
    return f"{value:.{digits}f}" if isinstance(value, (int, float)) and value == value else "-"


def vs_constant_velocity(l1: float, cv: float) -> str:
    """"12% below CV": a waypoint L1 against constant velocity's."""
    pct = 100 * (1 - l1 / cv)
    return f"{abs(pct):.0f}% {'below' if pct >= 0 else 'above'}"
