"""Failed work is reported one line per cause, naming the tasks."""
from __future__ import annotations

import pickle

from bevkit.failures import TaskFailure, by_cause, failure_report, task_failure


def test_failures_are_grouped_by_cause_in_the_order_first_seen():
    errors = [task_failure(f"ep{i}", OSError("disk full")) for i in range(5)]
    errors.insert(1, task_failure("ep9", ValueError("bad table\nsecond line")))
    assert by_cause(errors) == ["OSError: disk full  (ep0, ep1, ep2 and 2 more)", "ValueError: bad table  (ep9)"]
    report = failure_report(errors, "episode")
    assert report[0].startswith("bevkit: error: 6 episodes failed") and len(report) == 3


def test_a_failure_is_its_line_and_crosses_process_boundaries():
    f = TaskFailure("grid-r000-s00", "SimulationError: no route")
    assert f == "grid-r000-s00: SimulationError: no route"
    back = pickle.loads(pickle.dumps(f))
    assert (back.task, back.cause) == (f.task, f.cause)
    assert by_cause(["ep1: RuntimeError: x", "plain message"]) == ["RuntimeError: x  (ep1)", "plain message"]
