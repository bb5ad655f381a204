"""The paper's row beside a drive: matched on the setting, one change at a time."""
from __future__ import annotations

import pytest

from bevkit.eval.paper import ROWS, Setting, match


@pytest.mark.parametrize("setting,key", [
    (Setting("slots", slots=18), "slots"),
    (Setting("slots", slots=30), "slots"),
    (Setting("slots", slots=14), "slots-14"),
    (Setting("slots", slots=7, enlarged=False), "slots-7-plain"),
    (Setting("slots", slots=18, enlarged=False), "slots-30-plain"),
    (Setting("slots", block_attention=False), "slots-no-block"),
    (Setting("slots", forecasting=False), "slots-no-forecast"),
    (Setting("slots", creep=False), "slots-no-creep"),
    (Setting("slots", mode="lm"), "slots-lm"),
    (Setting("slots", creep=False, forecasting=False), None),  # the paper changes one thing at a time
    (Setting("slots", slots=14, block_attention=False), None),
    (Setting("attributes"), "attributes"),
    (Setting("attributes", read_off_slots=True), None),  # a row the paper has not
    (Setting("attributes", creep=False), None),
    (Setting("bev"), "bev"),
])
def test_a_drive_is_matched_to_the_paper_row_of_its_setting(setting, key):
    assert match(setting) == key
    if key is not None:
        assert ROWS[key].DS[0] > ROWS[key].DS[1] > 0 and 0 < ROWS[key].IS[0] <= 1


def test_the_variant_table_prints_the_paper_row_beside_the_drive():
    from bevkit.eval.report import variant_table

    summary = {m: {"mean": v, "std": 1.0, "n": 3} for m, v in (("DS", 50.0), ("RC", 80.0), ("IS", 0.6))} | {"runs": 3}
    result = {"benchmark": {"name": "sumo-longest6", "description": "d"}, "variant": "v", "summary": summary,
              "paper": {"key": "slots", **ROWS["slots"].to_dict()}}
    table = variant_table([result, {**result, "variant": "w", "paper": None}])
    assert "| v | 50.0 ± 1.0 | 80.0 ± 1.0 |" in table
    assert "74.9 ± 1.4 / 92.9 ± 1.3 / 0.79 ± 0.02 (CarFormer, 30 slots, enlarged)" in table
    assert table.splitlines()[-1].count("| - |") == 1
