"""`mace-ros bench scene-tune` runs end to end (one scene, one short tune) and reports each stage beside the peer."""

from __future__ import annotations

import json

import numpy as np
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
    assert "## Against the targets" in (tmp_path / "scene_tune.md").read_text() and "- shelf: " in (tmp_path / "scene_tune.md").read_text()


def stage(tuned_s: float, success: float, median_ms: float, paired: dict | None = None) -> dict:
    return {"tuned_s": tuned_s, "success": success, "median_ms": median_ms, "paired": paired}


def beside(prior: list, tuned: list) -> dict:
    """One stage's one-answer calls: the prior twice around the scene model, per goal (None: no valid answer)."""
    return {"prior": prior, "tuned": tuned, "prior_again": prior[::-1]}


def test_the_verdict_applies_the_hard_scene_targets_or_the_no_worse_rule():
    """A scene the prior solves < 60 % of is judged by the gain at 30 s (and over the peer) and the
    level at 120 s; another by no loss and no slowdown of the scene model against the prior called
    beside it on the same goals, beyond a bootstrap interval over the goals."""
    hard = {"peer_success": 0.2, "stages": [stage(0, 0.4, 20), stage(30, 0.75, 20), stage(120, 0.92, 20)]}
    assert scene_tune_bench.verdict(hard).count("(met)") == 2
    hard["stages"][1] = stage(30, 0.6, 20)
    assert "30 s: +20 points, +40 over the peer (missed)" in scene_tune_bench.verdict(hard)
    g = np.random.default_rng(1)
    prior = list(g.lognormal(np.log(6.0), 0.3, 30))
    same = list(g.lognormal(np.log(6.0), 0.3, 30))  # another draw from the prior's own distribution
    easy = {"peer_success": 1.0, "stages": [stage(0, 1.0, 6.0, beside(prior, prior)), stage(10, 1.0, 6.0, beside(prior, same))]}
    assert scene_tune_bench.verdict(easy).endswith("(met)")  # within what resampling the goals gives
    slower_and_failing = [None if i % 4 == 0 else t * 1.5 for i, t in enumerate(same)]
    easy["stages"].append(stage(30, 0.75, 9.0, beside(prior, slower_and_failing)))
    verdict = scene_tune_bench.verdict(easy)
    assert "success lower at 30 s" in verdict and "median higher at 30 s" in verdict and "10 s" not in verdict, verdict
