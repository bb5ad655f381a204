import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


class Unpicklable(Exception):
    def __init__(self, message):
        super().__init__(message)
        self.callback = lambda: None  # what pickling an exception's state cannot take


def raise_unpicklable(x):
    raise Unpicklable(f"task {x} went wrong")


def test_a_worker_exception_that_cannot_be_pickled_comes_back_by_name_and_message():
    ex = LocalExecutor(2)
    try:
        out = dict(ex.map_unordered(raise_unpicklable, [1, 2]))
    finally:
        ex.shutdown()
    assert isinstance(out[1], RuntimeError) and str(out[1]) == "Unpicklable: task 1 went wrong"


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


NAPPER = '''
import os, sys, time
from pathlib import Path

def nap(folder):
    Path(folder, str(os.getpid())).touch()
    time.sleep(120)

if __name__ == "__main__":
    from bevkit.cli import interrupt_on_sigterm
    from bevkit.executor import LocalExecutor
    interrupt_on_sigterm()
    ex = LocalExecutor(2)
    try:
        for _ in ex.map_unordered(nap, [sys.argv[1]] * 4):
            pass
    except KeyboardInterrupt:
        sys.exit(130)
    finally:
        ex.shutdown()
'''


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has stopped
    except FileNotFoundError:
        return False


def test_sigterm_stops_the_command_and_its_workers_at_once(tmp_path):
    import bevkit

    script, pids = tmp_path / "napper.py", tmp_path / "pids"
    script.write_text(NAPPER)
    pids.mkdir()
    here = str(Path(bevkit.__file__).parents[1])  # this checkout's bevkit, installed or not
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, str(script), str(pids)], env=env)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(list(pids.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        workers = [int(p.name) for p in pids.iterdir()]
        assert len(workers) == 2, "the workers did not start"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 130  # as an interrupt, not killed mid-write by the signal
        deadline = time.monotonic() + 10
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(_alive, workers)), "a worker ran on after its parent stopped"
    finally:  # a failure leaves no process behind
        proc.kill()
        for pid in filter(_alive, workers):
            os.kill(pid, signal.SIGKILL)
