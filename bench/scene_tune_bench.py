"""`mace-ros bench scene-tune`: does a scene that stays get easier? compute_ik and sample_ik(16) at 0.1 s
on a scene's certified goals with the prior, then after 10, 30 and 120 s of `~/tune_scene`, through the
node; the DLS peer beside them on the same goals. Every answer judged by the independent oracle.

The tune draws its targets at random in the scene's goal region (as a cell that knows where its work
is would ask); the certified goals are never among them, and background tuning is off so that the
tuning time is the action's alone.
"""

from __future__ import annotations

import platform
import statistics
import time

import numpy as np
import torch

from bench import publish
from bench.oracle import Oracle, arm_config
from bench.peers import DLSPeer, count_distinct
from bench.scenes import load_scene
from bench.server import POSITION_ONLY, running_server
from mace_ros.ros.client import IKClient, scene_objects
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

# The long tunnel, hard by the rule below (its goals certified witnesses first: random restarts certify
# none), then the hardest scenes random restarts certify (tunnel and back_cubby: a few hundred to a few
# thousand restarts a goal, half the drawn goals not within 3,000), two of moderate clearance and an easy
# one: the scene model must not make those worse.
SCENES = ("long_tunnel", "tunnel", "back_cubby", "slot", "side_box", "shelf")
HARD_BELOW = 0.60  # a scene is hard where compute_ik with the prior solves less than this within 0.1 s
STAGES_S = (10.0, 30.0, 120.0)  # cumulative tuning time at each evaluation
TIMEOUT_S = 0.1
SAMPLES = 16


def _evaluate(client: IKClient, scene, oracle: Oracle) -> dict:
    """compute_ik success and median round trip of valid answers; sample_ik(16)'s distinct valid answers
    per goal; and one answer each from the prior, the served model and the prior again, called in turn on
    every goal (`sample_ik(1)`, use_tuned false / true / false): the scene model beside the prior in the
    same seconds, so that the machine's drift between stages does not read as the model's cost."""
    valid, times, distinct, served = 0, [], [], 0
    paired = {"prior": [], "tuned": [], "prior_again": []}  # per arm, per goal: the valid answer's round trip, or None
    for goal in scene.targets.tolist():
        start = time.perf_counter()
        answer = client.compute_ik(goal, timeout=TIMEOUT_S)
        elapsed = time.perf_counter() - start
        if answer.error_code.val == 1 and bool(oracle.valid(arm_config(answer.solution.joint_state), goal)):
            valid += 1
            times.append(elapsed * 1e3)
        many = client.sample_ik(goal, num_solutions=SAMPLES, timeout=TIMEOUT_S)
        served += "scene model" in many.error_code.message
        good = [q for q in (arm_config(js) for js in many.solutions) if bool(oracle.valid(q, goal))]
        distinct.append(count_distinct(good))
        for arm, use_tuned in (("prior", False), ("tuned", True), ("prior_again", False)):
            start = time.perf_counter()
            one = client.sample_ik(goal, num_solutions=1, timeout=TIMEOUT_S, use_tuned=use_tuned)
            elapsed = time.perf_counter() - start
            ok = one.error_code.val == 1 and any(bool(oracle.valid(arm_config(js), goal)) for js in one.solutions)
            paired[arm].append(elapsed * 1e3 if ok else None)
    n = len(scene.targets)
    return {"success": valid / n, "median_ms": statistics.median(times) if times else float("nan"),
            "distinct": float(np.mean(distinct)), "scene_model_share": served / n,
            "paired": paired}


def _summary(stage: dict) -> dict:
    return {**{k: v for k, v in stage.items() if k != "paired"}, "beside": paired_figures(stage["paired"])}


def _peer(world: CollisionWorld, scene, oracle: Oracle) -> float:
    peer, g = DLSPeer(world), torch.Generator().manual_seed(0)
    solved = 0
    for goal in scene.targets.tolist():
        run = peer.solve(torch.tensor(goal), TIMEOUT_S, g, first_only=True)
        solved += bool(run.solutions) and bool(oracle.valid(run.solutions[0], goal))
    return solved / len(scene.targets)


