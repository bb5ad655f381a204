"""The driving report's plot: every variant's label readable under its bars."""

import cv2

from bevkit.eval.report import LABEL_LINES, LABEL_WIDTH, bar_plot, label_lines


def _result(variant: str, ds: float) -> dict:
    stat = {"mean": ds, "std": 1.0, "n": 3}
    return {"variant": variant, "benchmark": {"name": "toy"},
            "summary": {"DS": stat, "RC": {"mean": 100.0, "std": 0.0, "n": 3}, "IS": {"mean": ds / 100, "std": 0.01, "n": 3}}}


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
