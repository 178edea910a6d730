"""Benchmark scenes as data: obstacles, target regions, and goals certified independently.

A scene file (`bench/scenes/<name>.yaml`) holds obstacles (SolidPrimitive semantics), one or more target
regions and its goals, each with a witness found by an independent certifier (`bench.certify`,
Pinocchio + Coal, no code shared with the pipeline). Goals are drawn uniformly in the regions and kept
only when random restarts certify them, and the file records how many were drawn, so the share that is
solvable at all is known; or, in a scene too tight for restarts (`certification: {method: walk}`), they
are the tips of collision-free configurations a random walk led into the regions. `mace-ros
scene-targets` (re)writes them.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from bench.certify import CertifyConfig, WalkConfig, certify, walk_into_region
from bench.oracle import ROBOTS, Oracle
from mace_ros.errors import InvalidInputError
from mace_ros.paths import config_path
from mace_ros.world.collision import AddObject, CollisionWorld, RemoveObject
from mace_ros.world.robot import RobotModel
from mace_ros.world.shapes import Obstacle, Pose, Primitive

SCENES_DIR = Path(__file__).resolve().parent / "scenes"
SCENE_NAMES = ("free", "wall", "window", "box", "table", "shelf", "side_box", "low_wall", "shelf3", "slot", "tunnel", "back_cubby")
HARD_SCENES = ("side_box", "low_wall", "shelf3", "slot", "tunnel", "back_cubby")  # mm to few-cm clearance; random restarts miss some in 0.1 s
UR5_SCENES = ("ur5_free", "ur5_table", "ur5_shelf")  # the second arm's (`robot: ur5`)

Region = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass
class Scene:
    name: str
    description: str
    obstacles: list[Obstacle]
    regions: list[Region]  # goals are drawn in each in turn, uniformly inside it
    targets: torch.Tensor  # (n, 3)
    witnesses: torch.Tensor  # (n, dof)
    drawn: int | None = None  # goals drawn to find these targets (None: not recorded)
    path: Path | None = None
    robot: str = "panda"  # the arm the goals are certified for (a key of `oracle.ROBOTS`)
    certified_by: str = "restarts"  # "restarts": goals drawn, then certified; "walk": witnesses first

    def oracle(self) -> Oracle:
        """The independent judge of this scene's answers: its arm among its obstacles."""
        return Oracle(self.obstacles, robot=ROBOTS[self.robot]())

    def install(self, world: CollisionWorld) -> int:
        """Replace the world's obstacles with this scene's, in one atomic edit."""
        return world.apply([RemoveObject(i) for i in world.obstacles()] + [AddObject(o) for o in self.obstacles])


def by_robot(names: Sequence[str]) -> dict[str, list[str]]:
    """Scene names grouped by the arm they were certified for, in order: a bench starts one node per arm."""
    groups: dict[str, list[str]] = {}
    for name in names:
        groups.setdefault(load_scene(name).robot, []).append(name)
    return groups


def arm_world(robot_name: str) -> CollisionWorld:
    """The node's own model of the arm (for the peers, which share the node's exact check), zero padding."""
    return CollisionWorld(RobotModel.from_config(config_path(f"{robot_name}.yaml")), padding=0.0)


def scene_path(name_or_path: str | os.PathLike) -> Path:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        return path
    return SCENES_DIR / f"{name_or_path}.yaml"


def _pose(raw: dict | None) -> Pose:
    raw = raw or {}
    return Pose(tuple(raw.get("position", (0, 0, 0))), tuple(raw.get("orientation", (0, 0, 0, 1))))


def load_scene(name_or_path: str | os.PathLike) -> Scene:
    path = scene_path(name_or_path)
    if not path.is_file():
        raise InvalidInputError(f"no scene {name_or_path!r} (looked for {path})")
    raw = yaml.safe_load(path.read_text())
    obstacles = [
        Obstacle(
            o["id"],
            _pose(o.get("pose")),
            tuple(Primitive(p["type"], tuple(p["dimensions"]), _pose(p.get("pose"))) for p in o["primitives"]),
        )
        for o in raw.get("obstacles") or []
    ]
    regions = raw.get("target_regions") or [raw["target_region"]]
    found = raw.get("targets") or []
    return Scene(
        name=raw["name"],
        description=raw.get("description", ""),
        obstacles=obstacles,
        regions=[(tuple(r["min"]), tuple(r["max"])) for r in regions],
        targets=torch.tensor([t["position"] for t in found], dtype=torch.float32).reshape(-1, 3),
        witnesses=torch.tensor([t["witness"] for t in found], dtype=torch.float32).reshape(len(found), -1) if found else torch.empty(0, 7),
        drawn=(raw.get("certification") or {}).get("drawn"),
        certified_by=(raw.get("certification") or {}).get("method", "restarts"),
        path=path,
        robot=raw.get("robot", "panda"),
    )


