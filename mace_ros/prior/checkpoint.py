"""Prior checkpoints that carry their metadata and refuse to load into a mismatched robot."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from mace_ros.errors import CheckpointMismatchError
from mace_ros.paths import DEFAULT_PRIOR
from mace_ros.prior.model import AutoregressiveGMM, PriorConfig
from mace_ros.world.robot import RobotSpec

FORMAT = "mace_ros.prior/1"


def save_prior(
    path: str | os.PathLike, model: AutoregressiveGMM, robot: RobotSpec, training: dict, metrics: dict | None = None, extra: dict | None = None
) -> None:
    payload = {
        "format": FORMAT,
        "robot": robot.identity(),
        "architecture": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "training": training,
        "metrics": metrics or {},
        **(extra or {}),
    }
    tmp = Path(str(path) + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike) -> dict:
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointMismatchError(f"{path} is not a mace_ros prior checkpoint ({FORMAT})")
    return payload


def check_robot(recorded: dict, robot: RobotSpec, path: str | os.PathLike) -> None:
    """Raise a clear error naming every field in which the checkpoint's robot differs from `robot`."""
    expected = robot.identity()
    problems = []
    for key in ("robot", "base_link", "tip_link", "joint_names"):
        if recorded.get(key) != expected[key]:
            problems.append(f"{key}: checkpoint {recorded.get(key)!r}, robot {expected[key]!r}")
    for key in ("lower", "upper"):
        a, b = recorded.get(key) or [], expected[key]
        if len(a) != len(b) or any(abs(x - y) > 1e-6 for x, y in zip(a, b)):
            problems.append(f"{key} limits: checkpoint {a}, robot {b}")
    if problems:
        raise CheckpointMismatchError(f"prior {path} was trained for another robot: " + "; ".join(problems))


def load_prior(
    path: str | os.PathLike = DEFAULT_PRIOR, robot: RobotSpec | None = None, device: str | torch.device = "cpu"
) -> AutoregressiveGMM:
    """Load a prior in one call; with `robot`, refuse one trained for a different arm, tip or limits."""
    payload = read_checkpoint(path)
    if robot is not None:
        check_robot(payload["robot"], robot, path)
    state = payload["state_dict"]
    model = AutoregressiveGMM(
        state["lower"], state["upper"], state["position_mean"], state["position_std"], PriorConfig(**payload["architecture"])
    )
    model.load_state_dict(state)
    model.metadata = {k: v for k, v in payload.items() if k != "state_dict"}
    return model.to(device).eval().requires_grad_(False)  # served, not trained (training and tuning work on copies)
