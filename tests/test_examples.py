"""The examples/ scripts run against a real (tiny) dataset."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_iterate_dataset_example(rastered_dataset):
    # the session dataset has no slots store: the attributes representation needs none
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, str(EXAMPLES / "iterate_dataset.py"), str(rastered_dataset),
                          "--representation", "attributes", "--batch-size", "4"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    assert "episodes per split: {'train': 1, 'val': 1, 'test': 0}" in out.stdout
    assert "train split, attributes: 1 episodes" in out.stdout
    assert "one batch of 4 samples:" in out.stdout
    for key in ("waypoints", "scene", "scene_mask", "scene_future"):
        assert f"  {key} " in out.stdout, out.stdout