def draw_goal(scene: Scene, index: int, rng: np.random.Generator) -> np.ndarray:
    """Goal `index`: uniform in region `index mod #regions`, so every region gets its share."""
    lo, hi = (np.array(v) for v in scene.regions[index % len(scene.regions)])
    return np.round(rng.uniform(lo, hi), 6)  # rounded as written, so the witness is certified for the stored goal


def certify_goals(scene: Scene, n: int, seed: int = 0, max_draws: int = 200, config: CertifyConfig = CertifyConfig(),
                  log=print) -> tuple[np.ndarray, np.ndarray, int]:
    """Draw goals until `n` are certified (or `max_draws` were tried): (goals, witnesses, drawn)."""
    oracle = scene.oracle()
    rng = np.random.default_rng(seed)
    goals: list[np.ndarray] = []
    witnesses: list[np.ndarray] = []
    drawn = 0
    started = time.perf_counter()
    while len(goals) < n and drawn < max_draws:
        goal = draw_goal(scene, drawn, rng)
        drawn += 1
        found = certify(oracle, goal, rng, config)
        witness = None if found.witness is None else np.round(found.witness, 9)
        if witness is not None and oracle.valid_one(witness, goal, tol=1e-4):
            goals.append(goal)
            witnesses.append(witness)
        log(f"  {scene.name}: goal {drawn} {goal.tolist()} {'certified' if witness is not None else 'not certified'} "
            f"after {found.restarts} restarts, {found.seconds:.2f} s ({len(goals)} certified, {time.perf_counter() - started:.0f} s)")
    return np.array(goals).reshape(-1, 3), np.array(witnesses).reshape(len(goals), len(oracle.lower)), drawn


def walk_goals(scene: Scene, n: int, seed: int = 0, walks: int = 6, config: WalkConfig = WalkConfig(),
               log=print) -> tuple[np.ndarray, np.ndarray]:
    """`n` goals, witnesses first: independent walks into region `i mod #regions` in turn, each giving
    its share of goals from configurations picked at random among where it ended: (goals, witnesses)."""
    oracle = scene.oracle()
    rng = np.random.default_rng(seed)
    per_walk = int(np.ceil(n / walks))
    goals: list[np.ndarray] = []
    witnesses: list[np.ndarray] = []
    started, stalled = time.perf_counter(), 0
    while len(goals) < n:
        low, high = scene.regions[(len(goals) // per_walk) % len(scene.regions)]
        ends = walk_into_region(oracle, low, high, rng, config)
        if ends is None:
            stalled += 1
            log(f"  {scene.name}: a walk stalled short of {low}..{high} ({stalled} so far)")
            if stalled > walks:
                raise RuntimeError(f"{scene.name}: the walks do not reach the region {low}..{high}")
            continue
        for witness in ends[rng.permutation(len(ends))[:per_walk]]:
            witness = np.round(witness, 9)
            goal = np.round(oracle.fk(witness), 6)  # rounded as written; the witness must still pass for it
            if oracle.valid_one(witness, goal, tol=1e-4) and len(goals) < n:
                goals.append(goal)
                witnesses.append(witness)
        log(f"  {scene.name}: {len(goals)}/{n} goals after a walk, {time.perf_counter() - started:.0f} s")
    return np.array(goals).reshape(-1, 3), np.array(witnesses).reshape(len(goals), len(oracle.lower))


def restart_record(drawn: int, certified: int, seed: int, config: CertifyConfig) -> str:
    return (f"certification: {{drawn: {drawn}, certified: {certified}, seed: {seed}, max_restarts: {config.max_restarts}, "
            f"budget_s: {config.budget_s}}}  # `mace-ros scene-targets`: random-restart DLS (Pinocchio), oracle-checked")


def walk_record(certified: int, seed: int, walks: int, config: WalkConfig) -> str:
    return (f"certification: {{method: walk, certified: {certified}, seed: {seed}, walks: {walks}, population: {config.population}}}"
            f"  # `mace-ros scene-targets --walk`: tips of collision-free configurations walked into the region (Pinocchio + Coal)")


def write_targets(path: Path, goals: np.ndarray, witnesses: np.ndarray, record: str) -> None:
    """Rewrite the scene file's `certification` (`record`: one of the `*_record` lines) and `targets`,
    keeping everything before them as written."""
    text = path.read_text()
    head = text.split("\ncertification:")[0].split("\ntargets:")[0].rstrip() + "\n"
    lines = [record, "targets:  # witness = a configuration the oracle accepts for this goal"]
    for t, w in zip(goals.tolist(), witnesses.tolist()):
        lines.append(f"  - position: [{', '.join(f'{v:.6f}' for v in t)}]")
        lines.append(f"    witness: [{', '.join(f'{v:.9f}' for v in w)}]")
    path.write_text(head + "\n".join(lines) + "\n")


def region_contains(scene: Scene, points: np.ndarray) -> np.ndarray:
    """(n, 3) → (n,) bool: inside some target region (1e-4 m slack for rounding)."""
    inside = [np.all((points >= np.array(lo) - 1e-4) & (points <= np.array(hi) + 1e-4), axis=1) for lo, hi in scene.regions]
    return np.any(inside, axis=0)
