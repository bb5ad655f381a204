import os

import pytest

from bevkit.executor import InlineExecutor, LocalExecutor, make_executor


def square_or_crash(arg):
    x, marker = arg
    if x == 3 and not os.path.exists(marker):  # the first time only: the process dies
        open(marker, "w").close()
        os._exit(1)
    if x == 5:
        raise ValueError("bad task")
    return x * x


def test_local_executor_survives_a_dying_worker_and_reports_task_errors(tmp_path):
    marker = str(tmp_path / "crashed")
    ex = LocalExecutor(2)
    try:
        out = {t[0]: r for t, r in ex.map_unordered(square_or_crash, [(i, marker) for i in range(8)])}
    finally:
        ex.shutdown()
    assert os.path.exists(marker)  # the crash did happen
    assert sorted(out) == list(range(8))  # every task reported exactly once
    assert isinstance(out[5], ValueError)
    assert all(out[i] == i * i for i in range(8) if i != 5)


def test_inline_executor_yields_exceptions_as_results(tmp_path):
    marker = str(tmp_path / "never")
    open(marker, "w").close()
    out = dict(InlineExecutor().map_unordered(square_or_crash, [(4, marker), (5, marker)]))
    assert out[(4, marker)] == 16 and isinstance(out[(5, marker)], ValueError)


def test_make_executor_picks_by_worker_count():
    assert isinstance(make_executor(1), InlineExecutor)
    assert isinstance(make_executor(3), LocalExecutor)
    with pytest.raises(ValueError):
        LocalExecutor(0)