def _scene_row(client: IKClient, world: CollisionWorld, name: str) -> dict:
    """One scene: its goals with the prior, then after each stage's cumulative tuning; the peer beside them."""
    scene = load_scene(name)
    scene.install(world)
    client.clear()
    client.apply(scene_objects(scene.obstacles))
    oracle = Oracle(scene.obstacles)
    low, high = scene.regions[0]
    for goal in scene.targets[:5].tolist():  # warm-up: the node's cost model learns this machine
        client.compute_ik(goal, timeout=TIMEOUT_S)
    row = {"scene": name, "goals": len(scene.targets), "peer_success": _peer(world, scene, oracle),
           "stages": [{"tuned_s": 0.0, **_evaluate(client, scene, oracle)}]}
    print(f"{name}: prior {_summary(row['stages'][0])}, peer DLS {row['peer_success']:.0%}", flush=True)
    tuned = 0.0
    for total in STAGES_S:
        accepted, _, result = client.tune_scene(low, high, time_budget=total - tuned, timeout=total + 300)
        assert accepted, "tune_scene refused"
        tuned = total
        stage = {"tuned_s": total, "iterations": result.iterations, "validation_before": result.success_before,
                 "validation_after": result.success_after, "message": result.error_code.message, **_evaluate(client, scene, oracle)}
        row["stages"].append(stage)
        print(f"{name}: after {total:.0f} s {_summary(stage)}", flush=True)
    return row


def run(report_dir: str = "bench/reports", scenes: tuple[str, ...] = SCENES) -> dict:
    started = time.perf_counter()
    torch.set_num_threads(1)
    world = CollisionWorld(RobotModel.from_config())  # the peer's
    results: dict = {"machine": f"{platform.machine()}, {torch.__version__}", "rows": []}
    try:
        with running_server([*POSITION_ONLY, "-p", "scene_tuning:=false"]) as (_, client):
            results["rows"] = [_scene_row(client, world, name) for name in scenes]
    finally:
        world.close()
    return publish(report_dir, "scene_tune", results, started, tables)


