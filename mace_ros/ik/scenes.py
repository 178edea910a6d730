"""Benchmark scenes described as data: obstacles plus targets that are known to be solvable.

A scene file (`scenes/<name>.yaml`) holds obstacles (SolidPrimitive semantics), a target region and
the targets found in it. A target counts only with a witness: a configuration, stored beside it,
that reaches it and is collision-free in both checkers. `mace-ros scene-targets` finds them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from mace_ros.errors import InvalidInputError
from mace_ros.paths import share_dir
from mace_ros.world.collision import AddObject, CollisionWorld, RemoveObject
from mace_ros.world.shapes import Obstacle, Pose, Primitive

SCENE_NAMES = ("free", "wall", "window", "box", "table", "shelf")


@dataclass
class Scene:
    name: str
    description: str
    obstacles: list[Obstacle]
    region_min: tuple[float, float, float]
    region_max: tuple[float, float, float]
    targets: torch.Tensor  # (n, 3)
    witnesses: torch.Tensor  # (n, dof)
    path: Path | None = None

    def install(self, world: CollisionWorld) -> int:
        """Replace the world's obstacles with this scene's, in one atomic edit."""
        return world.apply([RemoveObject(i) for i in world.obstacles()] + [AddObject(o) for o in self.obstacles])


def scene_path(name_or_path: str | os.PathLike) -> Path:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        return path
    return share_dir() / "scenes" / f"{name_or_path}.yaml"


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
    found = raw.get("targets") or []
    return Scene(
        name=raw["name"],
        description=raw.get("description", ""),
        obstacles=obstacles,
        region_min=tuple(raw["target_region"]["min"]),
        region_max=tuple(raw["target_region"]["max"]),
        targets=torch.tensor([t["position"] for t in found], dtype=torch.float32).reshape(-1, 3),
        witnesses=torch.tensor([t["witness"] for t in found], dtype=torch.float32).reshape(len(found), -1) if found else torch.empty(0, 7),
        path=path,
    )


def find_targets(
    scene: Scene, world: CollisionWorld, n: int, seed: int = 0, batch: int = 200_000, max_draws: int = 20_000_000
) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform joint draws until `n` spread-out ones put the tip in the region and pass both checkers.

    Uniform draws keep the targets unbiased: they are not chosen by what the prior finds easy.
    """
    robot = world.robot
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(scene.region_min), torch.tensor(scene.region_max)
    targets: list[torch.Tensor] = []
    witnesses: list[torch.Tensor] = []
    min_spacing = 0.25 * (hi - lo).norm().item() / max(1, n) ** (1 / 3)
    draws = 0
    while len(targets) < n and draws < max_draws:
        q = robot.uniform(batch, gen)
        draws += batch
        tip = robot.tip_position(q)
        inside = ((tip >= lo) & (tip <= hi)).all(dim=1)
        q, tip = q[inside], tip[inside]
        free = ~world.collides(q)
        for config, point in zip(q[free], tip[free]):
            if len(targets) == n:
                break
            if targets and torch.stack(targets).sub(point).norm(dim=1).min() < min_spacing:
                continue
            if world.verify(config.unsqueeze(0))[0]:
                targets.append(point)
                witnesses.append(config)
    if len(targets) < n:
        raise InvalidInputError(f"scene {scene.name}: found only {len(targets)} of {n} targets in {draws} draws")
    return torch.stack(targets), torch.stack(witnesses)


def write_targets(path: Path, targets: torch.Tensor, witnesses: torch.Tensor, seed: int) -> None:
    """Rewrite the scene file's `targets` list, keeping everything else as written."""
    text = path.read_text()
    head = text.split("\ntargets:")[0].rstrip() + "\n"
    lines = [f"targets:  # found by `mace-ros scene-targets` (seed {seed}); witness = a verified solution"]
    for t, w in zip(targets.tolist(), witnesses.tolist()):
        lines.append(f"  - position: [{', '.join(f'{v:.5f}' for v in t)}]")
        lines.append(f"    witness: [{', '.join(f'{v:.5f}' for v in w)}]")
    path.write_text(head + "\n".join(lines) + "\n")


def region_contains(scene: Scene, points: np.ndarray) -> np.ndarray:
    return np.all((points >= np.array(scene.region_min) - 1e-4) & (points <= np.array(scene.region_max) + 1e-4), axis=1)
