"""The node's side of `mace-ros bench speed`: what a caller waits for, beside the peers on the same goals.

Through the node (each call a round trip through rclpy from this process, `ik_server` a subprocess):
- the floor: a request the edge refuses (an unknown frame; no solve) and one the solver answers at
  admission (a target beyond reach), back to back;
- `compute_ik` on each scene's certified goals at 0.1 s, back to back, position-only and full pose;
  in free space also after 0.1 s of idleness before each call (a caller that asks now and then);
- `~/compute_ik_batch` at N goals in one call, full pose and position, in free space;
- closed-loop clients in free space (each sends again from its reply's callback).
Peers, in this process, on the same goals: random-restart DLS in torch with the node's exact check
(`bench.peers`), and random-restart DLS on Pinocchio's kinematics with the oracle's Coal check
(`bench.certify`, the method that certified the goals: KDL's and TRAC-IK's restart scheme on
native kinematics), each to its first valid answer. Every answer is judged by the independent oracle.
"""

from __future__ import annotations

import re
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from moveit_msgs.msg import MoveItErrorCodes
from scipy.spatial.transform import Rotation

from bench.certify import CertifyConfig, certify
from bench.contention_bench import ClosedLoopClients, _install
from bench.load_bench import _percentile
from bench.oracle import Oracle, arm_config
from bench.peers import DLSPeer, PoseDLSPeer
from bench.pose_bench import judge, load_goals
from bench.scenes import arm_world, load_scene
from bench.server import POSITION_ONLY, running_server
from mace_ros.ros.client import IKClient, batch_request

SUCCESS = MoveItErrorCodes.SUCCESS
TIMEOUT_S = 0.1
IDLE_S = 0.1  # the pause before each call of the idle row
FLOOR_CALLS = 50
SOLVE_TIME = re.compile(r"solutions in ([0-9.]+) s")
POSE_SCENES = ("free", "table", "shelf", "shelf3", "side_box")


@dataclass(frozen=True)
class NodeSpeedSettings:
    scenes: tuple[str, ...]
    pose_scenes: tuple[str, ...] = POSE_SCENES
    goals: int = 30  # certified goals per scene (all a scene has, at most)
    batch_sizes: tuple[int, ...] = (10, 100, 1000)
    batch_timeout_s: float = 5.0
    clients: tuple[int, ...] = (1, 8)
    loop_s: float = 10.0
    peer_goals: int = 30


def _ms(seconds: Sequence[float]) -> dict:
    return {f"p{q}": _percentile(seconds, q) * 1e3 for q in (50, 90)}


def _row(valid_times: list[float], calls: int, solve_times: Sequence[float | None] = ()) -> dict:
    """Success and round trips of the valid answers, and the solver's own times where their messages gave one."""
    row = {"calls": calls, "success": len(valid_times) / max(calls, 1), "round_trip_ms": _ms(valid_times)}
    solve_times = [s for s in solve_times if s is not None]
    if solve_times:
        row["solve_ms"] = _ms(solve_times)
    return row


def _solve_s(answer) -> float | None:
    """The time the solver itself took, as its answer's message reports it ("... solutions in 0.0042 s ...")."""
    found = SOLVE_TIME.search(answer.error_code.message)
    return float(found.group(1)) if found else None


def floor(client: IKClient) -> dict:
    """Round trips of requests answered without a solve (the edge) and at the solver's admission."""
    out = {}
    for label, call in (("edge (unknown frame)", lambda: client.compute_ik([0.4, 0.0, 0.5], TIMEOUT_S, frame_id="nowhere")),
                        ("solver admission (beyond reach)", lambda: client.compute_ik([3.0, 0.0, 0.5], TIMEOUT_S))):
        call()
        times = []
        for _ in range(FLOOR_CALLS):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
        out[label] = _ms(times)
    return out


