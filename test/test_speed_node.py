"""The node's side of `mace-ros bench speed`, end to end and small: every row is there, every answer the
bench counts was judged valid by the oracle, and the report shows the node beside its peers."""

from __future__ import annotations

import json

import pytest

from bench import speed_bench
from bench.speed_node import NodeSpeedSettings

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]


def test_the_speed_bench_puts_the_node_beside_its_peers(tmp_path, monkeypatch):
    monkeypatch.setattr(speed_bench, "REPEATS", 3)
    node = NodeSpeedSettings(scenes=("free", "wall"), pose_scenes=("free",), goals=4, batch_sizes=(5, 20), clients=(1, 2),
                             loop_s=1.0, peer_goals=3)
    results = speed_bench.run(str(tmp_path), scenes=("wall",), goals=2, node=node)["node"]
    assert set(results["floor"]) == {"edge (unknown frame)", "solver admission (beyond reach)"}
    for row in [*results["position"].values(), *results["pose"].values(), results["idle_free"]]:
        assert row["calls"] == 4 and row["success"] > 0  # counted only when the oracle found the answer valid in time
        assert 0 < row["solve_ms"]["p50"] <= row["round_trip_ms"]["p50"]  # the solver's own time, read from each answer
    assert set(results["peers"]["position"]) == {"free", "wall"} and set(results["peers"]["pose"]) == {"free"}
    assert [(r["goals"], r["full_pose"]) for r in results["batch"]] == [(5, False), (20, False), (5, True), (20, True)]
    assert all(r["valid"] >= 0.9 * r["goals"] for r in results["batch"])
    assert [r["clients"] for r in results["closed_loop"]] == [1, 2] and all(r["valid_per_s"] > 0 for r in results["closed_loop"])
    text = (tmp_path / "speed.md").read_text()
    assert "| wall | " in text and "peer Pinocchio DLS" in text and "compute_ik_batch" in text
    assert json.loads((tmp_path / "speed.json").read_text())["node"]["batch"]
