"""`mace-ros bench contention` end to end on a tiny configuration with a real `ik_server`: the report's
structure and no false claims. Latency and success thresholds are the bench's to report, not a test's
to assert (they depend on the machine)."""

from __future__ import annotations

import json

import pytest

from bench import contention_bench as cb

pytestmark = pytest.mark.timeout(180)

TINY = cb.ContentionSettings(goals=2, rounds=2, scenes=("free", "wall"), conditions=("quiet", "1 hog"), client_counts=(1, 2),
                             duration_s=2.0, warmup_goals=1)


def test_cpu_hogs_run_for_the_block_only():
    with cb.cpu_hogs(2) as procs:
        assert len(procs) == 2 and all(p.poll() is None for p in procs)
    assert all(p.poll() is not None for p in procs)


def test_ratios_and_verdicts_count_every_false_claim():
    def condition(calls: list[cb.Call]) -> dict:
        summary = {kind: cb.summarise(calls, 0.1) for kind in cb.KINDS}
        return {"scenes": {"wall": summary}, "all": summary}

    good = cb.Call("compute_ik", cb.SUCCESS, 0.05, answers=1, valid=1)
    false = cb.Call("compute_ik", cb.SUCCESS, 0.05, answers=1, valid=0)
    late = cb.Call("compute_ik", cb.SUCCESS, 0.2, answers=1, valid=1)
    results = {"conditions": {"quiet": condition([good, good]), "1 hog": condition([good, false]), "2 hogs": condition([good, late])},
               "closed_loop": {}}
    cb.versus_quiet(results["conditions"])
    hog = results["conditions"]["1 hog"]
    assert hog["vs_quiet"]["compute_ik"] == {"all": 0.5, "lowest": 0.5, "lowest_scene": "wall"}
    assert hog["all"]["compute_ik"]["false_claims"] == 1 and hog["all"]["compute_ik"]["codes"] == {"SUCCESS": 2}
    two = results["conditions"]["2 hogs"]["all"]["compute_ik"]
    assert two["success"] == 0.5 and two["late"] == 0.5  # a valid answer after the timeout is no success
    verdicts = cb.verdicts(results, TINY)
    assert verdicts == {"1 hog": "misses", "2 hogs": "misses", "false claims": "misses (2)"}  # one per kind


def test_tiny_bench_end_to_end(tmp_path):
    cb.run(tmp_path, TINY)
    data = json.loads((tmp_path / "contention.json").read_text())
    assert list(data["conditions"]) == ["quiet", "1 hog"]
    for row in data["conditions"].values():
        assert list(row["scenes"]) == ["free", "wall"]
        for kind in cb.KINDS:
            for summary, calls in [*((row["scenes"][s][kind], 4) for s in ("free", "wall")), (row["all"][kind], 8)]:
                assert summary["calls"] == calls == sum(summary["codes"].values())
                assert 0 <= summary["success"] <= 1 and 0 <= summary["late"] <= 1
                assert set(summary["ttf_ms"]) == set(summary["round_trip_ms"]) == {"p50", "p90", "p99"}
                assert summary["false_claims"] == 0
        many = row["many_answers"]
        assert many["calls"] == 2 == sum(many["codes"].values()) and many["false_claims"] == 0 and many["answers_median"] >= 0
        assert set(row["vs_quiet"]) == set(cb.KINDS)
    assert list(data["closed_loop"]) == ["1", "2"]
    for k, row in data["closed_loop"].items():
        assert row["clients"] == int(k) and row["calls"] == sum(row["codes"].values()) > 0
        assert row["false_claims"] == 0 and row["goodput_per_s"] >= 0
    # No goodput bar without 8 and 1 clients; the many-answers target in every condition.
    assert set(data["verdicts"]) == {"1 hog", "false claims", "many answers, quiet", "many answers, 1 hog"}
    assert data["verdicts"]["false claims"] == "meets"
    assert list(data["nodes"]) == ["default"] and data["nodes"]["default"]["alive_to_the_end"]
    report = (tmp_path / "contention.md").read_text()
    assert report.index("| condition | compute_ik success |") < report.index("Closed loop on `wall`") < report.index("Many answers:") \
        < report.index("| condition | scene | call |")
