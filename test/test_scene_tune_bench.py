"""`mace-ros bench scene-tune` runs end to end (one scene, one short tune) and reports each stage beside the peer."""

from __future__ import annotations

import json

import pytest

from bench import scene_tune_bench

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]


def test_the_scene_tune_bench_reports_prior_and_tuned_stages(tmp_path, monkeypatch):
    monkeypatch.setattr(scene_tune_bench, "STAGES_S", (1.0,))
    results = scene_tune_bench.run(str(tmp_path), ("shelf",))
    (row,) = results["rows"]
    prior, tuned = row["stages"]
    assert prior["tuned_s"] == 0 and tuned["tuned_s"] == 1.0 and tuned["iterations"] >= 1
    for stage in (prior, tuned):
        assert 0 <= stage["success"] <= 1 and stage["distinct"] >= 0 and 0 <= stage["scene_model_share"] <= 1
    assert prior["scene_model_share"] == 0 and 0 <= row["peer_success"] <= 1
    assert json.loads((tmp_path / "scene_tune.json").read_text())["rows"]
    assert "| shelf | 1 |" in (tmp_path / "scene_tune.md").read_text()
