"""`mace-ros bench pose`: full-pose IK (1 mm, 0.01 rad) on goals certified independently, node and peers.

Goals (`mace-ros scene-targets --pose`): configurations drawn uniformly in the official joint limits,
kept when the independent oracle (`bench.oracle`: Pinocchio + Coal on the official meshes,
zero padding, no code shared with the pipeline) finds them collision-free in the scene and
panda_hand inside the scene's goal region (goal i in region i mod #regions); the goal is panda_hand's
pose in panda_link0 (position, unit quaternion x, y, z, w with w >= 0, from Pinocchio's FK) and the
configuration is its witness. They are stored per scene in `bench/data/pose_<scene>.npz`
with how many configurations were drawn to find them.

The bench asks each method for every goal with a 0.1 s budget: the node (`ik_server` as a
subprocess, through rclpy: `compute_ik` and `~/sample_ik` for 16 with the goal's orientation) and the
full-pose peers of `bench.peers`. Every answer, the node's SUCCESS answers and the peers'
accepted ones, is judged here with Pinocchio FK (position and orientation error, not the node's
reported errors) and the oracle's collision check; a claimed answer the oracle rejects is a false
claim.
"""

from __future__ import annotations

import inspect
import os
import platform
import statistics
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch

from bench import write_report
from bench.oracle import Oracle, arm_config
from bench.peers import ANGLE_TOLERANCE, DISTINCT, TOLERANCE, PeerRun, PoseDLSPeer, PosePyBulletPeer, count_distinct
from bench.scenes import Scene, arm_world, by_robot, load_scene, region_contains

SUCCESS = 1  # moveit_msgs/MoveItErrorCodes.SUCCESS
_DLS = inspect.signature(PoseDLSPeer).parameters  # the peer's defaults, for the report
POSE_SCENES = ("free", "table", "shelf", "shelf3", "side_box")
DATA_DIR = Path(__file__).resolve().parent / "data"


# ---- goals ------------------------------------------------------------------------------------------
@dataclass
class PoseGoals:
    scene: str
    positions: np.ndarray  # (n, 3) panda_hand in panda_link0
    orientations: np.ndarray  # (n, 4) unit quaternions x, y, z, w (w >= 0)
    witnesses: np.ndarray  # (n, 7) oracle-valid configurations reaching them
    drawn: int  # uniform configurations drawn to find them
    in_region: int  # of those, with the tip in a goal region and checked by the oracle (the rest of these collided)
    seed: int

    def __len__(self) -> int:
        return len(self.positions)


def pose_path(scene: str, data_dir: str | os.PathLike = DATA_DIR) -> Path:
    return Path(data_dir) / f"pose_{scene}.npz"


def tip_xyzquat(oracle: Oracle, q: Sequence[float]) -> np.ndarray:
    """(7,): the tip's position and unit quaternion (x, y, z, w), w >= 0, by Pinocchio."""
    xyzquat = np.asarray(pin.SE3ToXYZQUAT(pin.SE3(oracle.tip_pose(q)))).copy()
    xyzquat[3:] /= np.linalg.norm(xyzquat[3:])
    return xyzquat if xyzquat[6] >= 0 else np.concatenate([xyzquat[:3], -xyzquat[3:]])


