"""Failed work, as every command reports it: which tasks failed and why, one line per cause.

A stage whose task raised keeps going with the others and returns the failures in its
summary's `errors`; the command then exits 1 (`bevkit.cli.report`). The failed tasks have
written nothing that marks them done, so the next run of the same command retries them.
"""
from __future__ import annotations


class TaskFailure(str):
    """One failed task, as the line `TASK: CAUSE` (a str: summaries and pipeline results keep
    plain lists of lines), with its two parts beside it for grouping by cause."""

    task: str
    cause: str

    def __new__(cls, task: str, cause: str) -> "TaskFailure":
        self = super().__new__(cls, f"{task}: {cause}")
        self.task, self.cause = task, cause
        return self

    def __getnewargs__(self) -> tuple[str, str]:  # pickled across worker processes
        return self.task, self.cause


def task_failure(task: str, exc: BaseException) -> TaskFailure:
    """The failure of `task` that raised `exc`: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return TaskFailure(task, f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")[:500])


def _parts(error: str) -> tuple[str, str]:
    if isinstance(error, TaskFailure):
        return error.task, error.cause
    task, sep, cause = str(error).partition(": ")
    return (task, cause) if sep else ("", task)


def by_cause(errors: list[str], shown: int = 3) -> list[str]:
    """One line per distinct cause, in the order first seen: the cause, then the tasks that
    failed with it (the first `shown` named, the rest counted)."""
    groups: dict[str, list[str]] = {}
    for error in errors:
        task, cause = _parts(error)
        groups.setdefault(cause, []).append(task)
    lines = []
    for cause, tasks in groups.items():
        named = [t for t in tasks if t]
        who = ", ".join(named[:shown]) + (f" and {len(named) - shown} more" if len(named) > shown else "")
        lines.append(f"{cause}" + (f"  ({who})" if who else ""))
    return lines


def failure_report(errors: list[str], unit: str = "task") -> list[str]:
    """What a command prints on stderr when some of its work failed."""
    n = len(errors)
    head = (f"bevkit: error: {n} {unit}{'s' if n != 1 else ''} failed; what else was done is kept, "
            f"and the same command retries the failed ones:")
    return [head, *("  " + line for line in by_cause(errors))]


__all__ = ["TaskFailure", "by_cause", "failure_report", "task_failure"]
