"""The driving report's plot: every variant's label readable under its bars."""

import cv2

from bevkit.eval.report import LABEL_LINES, LABEL_WIDTH, bar_plot, label_lines


def _result(variant: str, ds: float, **extra) -> dict:
    stat = {"mean": ds, "std": 1.0, "n": 3}
    return {"variant": variant, "benchmark": {"name": "toy"},
            "summary": {"DS": stat, "RC": {"mean": 100.0, "std": 0.0, "n": 3}, "IS": {"mean": ds / 100, "std": 0.01, "n": 3}},
            **extra}


def test_labels_break_at_hyphens_and_keep_what_tells_runs_apart():
    a = label_lines("carformer-slot-attributes-cpu-reference-d2")
    b = label_lines("carformer-attributes-cpu-reference-d2")
    assert a == ["carformer-slot-", "attributes-cpu-", "reference-d2"]
    assert a != b
    assert label_lines("carformer-slot-attributes-cpu-reference-d1")[-1].endswith("-d1")  # cut at 18 characters, -d1 and -d2 were one label
    assert label_lines("expert") == ["expert"]
    long = label_lines("a-very-long-name-that-goes-on-and-on-and-on-d3")
    assert len(long) == LABEL_LINES and all(len(line) <= LABEL_WIDTH for line in long)
    assert long[-1].endswith("-d3")


def test_bar_plot_fits_every_variant(tmp_path):
    results = [_result(f"carformer-run-{i}-cpu-reference-d2", 50.0 + i) for i in range(5)]
    img = cv2.imread(str(bar_plot(results, tmp_path / "plot.png")))
    assert img is not None and img.shape[1] >= 5 * (3 * 34 + 30)
    bottom_rows = img[-(16 * LABEL_LINES + 40):]
    assert (bottom_rows < 128).any()  # labels and legend are drawn inside the image


def test_the_variant_table_leaves_out_results_of_an_earlier_scorer(tmp_path):
    """A drive scored by an earlier DrivingScorer (or by the first, which recorded no version)
    is not listed beside the current ones: its figures are not comparable."""
    from bevkit.eval.report import write_results
    from bevkit.metrics.driving import SCORER_VERSION
    from bevkit.stores.io import atomic_write_json

    def full(variant: str, ds: float, **extra) -> dict:
        r = _result(variant, ds, **extra)
        r["benchmark"]["description"] = "a toy benchmark"
        r["summary"].update(runs=3, episodes=3, errors=0)
        return r | {"config": {"policy": "expert", "creep": True}, "per_route": [], "episodes": [], "wall_time": 1.0,
                    "per_km": {"km_driven": 1.0, "per_km": {}, "counts": {"outside_route_km": 0.0}}}

    out = tmp_path / "results"
    out.mkdir()
    atomic_write_json(out / "drive-toy-old.json", full("old", 40.0, scorer=SCORER_VERSION - 1))
    atomic_write_json(out / "drive-toy-older.json", full("older", 30.0))
    paths = write_results(tmp_path, full("new", 50.0, scorer=SCORER_VERSION))
    table = paths["table"].read_text()
    assert "| new |" in table and "| old |" not in table and "| older |" not in table
    assert f"scorer {SCORER_VERSION}" in paths["markdown"].read_text()  # each drive's page names it
