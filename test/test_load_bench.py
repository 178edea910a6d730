"""`bench load`'s report of how far the tunes got under the load."""

from __future__ import annotations

from bench.load_bench import _progress_line


def test_tune_progress_names_iterations_and_final_success_rates():
    line = _progress_line({"iterations": [3, 1, 5], "success_rate": [0.2, 0.5, 0.4]})
    assert line == "iterations per tune median 3 (min 1, max 5), final success rate median 0.40"
    assert _progress_line({"iterations": [], "success_rate": []}) == "no tune result"
