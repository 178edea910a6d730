"""`mace-ros bench batch`: N goals through `~/compute_ik_batch` in one call, beside N `compute_ik` calls
and the DLS peer's time for the same goals, in one run; every answer judged by the independent oracle.

The goals are a scene's certified ones, repeated to make N. The batch gets 5 s for all N; each
`compute_ik` 0.1 s; the peer (random-restart DLS with the node's exact check, in process) 0.1 s per
goal, stopping at its first valid answer, and its time is the sum of those first finds.
"""

from __future__ import annotations

import platform
import time

import torch

from bench import publish
from bench.oracle import Oracle, arm_config
from bench.peers import DLSPeer
from bench.scenes import load_scene
from bench.server import POSITION_ONLY, running_server
from mace_ros.ros.client import IKClient, batch_request, scene_objects
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

SCENES = ("free", "shelf")
SIZES = (10, 100, 300)
SINGLE_CALLS = 100  # compute_ik calls timed per size (their rate is extrapolated to N beyond it)
BATCH_TIMEOUT_S = 5.0
CALL_TIMEOUT_S = 0.1


def _goals(scene, n: int) -> list[list[float]]:
    targets = [t.tolist() for t in scene.targets]
    return [targets[k % len(targets)] for k in range(n)]


def _peer_time(world: CollisionWorld, scene, goals: list[list[float]]) -> tuple[float, int]:
    """Seconds the DLS peer takes to its first valid answer, summed over the goals, and how many it solved
    (`world` holds the scene)."""
    peer, oracle, g = DLSPeer(world), Oracle(scene.obstacles), torch.Generator().manual_seed(0)
    total, solved = 0.0, 0
    for goal in goals:
        run = peer.solve(torch.tensor(goal), CALL_TIMEOUT_S, g, first_only=True)
        if run.solutions and oracle.valid(run.solutions[0], goal):
            solved += 1
            total += run.first_s
        else:
            total += run.elapsed_s
    return total, solved


def _scene_rows(client: IKClient, world: CollisionWorld, name: str) -> list[dict]:
    """One scene, each size: the batch call, as many single calls, the peer."""
    scene = load_scene(name)
    scene.install(world)
    client.clear()
    client.apply(scene_objects(scene.obstacles))
    oracle = Oracle(scene.obstacles)
    for goal in _goals(scene, 5):  # warm-up: the node's cost model learns this machine
        client.compute_ik(goal, timeout=CALL_TIMEOUT_S)
    rows = []
    for n in SIZES:
        goals = _goals(scene, n)
        request = batch_request(goals, timeout=BATCH_TIMEOUT_S)  # the caller's to build: the round trip is timed
        start = time.perf_counter()
        response = client.call_batch(request)
        batch_s = time.perf_counter() - start
        batch_valid = sum(response.error_codes[k].val == 1 and bool(oracle.valid(arm_config(response.solutions[k].joint_state), g))
                          for k, g in enumerate(goals))
        timed = goals[:SINGLE_CALLS]
        start, single_valid = time.perf_counter(), 0
        for goal in timed:
            answer = client.compute_ik(goal, timeout=CALL_TIMEOUT_S)
            single_valid += answer.error_code.val == 1 and bool(oracle.valid(arm_config(answer.solution.joint_state), goal))
        single_s = (time.perf_counter() - start) * n / len(timed)
        peer_s, peer_valid = _peer_time(world, scene, timed)
        row = {"scene": name, "goals": n, "batch_s": batch_s, "batch_valid": batch_valid, "single_s": single_s,
               "single_valid_share": single_valid / len(timed), "peer_s": peer_s * n / len(timed),
               "peer_valid_share": peer_valid / len(timed)}
        rows.append(row)
        print(f"{name} N={n}: batch {batch_s:.2f} s ({batch_valid}/{n} valid), {n} x compute_ik {single_s:.2f} s, "
              f"peer DLS {row['peer_s']:.2f} s", flush=True)
    return rows


def run(report_dir: str = "bench/reports") -> dict:
    started = time.perf_counter()
    torch.set_num_threads(1)  # the peer, in this process, as the solver process runs
    world = CollisionWorld(RobotModel.from_config())  # the peer's
    results: dict = {"machine": f"{platform.machine()}, {torch.__version__}", "rows": []}
    try:
        with running_server(list(POSITION_ONLY)) as (_, client):
            results["rows"] = [row for name in SCENES for row in _scene_rows(client, world, name)]
    finally:
        world.close()
    return publish(report_dir, "batch", results, started, tables)


def tables(results: dict) -> str:
    lines = [
        "# Many goals in one call: `~/compute_ik_batch` beside N `compute_ik` calls and the DLS peer",
        "",
        f"`mace-ros bench batch` on {results['machine']}; {results['elapsed_s']:.0f} s. `ik_server` as a subprocess (position only),",
        "every call a round trip through rclpy. Batch: one call (the request built before the clock starts), "
        f"{BATCH_TIMEOUT_S:.0f} s for all N. compute_ik: {CALL_TIMEOUT_S} s each, "
        f"the first {SINGLE_CALLS} timed and their rate scaled to N.",
        f"Peer: random-restart DLS in process with the node's exact check, {CALL_TIMEOUT_S} s a goal, its first valid answer, on the "
        f"same first {SINGLE_CALLS} goals, scaled to N. Valid: the independent oracle's verdict (Pinocchio + Coal, zero padding).",
        "",
        "| scene | N | batch s | batch valid | N x compute_ik s | compute_ik valid | peer DLS s | peer valid | batch ms per goal |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        lines.append(f"| {r['scene']} | {r['goals']} | {r['batch_s']:.2f} | {r['batch_valid']}/{r['goals']} | {r['single_s']:.2f} | "
                     f"{r['single_valid_share']:.0%} | {r['peer_s']:.2f} | {r['peer_valid_share']:.0%} | {r['batch_s'] / r['goals'] * 1e3:.1f} |")
    lines.append("")
    return "\n".join(lines)
