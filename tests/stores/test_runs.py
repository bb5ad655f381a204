"""Every trained run's file names, and runs made before them (SAVi, VQ-VAE: checkpoint.pt,
log.jsonl, eval.json) still read."""
from __future__ import annotations

from bevkit.stores.runs import BEST, LAST, METRICS, RESULT, adopt, existing, run_file


def test_a_run_file_is_found_under_its_old_name_only_where_the_new_one_is_missing(tmp_path):
    run = tmp_path / "savi" / "old"
    run.mkdir(parents=True)
    assert run_file(run, BEST) == run / "best.pt"  # neither: the new name, for the error to name
    (run / "checkpoint.pt").write_bytes(b"old")
    (run / "eval.json").write_text("{}")
    assert run_file(run, BEST) == run / "checkpoint.pt" and run_file(run, RESULT) == run / "eval.json"
    assert existing(run / "best.pt") == run / "checkpoint.pt"  # a path given by hand
    assert run_file(run, LAST) == run / "last.pt"  # last.pt kept its name
    (run / "best.pt").write_bytes(b"new")
    assert run_file(run, BEST) == run / "best.pt"  # a retrained run: the new file wins
    assert existing(tmp_path / "elsewhere.pt") == tmp_path / "elsewhere.pt"


def test_a_resumed_old_run_continues_its_curve_in_metrics_jsonl(tmp_path):
    (tmp_path / "log.jsonl").write_text('{"step": 10}\n')
    path = adopt(tmp_path, METRICS)
    assert path == tmp_path / "metrics.jsonl" and path.read_text() == '{"step": 10}\n'
    assert not (tmp_path / "log.jsonl").exists()
    assert adopt(tmp_path, METRICS) == path  # nothing left to adopt
