"""`mace-ros bench batch` runs end to end (a small size) and reports the batch beside single calls and the peer."""

from __future__ import annotations

import json

import pytest

from bench import batch_bench

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]


def test_the_batch_bench_reports_batch_single_calls_and_the_peer(tmp_path, monkeypatch):
    monkeypatch.setattr(batch_bench, "SCENES", ("free",))
    monkeypatch.setattr(batch_bench, "SIZES", (4,))
    monkeypatch.setattr(batch_bench, "SINGLE_CALLS", 4)
    results = batch_bench.run(str(tmp_path))
    (row,) = results["rows"]
    assert row["goals"] == 4 and 0 <= row["batch_valid"] <= 4 and row["batch_s"] > 0 and row["single_s"] > 0 and row["peer_s"] > 0
    assert json.loads((tmp_path / "batch.json").read_text())["rows"]
    assert "| free | 4 |" in (tmp_path / "batch.md").read_text()
