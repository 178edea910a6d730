"""`mace-ros bench speed`: what each solver stage costs per row, compiled kernel beside the torch path,
and what that makes of a solve, in one run on one machine.

Stages: one refinement iteration (`refine.probe`: FK, Jacobian, sphere centres, signed distances,
damped least squares and the null-space step) with the kernel and with torch, at 16, 64 and 128 rows,
in free space and in every scene; a sampling pass of the position prior, both ways, at 16 and 128 rows.
Solves: `solve()` in process (no ROS) on each scene's certified goals with a 0.1 s budget, the sampling
and refinement kernels on and off (the compiled forward kinematics, which screens draws and places the
meshes for the exact check, runs in both), every answer judged by the independent oracle. Then
the node itself beside the peers (`speed_node.py`): round trips per scene, position and full pose,
the batch service at 10, 100 and 1,000 goals, closed-loop clients, and the floor of a round trip.
"""

from __future__ import annotations

import platform
import statistics
import time
from dataclasses import replace

import torch

from bench import median_ms, publish
from bench.oracle import Oracle
from bench.scenes import SCENE_NAMES, load_scene
from bench.speed_node import IDLE_S, NodeSpeedSettings, run_node
from mace_ros.ik.refine import RefineOptions, position_task, probe
from mace_ros.ik.solver import SolveOptions, solve
from mace_ros.prior.checkpoint import load_prior
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

ROWS = (16, 64, 128)
SAMPLE_ROWS = (16, 128)
REPEATS = 30
GOALS = 20
BUDGET_S = 0.1


def _per_call_s(fn) -> float:
    """Median seconds of `fn()` over REPEATS calls, after three to warm up."""
    return median_ms(fn, REPEATS, warmup=3) / 1e3


def iteration_costs(robot: RobotModel, world: CollisionWorld) -> dict[int, dict[str, float]]:
    """µs per row of one refinement iteration, kernel and torch, for the world's scene."""
    scene = world.scene
    out = {}
    g = torch.Generator().manual_seed(0)
    for rows in ROWS:
        q = robot.uniform(rows, generator=g)
        target = robot.tip_position(q) + 0.05
        aware = torch.ones(rows, dtype=torch.bool)
        out[rows] = {}
        for label, compiled in (("kernel", True), ("torch", False)):
            options = RefineOptions(compiled=compiled)
            task = position_task(target, options)
            seconds = _per_call_s(lambda: probe(robot, q, task, options, scene.spheres, scene.field, aware))
            out[rows][label] = seconds / rows * 1e6
    return out


def sampling_costs(prior) -> dict[int, dict[str, float]]:
    """µs per row of one sampling pass of the prior, compiled and torch."""
    condition = prior.condition(torch.tensor([0.4, 0.1, 0.5]))[0]
    out = {}
    for rows in SAMPLE_ROWS:
        out[rows] = {}
        for label, compiled in (("kernel", True), ("torch", False)):
            prior.set_compiled(compiled)
            out[rows][label] = _per_call_s(lambda: prior.sample(condition, rows)) / rows * 1e6
    prior.set_compiled(True)
    return out


def solve_times(robot: RobotModel, world: CollisionWorld, prior, scene, goals: int) -> dict[str, dict]:
    """Median in-process solve time and oracle-judged success, kernels on and off (sampling and
    refinement), on the scene's goals."""
    oracle = Oracle(scene.obstacles)
    out = {}
    for label, compiled in (("kernel", True), ("torch", False)):
        options = SolveOptions()
        options = replace(options, refine=replace(options.refine, compiled=compiled))
        prior.set_compiled(compiled)
        g = torch.Generator().manual_seed(0)
        for target in scene.targets[:3]:  # warm-up: the cost model learns this machine
            solve(target, world, prior, budget_s=BUDGET_S, options=options, generator=g)
        times, valid = [], 0
        for target in scene.targets[:goals]:
            start = time.perf_counter()
            result = solve(target, world, prior, budget_s=BUDGET_S, options=options, generator=g)
            elapsed = time.perf_counter() - start
            ok = result.status.value == "success" and bool(oracle.valid(result.solutions[0].double().numpy(), target.double().numpy()))
            valid += ok
            if ok:
                times.append(elapsed)
        out[label] = {"goals": min(goals, len(scene.targets)), "valid": valid,
                      "median_ms": statistics.median(times) * 1e3 if times else float("nan")}
    prior.set_compiled(True)
    return out


def run(report_dir: str = "bench/reports", scenes: tuple[str, ...] = SCENE_NAMES, goals: int = GOALS,
        node: NodeSpeedSettings | None | bool = True) -> dict:
    """Stages and in-process solves on `scenes`; then (unless `node` is None or False) the node and the
    peers, with `node` settings or, for True, the defaults on the same scenes."""
    if node is True:
        node = NodeSpeedSettings(scenes=scenes)
    torch.set_num_threads(1)  # as the solver process runs
    started = time.perf_counter()
    robot = RobotModel.from_config()
    prior = load_prior(robot=robot.spec)
    world = CollisionWorld(robot)
    results: dict = {"machine": f"{platform.machine()}, {torch.get_num_threads()} torch thread, torch {torch.__version__}",
                     "sampling_us_per_row": sampling_costs(prior), "scenes": {}}
    try:
        for name in scenes:
            scene = load_scene(name)
            scene.install(world)
            results["scenes"][name] = {"iteration_us_per_row": iteration_costs(robot, world),
                                       "solve": solve_times(robot, world, prior, scene, goals)}
            row = results["scenes"][name]
            print(f"{name}: iteration at 64 rows {row['iteration_us_per_row'][64]['kernel']:.1f} vs "
                  f"{row['iteration_us_per_row'][64]['torch']:.1f} us/row; solve {row['solve']['kernel']['median_ms']:.1f} vs "
                  f"{row['solve']['torch']['median_ms']:.1f} ms", flush=True)
    finally:
        world.close()
    if node:
        results["node"] = run_node(node)
    return publish(report_dir, "speed", results, started, tables)


