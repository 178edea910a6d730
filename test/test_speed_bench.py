"""`mace-ros bench speed` runs end to end on one scene and reports both paths side by side."""

from __future__ import annotations

import json

import pytest

from bench import speed_bench


def test_the_speed_bench_reports_kernel_and_torch_for_a_scene(tmp_path, monkeypatch):
    monkeypatch.setattr(speed_bench, "REPEATS", 3)
    results = speed_bench.run(str(tmp_path), scenes=("wall",), goals=3, node=None)
    row = results["scenes"]["wall"]
    for rows in speed_bench.ROWS:
        assert row["iteration_us_per_row"][rows]["kernel"] > 0 and row["iteration_us_per_row"][rows]["torch"] > 0
    for rows in speed_bench.SAMPLE_ROWS:
        assert results["sampling_us_per_row"][rows]["kernel"] > 0 and results["sampling_us_per_row"][rows]["torch"] > 0
    for path in ("kernel", "torch"):
        assert row["solve"][path]["goals"] == 3 and 0 <= row["solve"][path]["valid"] <= 3
    assert json.loads((tmp_path / "speed.json").read_text())["scenes"]["wall"]
    assert "| wall |" in (tmp_path / "speed.md").read_text()


pytestmark = pytest.mark.unit