def position_round_trips(client: IKClient, name: str, goals: int, idle_s: float = 0.0) -> dict:
    scene = load_scene(name)
    _install(client, scene)
    oracle, targets = Oracle(scene.obstacles), scene.targets.double().numpy()[:goals]
    for goal in targets[:3]:  # warm-up: the node's cost model learns this scene
        client.compute_ik(goal.tolist(), TIMEOUT_S)
    times, solving = [], []
    for goal in targets:
        if idle_s:
            time.sleep(idle_s)
        start = time.perf_counter()
        answer = client.compute_ik(goal.tolist(), TIMEOUT_S)
        elapsed = time.perf_counter() - start
        if answer.error_code.val == SUCCESS and elapsed <= TIMEOUT_S and oracle.valid_one(arm_config(answer.solution.joint_state), goal):
            times.append(elapsed)
            solving.append(_solve_s(answer))
    return _row(times, len(targets), solving)


def pose_round_trips(client: IKClient, name: str, goals: int) -> dict:
    scene, pose = load_scene(name), load_goals(name)
    _install(client, scene)
    oracle = Oracle(scene.obstacles)
    positions, orientations = pose.positions[:goals], pose.orientations[:goals]
    for p, o in list(zip(positions, orientations))[:3]:
        client.compute_ik(p.tolist(), TIMEOUT_S, orientation=o.tolist())
    times, solving = [], []
    for p, o in zip(positions, orientations):
        start = time.perf_counter()
        answer = client.compute_ik(p.tolist(), TIMEOUT_S, orientation=o.tolist())
        elapsed = time.perf_counter() - start
        if answer.error_code.val == SUCCESS and elapsed <= TIMEOUT_S and judge(oracle, arm_config(answer.solution.joint_state), p, o):
            times.append(elapsed)
            solving.append(_solve_s(answer))
    return _row(times, len(positions), solving)