def tables(results: dict) -> str:
    lines = [
        "# Speed: each stage per row, compiled kernel beside the torch path",
        "",
        f"`mace-ros bench speed` on {results['machine']}; {results['elapsed_s']:.0f} s. One process, no ROS; the",
        "solver process runs one torch thread, so does this. Iteration: one `refine.probe` (FK, Jacobian, sphere centres,",
        "signed distances, DLS and null-space steps) over random rows with targets 5 cm off, median of 30 calls.",
        f"Solve: `solve()` on the scene's first {GOALS} certified goals, {BUDGET_S:.1f} s budget, one answer; success is the",
        "independent oracle's verdict (Pinocchio + Coal, zero padding); the median is over valid answers. Solve \"torch\": the",
        "sampling and refinement kernels off; the compiled forward kinematics (screening draws, placing the meshes) runs in both.",
        "",
        "| scene | iteration µs/row, 16 rows: kernel / torch | 64 rows | 128 rows | solve median ms: kernels / torch | valid: kernels / torch |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in results["scenes"].items():
        it, sv = row["iteration_us_per_row"], row["solve"]
        cells = [f"{it[r]['kernel']:.1f} / {it[r]['torch']:.1f}" for r in ROWS]
        lines.append(f"| {name} | {' | '.join(cells)} | {sv['kernel']['median_ms']:.1f} / {sv['torch']['median_ms']:.1f} | "
                     f"{sv['kernel']['valid']}/{sv['kernel']['goals']} / {sv['torch']['valid']}/{sv['torch']['goals']} |")
    sampling = results["sampling_us_per_row"]
    lines += ["", "Sampling pass of the position prior, kernel / torch: "
              + ", ".join(f"{rows} rows {us['kernel'] * rows / 1e3:.1f} / {us['torch'] * rows / 1e3:.1f} ms "
                          f"({us['kernel']:.0f} / {us['torch']:.0f} µs/row)" for rows, us in sampling.items()), ""]
    if "node" in results:
        lines += node_tables(results["node"])
    return "\n".join(lines)


def _p(row: dict) -> str:
    ms = row["round_trip_ms"]
    solving = f" ({row['solve_ms']['p50']:.1f})" if "solve_ms" in row else ""
    return f"{ms['p50']:.1f} / {ms['p90']:.1f}{solving}"


def node_tables(node: dict) -> list[str]:
    lines = [
        "## Through the node, beside the peers",
        "",
        "`ik_server` as a subprocess, each call a round trip through rclpy from this process, back to back; 0.1 s timeouts.",
        "Success: an oracle-valid answer (Pinocchio + Coal, zero padding; full pose: 1 mm and 0.01 rad) within 0.1 s;",
        "ms: median / p90 round trip of those, and in brackets the median time the solver itself reports in the answer's message",
        "(the rest is the node's edge, the pipe to the solver process and back, rclpy and DDS both ways, and this client).",
        "Peers in this process on the same goals, to their first valid answer:",
        "random-restart DLS in torch with the node's exact check, and random-restart DLS on Pinocchio's kinematics with",
        "Coal (the certifier's method: KDL's and TRAC-IK's restarts on native kinematics; no native IK solver installs from PyPI here).",
        "",
        "Floor (no solve): " + "; ".join(f"{label} {ms['p50']:.1f} ms median" for label, ms in node["floor"].items()) + ".",
        "",
        "| scene | compute_ik position: success, ms | peer torch DLS | peer Pinocchio DLS |",
        "|---|---|---|---|",
    ]
    for name, row in node["position"].items():
        peer = node["peers"]["position"].get(name, {})
        cells = [f"{r['success']:.0%}, {_p(r)}" for r in (row, peer.get("torch DLS"), peer.get("Pinocchio DLS")) if r is not None]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if "idle_free" in node:
        r = node["idle_free"]
        lines += ["", f"free, after {IDLE_S:g} s idle before each call: {r['success']:.0%}, {_p(r)} ms (a caller that asks now and then)."]
    lines += ["", "| scene | compute_ik full pose: success, ms | peer torch 6-D DLS |", "|---|---|---|"]
    for name, row in node["pose"].items():
        peer = node["peers"]["pose"].get(name, {}).get("torch 6-D DLS")
        lines.append(f"| {name} | {row['success']:.0%}, {_p(row)} | " + (f"{peer['success']:.0%}, {_p(peer)}" if peer else "-") + " |")
    lines += ["", "`~/compute_ik_batch`, free space, goals = tips of uniform collision-free configurations, 5 s budget; seconds: "
              "the round trip of the built request (building 1,000 goals' messages takes the caller ~30 ms more):", "",
              "| goals | kind | seconds | valid | ms per goal |", "|---|---|---|---|---|"]
    for r in node["batch"]:
        lines.append(f"| {r['goals']} | {'full pose' if r['full_pose'] else 'position'} | {r['seconds']:.2f} | {r['valid']}/{r['goals']} | "
                     f"{r['seconds'] / r['goals'] * 1e3:.2f} |")
    lines += ["", "Closed loop, free space, position-only compute_ik at 0.1 s:", "", "| clients | requests | valid answers/s | success |",
              "|---|---|---|---|"]
    for r in node["closed_loop"]:
        lines.append(f"| {r['clients']} | {r['requests']} | {r['valid_per_s']:.0f} | {r['success']:.1%} |")
    lines.append("")
    return lines