def tables(results: dict) -> str:
    lines = [
        "# Scene tuning: the same scene's certified goals before and after `~/tune_scene`",
        "",
        f"`mace-ros bench scene-tune` on {results['machine']}; {results['elapsed_s']:.0f} s. `ik_server` as a subprocess (position only,",
        f"background scene tuning off), every call a round trip through rclpy at {TIMEOUT_S} s. Tuning targets: random points of the",
        "scene's goal region, never the certified goals. Valid: the independent oracle (Pinocchio + Coal, zero padding).",
        f"Peer: random-restart DLS in process with the node's exact check, {TIMEOUT_S} s a goal.",
        "",
        "| scene | tuned s | iterations | compute_ik success | median ms | sample_ik(16) distinct valid | sample_ik answers from the scene model | "
        "validation raw valid (before -> after) | one answer beside it: prior / scene model / prior, success and median ms | peer DLS |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        for s in r["stages"]:
            validation = f"{s['validation_before']:.2f} -> {s['validation_after']:.2f}" if "validation_after" in s else "-"
            beside = " / ".join(f"{ok:.0%} {ms:.1f}" for ok, ms in paired_figures(s["paired"]).values())
            lines.append(f"| {r['scene']} | {s['tuned_s']:.0f} | {s.get('iterations', '-')} | {s['success']:.0%} | {s['median_ms']:.1f} | "
                         f"{s['distinct']:.1f} | {s['scene_model_share']:.0%} | {validation} | {beside} | {r['peer_success']:.0%} |")
    lines += ["", "## Against the targets", "",
              f"Hard (the prior solves < {HARD_BELOW:.0%} within {TIMEOUT_S} s): after 30 s, >= 30 points more and >= the peer + 20;"
              " after 120 s, >= 90 %. Otherwise: at every stage, success no lower and median no higher than the prior's, judged on"
              " the one-answer calls made beside each other on every goal (`sample_ik(1)` with use_tuned false, true, false, in"
              " turn), so that the machine's drift between stages cancels: lower or higher only where a 95 % bootstrap interval"
              " over the goals lies wholly beyond zero.", ""]
    lines += [f"- {r['scene']}: {verdict(r)}" for r in results["rows"]]
    lines.append("")
    return "\n".join(lines)


def verdict(row: dict) -> str:
    """The issue's targets for one scene, as the stages measured them (a stage not run is not judged)."""
    prior, *tuned = row["stages"]
    at = {round(s["tuned_s"]): s for s in tuned}
    if prior["success"] < HARD_BELOW:
        checks = []
        if 30 in at:
            gain, over_peer = at[30]["success"] - prior["success"], at[30]["success"] - row["peer_success"]
            checks.append(f"30 s: +{gain * 100:.0f} points, {over_peer * 100:+.0f} over the peer "
                          f"({'met' if gain >= 0.30 and over_peer >= 0.20 else 'missed'})")
        if 120 in at:
            checks.append(f"120 s: {at[120]['success']:.0%} ({'met' if at[120]['success'] >= 0.90 else 'missed'})")
        return f"hard (prior {prior['success']:.0%}); " + "; ".join(checks)
    # "No lower", "no higher": the served model against the prior called beside it on the same goals, beyond
    # what resampling the goals gives (a 95 % bootstrap interval of the difference).
    worse, slower = [], []
    for s in tuned:
        success, median = _paired_difference(s["paired"])
        label = f"{round(s['tuned_s'])} s"
        if success[1] < 0:
            worse.append(f"{label} ({success[2] * 100:+.0f} points)")
        if median[0] > 0:
            slower.append(f"{label} ({median[2]:+.1f} ms)")
    parts = [f"not hard (prior {prior['success']:.0%}, {prior['median_ms']:.1f} ms)",
             f"success lower at {', '.join(worse)}" if worse else "success no lower",
             f"median higher at {', '.join(slower)}" if slower else "median no higher"]
    return "; ".join(parts) + (" (met)" if not worse and not slower else " (missed)")


def paired_figures(paired: dict) -> dict:
    """Each arm's success share and median valid round trip (ms)."""
    figures = {}
    for arm, times in paired.items():
        ok = [t for t in times if t is not None]
        figures[arm] = (len(ok) / len(times), statistics.median(ok) if ok else float("nan"))
    return figures


def _paired_difference(paired: dict, resamples: int = 2000) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The scene model's success and median minus the prior's (its two calls pooled), over goals resampled
    with replacement: (2.5 %, 97.5 %, measured) for each."""
    tuned = np.array([np.nan if t is None else t for t in paired["tuned"]])
    prior = np.array([[np.nan if t is None else t for t in paired[arm]] for arm in ("prior", "prior_again")]).T

    def difference(goals: np.ndarray) -> tuple[float, float]:
        t, p = tuned[goals], prior[goals].ravel()
        success = np.mean(~np.isnan(t)) - np.mean(~np.isnan(p))
        if np.isnan(t).all() or np.isnan(p).all():
            return success, np.nan
        return success, float(np.nanmedian(t) - np.nanmedian(p))

    g = np.random.default_rng(0)
    n = len(tuned)
    draws = np.array([difference(g.integers(0, n, n)) for _ in range(resamples)])
    measured = difference(np.arange(n))
    success_ci = tuple(np.quantile(draws[:, 0], [0.025, 0.975]))
    median_ci = tuple(np.nanquantile(draws[:, 1], [0.025, 0.975]))
    return ((float(success_ci[0]), float(success_ci[1]), float(measured[0])),
            (float(median_ci[0]), float(median_ci[1]), float(measured[1])))