def certify_pose_goals(scene: Scene, n: int = 30, seed: int = 0, batch: int = 20_000, max_draws: int = 5_000_000,
                       log=print) -> PoseGoals:
    """Rejection sampling in the joint limits: tip in region i mod #regions for goal i, oracle-collision-free."""
    oracle = scene.oracle()
    rng = np.random.default_rng(seed)
    regions = len(scene.regions)
    wanted = [len(range(r, n, regions)) for r in range(regions)]
    found: list[list[np.ndarray]] = [[] for _ in range(regions)]
    drawn = in_region = 0
    started = time.perf_counter()
    while any(len(f) < w for f, w in zip(found, wanted)) and drawn < max_draws:
        q = rng.uniform(oracle.lower, oracle.upper, size=(batch, len(oracle.lower)))
        tips = oracle.fk(q)
        drawn += batch
        for r, (lo, hi) in enumerate(scene.regions):
            if len(found[r]) >= wanted[r]:
                continue
            for c in q[region_contains(replace(scene, regions=[(lo, hi)]), tips)]:
                if len(found[r]) >= wanted[r]:
                    break
                in_region += 1
                if not oracle.collides(c):
                    found[r].append(c)
        log(f"  {scene.name}: {sum(map(len, found))}/{n} after {drawn} draws ({in_region} in a region), "
            f"{time.perf_counter() - started:.0f} s")
    order = [found[i % regions][i // regions] for i in range(n) if i // regions < len(found[i % regions])]
    witnesses = np.array(order).reshape(-1, len(oracle.lower))
    poses = np.array([tip_xyzquat(oracle, w) for w in witnesses]).reshape(-1, 7)
    for w, p in zip(witnesses, poses):  # the stored goal is the witness's own pose: it must pass the judge
        assert oracle.valid_pose_one(w, p[:3], p[3:], tol=1e-9, angle_tol=1e-9), (scene.name, w)
    return PoseGoals(scene.name, poses[:, :3], poses[:, 3:], witnesses, drawn, in_region, seed)


def save_goals(goals: PoseGoals, data_dir: str | os.PathLike = DATA_DIR) -> Path:
    path = pose_path(goals.scene, data_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, scene=goals.scene, positions=goals.positions, orientations=goals.orientations,
             witnesses=goals.witnesses, drawn=goals.drawn, in_region=goals.in_region, seed=goals.seed)
    return path


def load_goals(scene: str, data_dir: str | os.PathLike = DATA_DIR) -> PoseGoals:
    path = pose_path(scene, data_dir)
    if not path.is_file():
        raise FileNotFoundError(f"no full-pose goals for {scene!r} at {path}: run `mace-ros scene-targets --pose {scene}`")
    with np.load(path) as z:
        return PoseGoals(str(z["scene"]), z["positions"], z["orientations"], z["witnesses"], int(z["drawn"]),
                         int(z["in_region"]), int(z["seed"]))


# ---- judging ----------------------------------------------------------------------------------------
def judge(oracle: Oracle, q: np.ndarray, position: np.ndarray, orientation: np.ndarray) -> bool:
    """The bench's verdict on one answer: limits, 1 mm and 0.01 rad by Pinocchio FK, oracle collision-free."""
    return oracle.valid_pose_one(q, position, orientation, tol=TOLERANCE, angle_tol=ANGLE_TOLERANCE)


def _why(valid: bool, round_trip_s: float, budget_s: float, code) -> str:
    """Why a node call is not a success within the budget ('' when it is), for the report."""
    if not valid:
        return f"{code.val}: {code.message}"
    return f"valid but over the budget ({round_trip_s * 1e3:.0f} ms)" if round_trip_s > budget_s else ""


@dataclass
class Tally:
    """One method on one scene. success: a verified answer within the budget; ttf: time to the first
    verified answer (compute_ik: its round trip; a peer: when it found it; sample_ik: its round trip);
    distinct: verified answers more than 0.1 rad apart within the budget."""

    goals: int = 0
    success: int = 0
    ttf_s: list[float] = field(default_factory=list)
    distinct: list[int] = field(default_factory=list)
    answers: int = 0
    false_claims: int = 0
    messages: dict[str, int] = field(default_factory=dict)

    def add(self, ok: bool, ttf_s: float | None, n_distinct: int | None, answers: int, false: int, message: str = "") -> None:
        self.goals += 1
        self.success += bool(ok)
        if ok and ttf_s is not None:
            self.ttf_s.append(ttf_s)
        if n_distinct is not None:
            self.distinct.append(n_distinct)
        self.answers += answers
        self.false_claims += false
        if message:
            key = message[:80]
            self.messages[key] = self.messages.get(key, 0) + 1

    def summary(self) -> dict:
        return {
            "goals": self.goals,
            "success_0.1s": self.success / max(self.goals, 1),
            "median_ttf_ms": statistics.median(self.ttf_s) * 1e3 if self.ttf_s else float("nan"),
            "median_distinct": statistics.median(self.distinct) if self.distinct else float("nan"),
            "min_distinct": min(self.distinct) if self.distinct else float("nan"),
            "answers": self.answers,
            "false_claims": self.false_claims,
            "failure_messages": dict(sorted(self.messages.items(), key=lambda kv: -kv[1])[:5]),
        }


def judge_peer(run: PeerRun, oracle: Oracle, position: np.ndarray, orientation: np.ndarray, budget_s: float, tally: Tally) -> None:
    valid = [judge(oracle, q, position, orientation) for q in run.solutions]
    within = [v and t <= budget_s for v, t in zip(valid, run.found_s)]
    first = next((t for t, v in zip(run.found_s, within) if v), None)
    tally.add(first is not None, first, count_distinct([q for q, v in zip(run.solutions, within) if v]), len(valid), valid.count(False))


@dataclass(frozen=True)
class PoseBenchSettings:
    timeout_s: float = 0.1  # per request, and the peers' budget per goal
    sample_n: int = 16
    goals: int | None = None  # per scene; None: all stored
    node: bool = True  # False: peers only (the test, or before the node honours orientation)
    # Issue 9's bar.
    free_min_success: float = 0.99
    free_max_median_ttf_ms: float = 20.0
    free_min_distinct: int = 8
    scene_min_success: float = 0.95
    branch_goals: int = 10  # per scene of a 6-joint arm: goals whose solution branches are counted


def bench_scene(name: str, settings: PoseBenchSettings, world, client=None, data_dir: str | os.PathLike = DATA_DIR,
                log=print) -> dict:
    scene = load_scene(name)
    goals = load_goals(name, data_dir)
    n = len(goals) if settings.goals is None else min(settings.goals, len(goals))
    oracle = scene.oracle()
    joints = oracle.robot.arm_joints
    scene.install(world)
    methods = ["peer 6-D DLS", "peer PyBullet"]
    if client is not None:
        from mace_ros.ros.client import scene_objects

        client.clear()
        applied = client.apply(scene_objects(scene.obstacles))
        if not applied.success:
            raise RuntimeError(f"the node refused scene {name}: {applied.message}")
        methods = ["node compute_ik", f"node sample_ik {settings.sample_n}"] + methods
    tallies = {m: Tally() for m in methods}
    dls, pybullet = PoseDLSPeer(world), PosePyBulletPeer(world)
    generator, rng = torch.Generator().manual_seed(0), np.random.default_rng(0)
    budget = settings.timeout_s
    try:
        for i in range(n):
            position, orientation = goals.positions[i], goals.orientations[i]
            quat = tuple(float(v) for v in orientation)
            if client is not None:
                start = time.perf_counter()
                r = client.compute_ik(position.tolist(), timeout=budget, orientation=quat)
                rt = time.perf_counter() - start
                claimed = r.error_code.val == SUCCESS
                valid = claimed and judge(oracle, arm_config(r.solution.joint_state, joints), position, orientation)
                tallies["node compute_ik"].add(valid and rt <= budget, rt, None, int(claimed), int(claimed and not valid),
                                               _why(valid, rt, budget, r.error_code))
                start = time.perf_counter()
                r = client.sample_ik(position.tolist(), num_solutions=settings.sample_n, timeout=budget, orientation=quat)
                rt = time.perf_counter() - start
                configs = [arm_config(js, joints) for js in r.solutions] if r.error_code.val == SUCCESS else []
                ok = [q for q in configs if judge(oracle, q, position, orientation)]
                # Answers arrive together; those of a call over its budget are not answers within it.
                n_distinct = count_distinct(ok) if rt <= budget else 0
                tallies[f"node sample_ik {settings.sample_n}"].add(
                    n_distinct > 0, rt, n_distinct, len(configs), len(configs) - len(ok),
                    _why(bool(ok), rt, budget, r.error_code))
            target = torch.as_tensor(position, dtype=world.robot.dtype)
            judge_peer(dls.solve_pose(target, orientation, budget, generator), oracle, position, orientation, budget,
                       tallies["peer 6-D DLS"])
            judge_peer(pybullet.solve_pose(target, orientation, budget, rng), oracle, position, orientation, budget,
                       tallies["peer PyBullet"])
    finally:
        pybullet.close()
    out = {"goals": n, "drawn": goals.drawn, "in_region": goals.in_region, "methods": {m: t.summary() for m, t in tallies.items()}}
    log(f"  {name}: " + ", ".join(f"{m} {t['success_0.1s']:.2f}" for m, t in out["methods"].items()))
    return out


def _fmt(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def verdict(name: str, methods: dict, settings: PoseBenchSettings) -> str:
    """Issue 9's bar, read off the node rows (compute_ik: success and ttf; sample_ik: distinct)."""
    node = methods.get("node compute_ik")
    if node is None:
        return "no node rows"
    sample = methods[f"node sample_ik {settings.sample_n}"]
    misses = []
    if node["false_claims"] + sample["false_claims"]:
        misses.append("false claims")
    if name == "free":
        if node["success_0.1s"] < settings.free_min_success:
            misses.append(f"success < {settings.free_min_success:.0%}")
        if not node["median_ttf_ms"] <= settings.free_max_median_ttf_ms:
            misses.append(f"median ttf > {settings.free_max_median_ttf_ms:g} ms")
        if not sample["median_distinct"] >= settings.free_min_distinct:
            misses.append(f"median distinct < {settings.free_min_distinct}")
    else:
        if node["success_0.1s"] < settings.scene_min_success:
            misses.append(f"success < {settings.scene_min_success:.0%}")
        best = max(methods[m]["success_0.1s"] for m in methods if m.startswith("peer"))
        if node["success_0.1s"] < best:
            misses.append("< best peer success")
    return "meets" if not misses else "misses: " + ", ".join(misses)


def tables(results: dict, settings: PoseBenchSettings) -> str:
    lines = ["| scene | goals (drawn, in region) | method | success within 0.1 s | median ms to first verified | "
             "distinct within 0.1 s (median, min) | answers | false claims |",
             "|---|---|---|---|---|---|---|---|"]
    for name, row in results.items():
        for method, r in row["methods"].items():
            dist = "-" if method == "node compute_ik" else f"{_fmt(r['median_distinct'], 'g')}, {_fmt(r['min_distinct'], 'g')}"
            lines.append(f"| {name} | {row['goals']} ({row['drawn']}, {row['in_region']}) | {method} | {r['success_0.1s']:.3f} | "
                         f"{_fmt(r['median_ttf_ms'], '.1f')} | {dist} | {r['answers']} | {r['false_claims']} |")
    if any("node compute_ik" in row["methods"] for row in results.values()):
        lines += ["", "| scene | verdict (node vs the target) |", "|---|---|"]
        lines += [f"| {name} | {verdict(name, row['methods'], settings)} |" for name, row in results.items()]
    counted = [(name, row["branches"]) for name, row in results.items() if "branches" in row]
    if counted:
        asked, timeout = counted[0][1]["asked"], counted[0][1]["timeout_s"]
        lines += ["", f"Solution branches of a 6-joint arm (verified answers distinct once each joint is taken modulo a full "
                  f"turn) among `sample_ik({asked}, {timeout:g} s)`'s answers, against an exhaustive reference (6-D DLS on "
                  f"Pinocchio from 400 uniform seeds, every result judged here):", "",
                  "| scene | goals | node: median branches | reference: median branches | node / reference, all goals |", "|---|---|---|---|---|"]
        lines += [f"| {name} | {len(b['goals'])} | {b['median_node']:g} | {b['median_reference']:g} | {b['share_of_reference']:.2f} |"
                  for name, b in counted]
    return "\n".join(lines)


def run(report_dir: str | os.PathLike | None = "bench/reports", settings: PoseBenchSettings = PoseBenchSettings(),
        scenes: Sequence[str] = POSE_SCENES, server_args: Sequence[str] = (), data_dir: str | os.PathLike = DATA_DIR,
        log=print) -> dict:
    torch.set_num_threads(1)  # the node has its own threads; the peers run one at a time here
    started = time.perf_counter()
    results, server_log = {}, ""
    arms = by_robot(scenes)
    for robot_name, names in arms.items():  # one node per arm, started for it
        world = arm_world(robot_name)
        try:
            if settings.node:
                from bench.server import ServerProcess, arm_args
                from mace_ros.ros.client import IKClient

                server = ServerProcess(arm_args(robot_name, server_args))
                try:
                    client = IKClient(timeout=120)
                    try:
                        for name in names:
                            results[name] = bench_scene(name, settings, world, client, data_dir, log)
                            if world.robot.dof == 6:
                                results[name]["branches"] = branch_counts(client, name, settings.branch_goals)
                    finally:
                        client.close()
                finally:
                    server_log += server.stop()
            else:
                for name in names:
                    results[name] = bench_scene(name, settings, world, None, data_dir, log)
        finally:
            world.close()
    text = tables(results, settings)
    log(text)
    if report_dir is None:
        return results
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
    node_text = (f"`ik_server` ran as a subprocess ({' '.join(server_args) or 'default parameters'}); every node call is a "
                 f"round trip through rclpy with the goal's orientation. compute_ik: success = a verified answer within "
                 f"{settings.timeout_s:g} s of round trip, and that round trip is its time to the first verified answer. "
                 f"sample_ik({settings.sample_n}): the answers of a call within {settings.timeout_s:g} s, success = one of "
                 f"them verified, its time = the round trip. " if settings.node else "Peers only (`--no-node`). ")
    write_report(
        report_dir, "pose" if list(arms) == ["panda"] else "pose_" + "_".join(arms),
        {"settings": asdict(settings), "machine": machine, "server_args": list(server_args), "scenes": results,
         "tolerances": {"position_m": TOLERANCE, "orientation_rad": ANGLE_TOLERANCE, "distinct_rad": DISTINCT}},
        f"# Full-pose benchmark: 1 mm and 0.01 rad on independently certified goals\n\n"
        f"`mace-ros bench pose` on {machine}; {time.perf_counter() - started:.0f} s. Goals from `mace-ros scene-targets --pose`: "
        f"configurations drawn uniformly in the official limits, kept when the oracle (Pinocchio + Coal, the arm's official "
        f"meshes and SRDF, zero padding; arms: {', '.join(arms)}) finds them collision-free with the tip in the scene's goal "
        f"region; the goal is that configuration's tip pose in the base frame, the configuration its witness "
        f"(`bench/data/pose_<scene>.npz`; drawn = configurations drawn, in region = those with the tip in a region, "
        f"checked for collisions, of which the colliding ones were dropped).\n\n"
        f"Every answer is judged here: official limits, position error <= {TOLERANCE * 1e3:g} mm and orientation error "
        f"(|log3(R_goalᵀ R)|) <= {ANGLE_TOLERANCE:g} rad by Pinocchio FK, collision-free by the oracle. A false claim is an "
        f"answer a method returned as valid that this judge rejects. Distinct: verified answers more than {DISTINCT} rad "
        f"apart (joint-space L2). {node_text}Peers ({settings.timeout_s:g} s per goal, run in this process): random-restart "
        f"6-D DLS (torch, batches of {_DLS['batch'].default} seeds, residual = position error and {_DLS['rotation_scale'].default:g} x rotation error; the TRAC-IK approach) and "
        f"PyBullet `calculateInverseKinematics` with `targetOrientation` from random seeds, both accepting with the node's "
        f"exact check (`CollisionWorld.verify`, padding 0); their time is when they found the first answer, distinct = "
        f"answers found within the budget.\n\n{text}\n"
        + (f"\nNode log tail:\n\n```\n{server_log[-1500:]}\n```\n" if settings.node else ""),
    )
    return results


# ---- how many of a 6-joint arm's solutions are found -------------------------------------------------
def wrapped_distinct(configs: Sequence[np.ndarray], threshold: float = DISTINCT) -> int:
    """Distinct configurations once each joint is taken modulo a full turn: for a 6-joint arm, the
    pose's solution branches (a UR has up to 8), however many turns its ±2π joints add."""
    kept: list[np.ndarray] = []
    for q in configs:
        if all(np.linalg.norm(np.angle(np.exp(1j * (np.asarray(q) - k)))) > threshold for k in kept):
            kept.append(np.asarray(q))
    return len(kept)


def reference_branches(oracle: Oracle, position: np.ndarray, orientation: np.ndarray, rng: np.random.Generator,
                       restarts: int = 400, iterations: int = 60, damping: float = 1e-3) -> list[np.ndarray]:
    """An exhaustive search's valid full-pose solutions: damped least squares on the 6-D pose error
    (Pinocchio's log map and Jacobian) from `restarts` uniform seeds, each result judged here."""
    goal = pin.XYZQUATToSE3(np.array([*position, *orientation], dtype=float))
    found = []
    for _ in range(restarts):
        q = rng.uniform(oracle.lower, oracle.upper)
        for _ in range(iterations):
            tip, jac = oracle.pose_jacobian(q)
            error = pin.log6(tip.inverse() * goal).vector
            if np.linalg.norm(error) < 1e-7:
                break
            q = np.clip(q + jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(6), error), oracle.lower, oracle.upper)
        if judge(oracle, q, position, orientation):
            found.append(q)
    return found


def branch_counts(client, scene_name: str, n_goals: int, timeout_s: float = 0.5, asked: int = 64) -> dict:
    """Per goal of a 6-joint arm's scene: the solution branches among `sample_ik(asked, timeout_s)`'s
    valid answers, against those the exhaustive reference finds."""
    scene, goals = load_scene(scene_name), load_goals(scene_name)
    oracle, rng = scene.oracle(), np.random.default_rng(0)
    rows = []
    for i in range(min(n_goals, len(goals))):
        position, orientation = goals.positions[i], goals.orientations[i]
        r = client.sample_ik(position.tolist(), num_solutions=asked, timeout=timeout_s, orientation=tuple(map(float, orientation)))
        configs = [arm_config(js, oracle.robot.arm_joints) for js in r.solutions] if r.error_code.val == SUCCESS else []
        node = wrapped_distinct([q for q in configs if judge(oracle, q, position, orientation)])
        rows.append({"node": node, "reference": wrapped_distinct(reference_branches(oracle, position, orientation, rng))})
    return {"asked": asked, "timeout_s": timeout_s, "goals": rows,
            "median_node": statistics.median(r["node"] for r in rows), "median_reference": statistics.median(r["reference"] for r in rows),
            "share_of_reference": sum(r["node"] for r in rows) / max(1, sum(r["reference"] for r in rows))}