def free_space_poses(n: int, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """`n` reachable full poses: the tips of uniform configurations the oracle finds collision-free
    (each its own witness), positions (n, 3) and quaternions x, y, z, w (n, 4)."""
    oracle, rng = Oracle([]), np.random.default_rng(seed)
    positions, quaternions = [], []
    while len(positions) < n:
        q = rng.uniform(oracle.lower, oracle.upper)
        if oracle.collides(q):
            continue
        tip = oracle.tip_pose(q)
        positions.append(tip[:3, 3].copy())
        quaternions.append(Rotation.from_matrix(tip[:3, :3]).as_quat())
    return np.array(positions), np.array(quaternions)


def batch(client: IKClient, sizes: Sequence[int], timeout_s: float, full_pose: bool) -> list[dict]:
    """One `compute_ik_batch` call per size on free-space poses: its round trip and the oracle-valid share."""
    _install(client, load_scene("free"))
    positions, quaternions = free_space_poses(max(sizes))
    oracle, rows = Oracle([]), []
    client.compute_ik_batch(positions[:50].tolist(), timeout=timeout_s, orientations=quaternions[:50].tolist())  # warm-up
    for n in sizes:
        request = batch_request(positions[:n].tolist(), timeout=timeout_s, orientations=quaternions[:n].tolist())
        start = time.perf_counter()  # the round trip of a built request (building 1,000 goals' messages: ~30 ms, the caller's)
        response = client.call_batch(request)
        elapsed = time.perf_counter() - start
        valid = 0
        for k in range(n):
            if response.error_codes[k].val != SUCCESS:
                continue
            q = arm_config(response.solutions[k].joint_state)
            valid += bool(judge(oracle, q, positions[k], quaternions[k]) if full_pose else oracle.valid_one(q, positions[k]))
        rows.append({"goals": n, "full_pose": full_pose, "seconds": elapsed, "valid": valid})
    return rows


def closed_loop(counts: Sequence[int], seconds: float) -> list[dict]:
    """Answers per second of closed-loop clients in free space (position-only server), oracle-judged."""
    scene = load_scene("free")
    oracle, targets = Oracle([]), scene.targets.double().numpy()
    clients, rows = ClosedLoopClients(max(counts)), []
    try:
        clients.run(1, targets, TIMEOUT_S, 1.0)  # warm-up
        for k in counts:
            records, elapsed, _ = clients.run(k, targets, TIMEOUT_S, seconds)
            valid = sum(1 for round_trip, response, target in records if response is not None and round_trip <= TIMEOUT_S
                        and response.error_code.val == SUCCESS and oracle.valid_one(arm_config(response.solution.joint_state), target))
            rows.append({"clients": k, "requests": len(records), "valid_per_s": valid / elapsed, "success": valid / max(len(records), 1)})
    finally:
        clients.close()
    return rows


def peers(names: Sequence[str], pose_names: Sequence[str], goals: int) -> dict:
    """Median time to a first oracle-valid answer (within 0.1 s) and success of each peer, per scene."""
    torch.set_num_threads(1)  # as the solver process runs
    out: dict = {"position": {}, "pose": {}}
    native = CertifyConfig(budget_s=TIMEOUT_S, converge_tol=5e-4)  # the node's convergence: half its 1 mm tolerance
    for name in names:
        scene = load_scene(name)
        world, oracle = arm_world(scene.robot), Oracle(scene.obstacles)
        scene.install(world)
        dls, g, rng = DLSPeer(world), torch.Generator().manual_seed(0), np.random.default_rng(0)
        torch_times, native_times = [], []
        targets = scene.targets[:goals]
        for target in targets:
            run = dls.solve(target, TIMEOUT_S, g, first_only=True)
            if run.solutions and oracle.valid_one(run.solutions[0], target.tolist()):
                torch_times.append(run.first_s)
            cert = certify(oracle, target.double().numpy(), rng, native)
            if cert.witness is not None and cert.seconds <= TIMEOUT_S:
                native_times.append(cert.seconds)
        world.close()
        out["position"][name] = {"torch DLS": _row(torch_times, len(targets)), "Pinocchio DLS": _row(native_times, len(targets))}
    for name in pose_names:
        scene, pose = load_scene(name), load_goals(name)
        world, oracle = arm_world(scene.robot), Oracle(scene.obstacles)
        scene.install(world)
        peer, g, times = PoseDLSPeer(world), torch.Generator().manual_seed(0), []
        for p, o in list(zip(pose.positions, pose.orientations))[:goals]:
            run = peer.solve_pose(torch.tensor(p), o, TIMEOUT_S, g, first_only=True)
            if run.solutions and judge(oracle, run.solutions[0], p, o):
                times.append(run.first_s)
        world.close()
        out["pose"][name] = {"torch 6-D DLS": _row(times, min(goals, len(pose)))}
    return out


def run_node(s: NodeSpeedSettings) -> dict:
    """Everything above, one server per mode (position-only, full pose), then the peers."""
    results: dict = {"position": {}, "pose": {}, "batch": [], "closed_loop": []}
    with running_server(list(POSITION_ONLY)) as (_, client):
        results["floor"] = floor(client)
        for name in s.scenes:
            results["position"][name] = position_round_trips(client, name, s.goals)
            print(f"  node, position, {name}: {results['position'][name]['round_trip_ms']['p50']:.1f} ms median", flush=True)
        if "free" in s.scenes:
            results["idle_free"] = position_round_trips(client, "free", s.goals, idle_s=IDLE_S)
        results["batch"] += batch(client, s.batch_sizes, s.batch_timeout_s, full_pose=False)
        results["closed_loop"] = closed_loop(s.clients, s.loop_s)
    with running_server() as (_, client):
        for name in s.pose_scenes:
            results["pose"][name] = pose_round_trips(client, name, s.goals)
            print(f"  node, full pose, {name}: {results['pose'][name]['round_trip_ms']['p50']:.1f} ms median", flush=True)
        results["batch"] += batch(client, s.batch_sizes, s.batch_timeout_s, full_pose=True)
    results["peers"] = peers(s.scenes, s.pose_scenes, s.peer_goals)
    return results
