"""`mace-ros bench scene-background` runs end to end: the shipped node, a scene that stays, rounds of compute_ik."""

from __future__ import annotations

import contextlib
import json

import pytest

from bench import scene_background_bench

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]


def test_the_background_bench_reports_each_round_of_a_standing_scene(tmp_path, monkeypatch):
    servers = []
    started = scene_background_bench.running_server

    @contextlib.contextmanager
    def tracked(*args, **kwargs):
        with started(*args, **kwargs) as (server, client):
            servers.append(server)
            yield server, client

    monkeypatch.setattr(scene_background_bench, "running_server", tracked)
    results = scene_background_bench.run(str(tmp_path), ("shelf",), rounds=2, pause_s=1.0)
    assert len(servers) == 1 and not servers[0].alive()  # the node it started is stopped
    (row,) = results["rows"]
    first, second = row["rounds"]
    assert row["scene"] == "shelf" and row["goals"] == 30
    assert 0 <= first["at_s"] < second["at_s"]
    for r in (first, second):
        assert 0 < r["success"] <= 1 and r["median_ms"] > 0 and 0 <= r["scene_model_share"] <= 1
    assert json.loads((tmp_path / "scene_background.json").read_text())["rows"][0]["rounds"]
    assert "| shelf | 1 |" in (tmp_path / "scene_background.md").read_text()
