"""Training data for the priors: random self-collision-free configurations and their tip poses.

Each file stores the tip position and rotation, so one generated file trains both the position and
the pose prior.

The work is cut into fixed-size chunks, each with its own seed derived from the run's seed, so the
result is the same whatever the number of worker processes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from mace_ros.errors import InvalidInputError
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG, RobotModel

CHUNK = 20_000


@dataclass
class Dataset:
    q: np.ndarray  # (N, dof) float32
    tip: np.ndarray  # (N, 3) float32
    meta: dict
    rotation: np.ndarray | None = None  # (N, 3, 3) float32 tip rotations; None in files made before poses

    def save(self, path: str | os.PathLike) -> None:
        extra = {} if self.rotation is None else {"rotation": self.rotation}
        np.savez_compressed(path, q=self.q, tip=self.tip, meta=np.array(json.dumps(self.meta)), **extra)

    @staticmethod
    def load(path: str | os.PathLike) -> "Dataset":
        with np.load(path) as f:
            rotation = f["rotation"] if "rotation" in f.files else None
            return Dataset(f["q"], f["tip"], json.loads(str(f["meta"])), rotation)


_worker_state: dict = {}


def _init_worker(robot_config: str) -> None:
    torch.set_num_threads(1)
    from mace_ros.world.collision import CollisionWorld

    robot = RobotModel.from_config(robot_config)
    _worker_state["robot"] = robot
    _worker_state["world"] = CollisionWorld(robot, padding=0.0, exact=False)


def _chunk(args: tuple[int, int, int]) -> np.ndarray:
    """`count` self-collision-free configurations for chunk `index` of a run seeded with `seed`."""
    seed, index, count = args
    robot, world = _worker_state["robot"], _worker_state["world"]
    rng = np.random.default_rng([seed, index])
    lower, upper = np.array(robot.spec.lower), np.array(robot.spec.upper)
    kept: list[np.ndarray] = []
    have = 0
    while have < count:
        q = rng.uniform(lower, upper, size=(count, robot.dof)).astype(np.float32)
        free = ~world.collides(q, include_world=False).numpy()
        kept.append(q[free])
        have += int(free.sum())
    return np.concatenate(kept)[:count]


def generate(
    n: int, seed: int = 0, workers: int | None = None, robot_config: str | os.PathLike = DEFAULT_ROBOT_CONFIG, progress: bool = True
) -> Dataset:
    if n < 1:
        raise InvalidInputError(f"dataset size must be positive, got {n}")
    workers = workers or os.cpu_count() or 1
    start = time.perf_counter()
    jobs = [(seed, i, min(CHUNK, n - i * CHUNK)) for i in range((n + CHUNK - 1) // CHUNK)]
    chunks: list[np.ndarray] = []
    with mp.get_context("spawn").Pool(workers, _init_worker, (str(robot_config),)) as pool:
        for chunk in tqdm(pool.imap(_chunk, jobs), total=len(jobs), desc="configurations", unit="chunk", disable=not progress):
            chunks.append(chunk)
    q = np.concatenate(chunks)
    robot = RobotModel.from_config(robot_config)
    poses = torch.cat([robot.tip_pose(torch.from_numpy(part)) for part in np.array_split(q, max(1, len(q) // 100_000))])
    meta = {
        **robot.spec.identity(),
        "n": int(n),
        "seed": int(seed),
        "chunk": CHUNK,
        "urdf": robot.spec.urdf_path.name,
        "self_collision_pairs": [list(p) for p in robot.spec.self_collision_pairs],
        "fixed_joints": robot.spec.fixed_joints,
        "seconds": round(time.perf_counter() - start, 1),
        "workers": workers,
    }
    return Dataset(q, poses[:, :3, 3].numpy().astype(np.float32), meta, poses[:, :3, :3].numpy().astype(np.float32))
