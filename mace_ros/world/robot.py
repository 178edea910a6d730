"""Robot model: URDF, official joint limits, collision pairs and batched kinematics on torch."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch
import yaml

from mace_ros.errors import InvalidInputError

from mace_ros.paths import config_path

DEFAULT_ROBOT_CONFIG = config_path("panda.yaml")


def resolve_urdf(spec: str) -> Path:
    """Turn a config's `urdf` entry into a file path (`pybullet_data:` names a shipped model)."""
    if spec.startswith("pybullet_data:"):
        import pybullet_data

        return Path(pybullet_data.getDataPath()) / spec.split(":", 1)[1]
    return Path(os.path.expanduser(spec)).resolve()


@dataclass(frozen=True)
class RobotSpec:
    """Everything the engine needs to know about an arm, read from `config/<robot>.yaml`."""

    name: str
    urdf_path: Path
    base_link: str
    tip_link: str
    joint_names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    fixed_joints: dict[str, float] = field(default_factory=dict)
    self_collision_pairs: tuple[tuple[str, str], ...] = ()

    @staticmethod
    def from_yaml(path: str | os.PathLike = DEFAULT_ROBOT_CONFIG, **overrides: object) -> "RobotSpec":
        with open(path) as f:
            raw = dict(yaml.safe_load(f)["robot"])
        raw.update({k: v for k, v in overrides.items() if v is not None})
        spec = RobotSpec(
            name=str(raw["name"]),
            urdf_path=resolve_urdf(str(raw["urdf"])),
            base_link=str(raw["base_link"]),
            tip_link=str(raw["tip_link"]),
            joint_names=tuple(raw["joint_names"]),
            lower=tuple(float(v) for v in raw["lower"]),
            upper=tuple(float(v) for v in raw["upper"]),
            fixed_joints={str(k): float(v) for k, v in (raw.get("fixed_joints") or {}).items()},
            self_collision_pairs=tuple(tuple(p) for p in raw.get("self_collision_pairs") or ()),
        )
        spec.validate()
        return spec

    def validate(self) -> None:
        n = len(self.joint_names)
        if len(self.lower) != n or len(self.upper) != n:
            raise InvalidInputError(f"robot config: {n} joints but {len(self.lower)}/{len(self.upper)} limits")
        if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
            raise InvalidInputError("robot config: every lower limit must be below its upper limit")
        if not self.urdf_path.is_file():
            raise InvalidInputError(f"robot config: URDF not found: {self.urdf_path}")

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def identity(self) -> dict[str, object]:
        """What a checkpoint records to refuse loading into a different robot."""
        return {
            "robot": self.name,
            "base_link": self.base_link,
            "tip_link": self.tip_link,
            "joint_names": list(self.joint_names),
            "lower": list(self.lower),
            "upper": list(self.upper),
        }


class RobotModel:
    """Batched forward kinematics and Jacobians of the base→tip chain, on any torch device."""

    def __init__(self, spec: RobotSpec, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        self.spec = spec
        self.device = torch.device(device)
        self.dtype = dtype
        urdf_bytes = spec.urdf_path.read_bytes()
        full = pk.build_chain_from_urdf(urdf_bytes)
        self.link_names: tuple[str, ...] = tuple(full.get_link_names())
        for link in (spec.base_link, spec.tip_link):
            if link not in self.link_names:
                raise InvalidInputError(f"unknown link name {link!r}; the URDF has {', '.join(self.link_names)}")
        self.chain = pk.build_serial_chain_from_urdf(urdf_bytes, spec.tip_link, spec.base_link).to(
            dtype=dtype, device=self.device
        )
        chain_joints = tuple(self.chain.get_joint_parameter_names())
        if chain_joints != spec.joint_names:
            raise InvalidInputError(
                f"chain {spec.base_link}->{spec.tip_link} has joints {chain_joints}, config says {spec.joint_names}"
            )
        self.lower = torch.tensor(spec.lower, dtype=dtype, device=self.device)
        self.upper = torch.tensor(spec.upper, dtype=dtype, device=self.device)

    @classmethod
    def from_config(cls, path: str | os.PathLike = DEFAULT_ROBOT_CONFIG, device: str = "cpu", **overrides: object):
        return cls(RobotSpec.from_yaml(path, **overrides), device=device)

    @property
    def dof(self) -> int:
        return self.spec.dof

    def as_batch(self, q: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Validate joint vectors and return them as a (B, dof) tensor on this model's device."""
        q = torch.as_tensor(q, dtype=self.dtype, device=self.device)
        if q.ndim == 1:
            q = q.unsqueeze(0)
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise InvalidInputError(f"joint configurations must have shape (B, {self.dof}), got {tuple(q.shape)}")
        if not torch.isfinite(q).all():
            raise InvalidInputError("joint configurations contain NaN or inf")
        return q

    def within_limits(self, q: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        q = self.as_batch(q)
        return ((q >= self.lower - tol) & (q <= self.upper + tol)).all(dim=1)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    def uniform(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        u = torch.rand(n, self.dof, generator=generator, dtype=self.dtype, device=generator.device if generator else self.device)
        return (self.lower.to(u.device) + u * (self.upper - self.lower).to(u.device)).to(self.device)

    def tip_position(self, q: torch.Tensor) -> torch.Tensor:
        """(B, dof) → (B, 3) tip position in the base frame."""
        return self.chain.forward_kinematics(self.as_batch(q)).get_matrix()[:, :3, 3]

    def position_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, dof) → (tip positions (B, 3), positional Jacobians (B, 3, dof))."""
        q = self.as_batch(q)
        jac = self.chain.jacobian(q)
        return self.tip_position(q), jac[:, :3, :]
