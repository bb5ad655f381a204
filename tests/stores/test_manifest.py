"""The manifest: stages that run at the same time on one dataset keep each other's entries."""
import multiprocessing as mp

from bevkit.stores.manifest import Manifest


def test_two_writers_with_stale_copies_keep_each_others_entries(tmp_path):
    a, b = Manifest.load(tmp_path), Manifest.load(tmp_path)  # both loaded before either wrote
    a.begin("slots-train:x", {"steps": 1})
    b.begin("train:y", {"epochs": 2})
    a.complete("slots-train:x", {"fg_ari": 0.9})  # a's copy predates b's entry
    b.annotate("train:y", "pipeline", {"name": "p"})
    stages = Manifest.load(tmp_path).data["stages"]
    assert stages["slots-train:x"]["status"] == "complete" and stages["slots-train:x"]["counts"] == {"fg_ari": 0.9}
    assert stages["train:y"]["status"] == "running" and stages["train:y"]["pipeline"] == {"name": "p"}
    b.drop("train:y")
    assert set(Manifest.load(tmp_path).data["stages"]) == {"slots-train:x"}


def _writer(root, i):
    m = Manifest.load(root)
    for k in range(20):
        m.begin(f"s{i}-{k}", {"k": k})


def test_concurrent_processes_lose_no_entry(tmp_path):
    ps = [mp.get_context("fork").Process(target=_writer, args=(tmp_path, i)) for i in range(3)]
    for p in ps:
        p.start()
    for p in ps:
        p.join()
    assert len(Manifest.load(tmp_path).data["stages"]) == 60


def test_a_stage_redone_at_once_gets_other_stamps(tmp_path):
    # the pipeline tells a redone stage from the old one by its stamps: within one second too
    m = Manifest.load(tmp_path)
    m.begin("train:x", {"epochs": 1})
    m.complete("train:x", {})
    first = dict(m.stage("train:x"))
    m.drop("train:x")
    m.begin("train:x", {"epochs": 1})
    m.complete("train:x", {})
    assert m.stage("train:x")["started"] != first["started"]
    assert m.stage("train:x")["finished"] != first["finished"]
