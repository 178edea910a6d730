"""Robot model: URDF, official joint limits, collision pairs and batched kinematics on torch."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch
import yaml
import yourdfpy
from pytorch_kinematics.urdf_parser_py.xml_reflection import core as _urdf_xml

from mace_ros.errors import InvalidInputError
from mace_ros.paths import config_path

DEFAULT_ROBOT_CONFIG = config_path("panda.yaml")

# pytorch-kinematics' URDF parser prints every tag it does not model (material, contact): harmless
# for kinematics, and noise in every log. Keep it quiet.
_urdf_xml.on_error = lambda message: None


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
    reach_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reach_radius: float = float("inf")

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
            reach_center=tuple(float(v) for v in raw.get("reach_center", (0.0, 0.0, 0.0))),
            reach_radius=float(raw.get("reach_radius", float("inf"))),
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
        # yourdfpy holds the description (links, collision geometry); pytorch-kinematics the chain.
        self.urdf = yourdfpy.URDF.load(str(spec.urdf_path), load_meshes=False, build_scene_graph=False)
        urdf_bytes = spec.urdf_path.read_bytes()
        self.link_names: tuple[str, ...] = tuple(link.name for link in self.urdf.robot.links)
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
        self._frames = self._serial_frames()

    def _serial_frames(self) -> list[tuple[torch.Tensor, torch.Tensor | None, int]]:
        """(static offset, unit joint axis or None if fixed, joint index) for each frame base→tip.

        The chain is parsed by pytorch-kinematics; FK and Jacobians below are written out as a few
        batched matmuls because they sit on the IK hot path (refinement calls them every step).
        """
        frames, joint = [], 0
        for frame in self.chain._serial_frames:
            offset = torch.eye(4, dtype=self.dtype, device=self.device)
            if frame.joint.offset is not None:
                offset = offset @ frame.joint.offset.get_matrix()[0].to(self.dtype)
            if frame.link.offset is not None:
                offset = offset @ frame.link.offset.get_matrix()[0].to(self.dtype)
            if frame.joint.joint_type == "revolute":
                frames.append((offset, frame.joint.axis.to(self.device, self.dtype), joint))
                joint += 1
            elif frame.joint.joint_type == "fixed":
                frames.append((offset, None, -1))
            else:
                raise InvalidInputError(f"joint {frame.joint.name} is {frame.joint.joint_type}: only revolute arms are supported")
        return frames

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

    def as_point(self, target: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Validate one tip target and return it as a (3,) tensor on this model's device."""
        target = torch.as_tensor(target, dtype=self.dtype, device=self.device).reshape(-1)
        if target.shape != (3,) or not torch.isfinite(target).all():
            raise InvalidInputError(f"target must be 3 finite coordinates, got {target.tolist()}")
        return target

    def within_limits(self, q: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        q = self.as_batch(q)
        return ((q >= self.lower - tol) & (q <= self.upper + tol)).all(dim=1)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    def uniform(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        u = torch.rand(n, self.dof, generator=generator, dtype=self.dtype, device=generator.device if generator else self.device)
        return (self.lower.to(u.device) + u * (self.upper - self.lower).to(u.device)).to(self.device)

    def _forward(self, q: torch.Tensor) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """Tip transforms (B, 4, 4) and each joint's world (origin, axis)."""
        b = q.shape[0]
        transform = torch.eye(4, dtype=q.dtype, device=q.device).expand(b, 4, 4)
        joints = []
        for offset, axis, j in self._frames:
            transform = transform @ offset.to(q.dtype)
            if axis is None:
                continue
            axis = axis.to(q.dtype)
            joints.append((transform[:, :3, 3], transform[:, :3, :3] @ axis))
            transform = transform @ _rotation(axis, q[:, j])
        return transform, joints

    def tip_position(self, q: torch.Tensor) -> torch.Tensor:
        """(B, dof) → (B, 3) tip position in the base frame."""
        return self._forward(self.as_batch(q))[0][:, :3, 3]

    def position_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, dof) → (tip positions (B, 3), positional Jacobians (B, 3, dof)): column j = z_j x (p_tip - p_j)."""
        transform, joints = self._forward(self.as_batch(q))
        tip = transform[:, :3, 3]
        columns = [torch.linalg.cross(axis, tip - origin, dim=1) for origin, axis in joints]
        return tip, torch.stack(columns, dim=2)


def _rotation(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Batched homogeneous rotations about a unit axis (Rodrigues)."""
    x, y, z = axis
    c, s = torch.cos(angle), torch.sin(angle)
    t = 1 - c
    rot = torch.zeros(angle.shape[0], 4, 4, dtype=angle.dtype, device=angle.device)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 0, 2] = t * x * x + c, t * x * y - s * z, t * x * z + s * y
    rot[:, 1, 0], rot[:, 1, 1], rot[:, 1, 2] = t * x * y + s * z, t * y * y + c, t * y * z - s * x
    rot[:, 2, 0], rot[:, 2, 1], rot[:, 2, 2] = t * x * z - s * y, t * y * z + s * x, t * z * z + c
    rot[:, 3, 3] = 1
    return rot
