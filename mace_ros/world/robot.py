"""Robot model: URDF, official joint limits, collision pairs and batched kinematics on torch."""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch
import yaml
import yourdfpy
from pytorch_kinematics.urdf_parser_py.xml_reflection import core as _urdf_xml

from mace_ros.errors import InvalidInputError
from mace_ros.world import fk_kernel
from mace_ros.paths import config_path

DEFAULT_ROBOT_CONFIG = config_path("panda.yaml")

# pytorch-kinematics' URDF parser prints every tag it does not model (material, contact): harmless
# for kinematics, and noise in every log. Keep it quiet.
_urdf_xml.on_error = lambda message: None
logging.getLogger("yourdfpy").setLevel(logging.ERROR)

EXAMPLE_ROBOT_DATA = "example-robot-data"


def example_robot_data_share() -> Path:
    """`<site-packages>/cmeel.prefix/share`: where PyPI's example-robot-data keeps its `package://` root."""
    try:
        dist = importlib.metadata.distribution(EXAMPLE_ROBOT_DATA)
    except importlib.metadata.PackageNotFoundError:
        raise InvalidInputError("robot config names example-robot-data, which is not installed (pip install example-robot-data)") from None
    return Path(dist.locate_file("cmeel.prefix/share"))


def resolve_description_file(spec: str) -> Path:
    """A config's `urdf`/`srdf` entry as a path: `example-robot-data:<path>` names a file of that package."""
    if spec.startswith(EXAMPLE_ROBOT_DATA + ":"):
        return example_robot_data_share() / EXAMPLE_ROBOT_DATA / spec.split(":", 1)[1]
    return Path(os.path.expanduser(spec)).resolve()


def resolve_mesh_uri(uri: str, urdf_dir: Path) -> Path:
    """`package://PKG/rest` resolves against the folder named PKG above the URDF (the ROS layout)."""
    if uri.startswith("file://"):
        return Path(uri[len("file://") :])
    if not uri.startswith("package://"):
        return (urdf_dir / uri).resolve()
    package, _, rest = uri[len("package://") :].partition("/")
    for folder in (urdf_dir, *urdf_dir.parents):
        if folder.name == package:
            return folder / rest
    raise InvalidInputError(f"cannot resolve {uri}: no folder named {package!r} above {urdf_dir}")


def urdf_with_absolute_meshes(urdf_path: Path) -> Path:
    """A copy of the URDF whose mesh URIs are absolute paths, for loaders without a ROS package index (PyBullet)."""
    tree = ET.parse(urdf_path)
    for mesh in tree.getroot().iter("mesh"):
        mesh.set("filename", str(resolve_mesh_uri(mesh.get("filename"), urdf_path.parent)))
    folder = Path(tempfile.gettempdir()) / f"mace_ros-{os.getuid()}"
    folder.mkdir(exist_ok=True)
    digest = hashlib.sha1(str(urdf_path).encode() + urdf_path.read_bytes()).hexdigest()[:12]
    out = folder / f"{urdf_path.stem}-{digest}.urdf"
    if not out.exists():
        tmp = out.with_suffix(f".{os.getpid()}.tmp")
        tree.write(tmp)
        os.replace(tmp, out)
    return out


def checked_pairs(urdf_path: Path, srdf_path: Path | None) -> tuple[tuple[str, str], ...]:
    """Every pair of links with collision geometry, less the SRDF's `disable_collisions` (MoveIt's rule)
    and less pairs held rigidly together by fixed joints, which no configuration can part (MoveIt's
    setup assistant disables those as "Adjacent"; an SRDF that forgot one would make every answer collide)."""
    root = ET.parse(urdf_path).getroot()
    links = [link.get("name") for link in root.findall("link") if link.find("collision") is not None]
    parent = {j.find("child").get("link"): (j.find("parent").get("link"), j.get("type")) for j in root.findall("joint")}

    def body(link: str) -> str:
        """The link that carries `link` rigidly: up through fixed joints."""
        while link in parent and parent[link][1] == "fixed":
            link = parent[link][0]
        return link

    disabled: set[frozenset[str]] = {frozenset((a, b)) for i, a in enumerate(links) for b in links[i + 1:] if body(a) == body(b)}
    if srdf_path is not None:
        for entry in ET.parse(srdf_path).getroot().iter("disable_collisions"):
            disabled.add(frozenset((entry.get("link1"), entry.get("link2"))))
    return tuple((a, b) for i, a in enumerate(links) for b in links[i + 1 :] if frozenset((a, b)) not in disabled)


def group_state(srdf_path: Path | None, state: str, joint_names: tuple[str, ...], lower: tuple[float, ...],
                upper: tuple[float, ...]) -> tuple[float, ...]:
    """The joints of the SRDF's group state `state` (MoveIt's named poses), clamped to the limits;
    without an SRDF or that state, the middle of the limits."""
    middle = tuple(0.5 * (lo + hi) for lo, hi in zip(lower, upper))
    if srdf_path is None:
        return middle
    for entry in ET.parse(srdf_path).getroot().iter("group_state"):
        if entry.get("name") == state:
            values = {j.get("name"): float(j.get("value")) for j in entry.iter("joint")}
            if not set(joint_names) <= set(values):
                raise InvalidInputError(f"SRDF group state {state!r} does not give every joint of {joint_names}")
            return tuple(min(max(values[name], lo), hi) for name, lo, hi in zip(joint_names, lower, upper))
    return middle


@dataclass(frozen=True)
class RobotSpec:
    """Everything the engine needs to know about an arm, read from `config/<robot>.yaml`."""

    name: str
    urdf_path: Path
    srdf_path: Path | None
    base_link: str
    tip_link: str
    joint_names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    fixed_joints: dict[str, float] = field(default_factory=dict)
    self_collision_pairs: tuple[tuple[str, str], ...] = ()
    reach_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reach_radius: float = float("inf")
    group_name: str = "arm"  # the planning group requests name (MoveIt's), base to tip
    ready: tuple[float, ...] = ()  # a collision-free configuration clear of the limits (the SRDF's `ready_state`)

    @staticmethod
    def from_yaml(path: str | os.PathLike = DEFAULT_ROBOT_CONFIG, **overrides: object) -> "RobotSpec":
        with open(path) as f:
            raw = dict(yaml.safe_load(f)["robot"])
        raw.update({k: v for k, v in overrides.items() if v is not None})
        urdf_path = resolve_description_file(str(raw["urdf"]))
        srdf_path = resolve_description_file(str(raw["srdf"])) if raw.get("srdf") else None
        for what, path in (("URDF", urdf_path), ("SRDF", srdf_path)):
            if path is not None and not path.is_file():
                raise InvalidInputError(f"robot config: {what} not found: {path}")
        spec = RobotSpec(
            name=str(raw["name"]),
            urdf_path=urdf_path,
            srdf_path=srdf_path,
            base_link=str(raw["base_link"]),
            tip_link=str(raw["tip_link"]),
            joint_names=tuple(raw["joint_names"]),
            lower=tuple(float(v) for v in raw["lower"]),
            upper=tuple(float(v) for v in raw["upper"]),
            fixed_joints={str(k): float(v) for k, v in (raw.get("fixed_joints") or {}).items()},
            self_collision_pairs=checked_pairs(urdf_path, srdf_path),
            reach_center=tuple(float(v) for v in raw.get("reach_center", (0.0, 0.0, 0.0))),
            reach_radius=float(raw.get("reach_radius", float("inf"))),
            group_name=str(raw.get("group_name", "arm")),
        )
        spec = replace(spec, ready=group_state(srdf_path, str(raw.get("ready_state", "ready")), spec.joint_names, spec.lower, spec.upper))
        spec.validate()
        return spec

    def validate(self) -> None:
        n = len(self.joint_names)
        if len(self.lower) != n or len(self.upper) != n:
            raise InvalidInputError(f"robot config: {n} joints but {len(self.lower)}/{len(self.upper)} limits")
        if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
            raise InvalidInputError("robot config: every lower limit must be below its upper limit")

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def multi_turn_joints(self) -> tuple[int, ...]:
        """Joints whose limits span at least a full turn (a UR's ±2π): q and q ± 2π place every link alike."""
        return tuple(i for i, (lo, hi) in enumerate(zip(self.lower, self.upper)) if hi - lo >= 2 * np.pi)

    def one_turn(self, q: torch.Tensor) -> torch.Tensor:
        """`q` (B, dof) with each multi-turn joint folded into the full turn about its limits' middle:
        the same pose of every link, within the limits, so a prior trained on folded data learns one
        mode per solution where uniform data over ±2π had two or three."""
        folded = q.clone()
        for i in self.multi_turn_joints():
            start = (self.lower[i] + self.upper[i]) / 2 - np.pi
            folded[:, i] = torch.remainder(q[:, i] - start, 2 * np.pi) + start
        return folded

    def identity(self) -> dict[str, object]:
        """What a checkpoint records to refuse loading into a different robot."""
        return {
            "robot": self.name,
            "base_link": self.base_link,
            "tip_link": self.tip_link,
            "joint_names": list(self.joint_names),
            "lower": list(self.lower),
            "upper": list(self.upper),
            "description_sha256": hashlib.sha256(self.urdf_path.read_bytes()).hexdigest(),  # recorded, not compared
        }


@dataclass(frozen=True)
class ChainKinematics:
    """One forward pass over a batch, in the base frame."""

    tip: torch.Tensor  # (B, 3)
    jacobian: torch.Tensor  # (B, 3, dof): the tip position's
    links: dict[str, torch.Tensor]  # link name → (B, 4, 4) pose
    joint_origins: torch.Tensor  # (B, dof, 3)
    joint_axes: torch.Tensor  # (B, dof, 3)


class RobotModel:
    """Batched forward kinematics and Jacobians of the base→tip chain, on any torch device."""

    def __init__(self, spec: RobotSpec, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        self.spec = spec
        self.device = torch.device(device)
        self.dtype = dtype
        # yourdfpy holds the description (links, collision geometry); pytorch-kinematics the chain.
        self.urdf = yourdfpy.URDF.load(
            str(spec.urdf_path), load_meshes=False, build_scene_graph=False,
            filename_handler=lambda uri: str(resolve_mesh_uri(uri, spec.urdf_path.parent)),
        )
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
        self._anchors = self._link_anchors(urdf_bytes)

    def _serial_frames(self) -> list[tuple[torch.Tensor, torch.Tensor | None, int]]:
        """(static offset, unit joint axis or None if fixed, joint index) for each frame base→tip.

        The chain is parsed by pytorch-kinematics; FK and Jacobians below are written out as a few
        batched matmuls because they sit on the IK hot path (refinement calls them every step).
        """
        frames, joint = [], 0
        self._generators: list[tuple[torch.Tensor, torch.Tensor]] = []  # per revolute joint
        self.chain_links: list[str] = []  # the link each frame ends in, base→tip
        for frame in self.chain._serial_frames:
            self.chain_links.append(frame.link.name)
            offset = torch.eye(4, dtype=self.dtype, device=self.device)
            if frame.joint.offset is not None:
                offset = offset @ frame.joint.offset.get_matrix()[0].to(self.dtype)
            if frame.link.offset is not None:
                offset = offset @ frame.link.offset.get_matrix()[0].to(self.dtype)
            if frame.joint.joint_type == "revolute":
                axis = frame.joint.axis.to(self.device, self.dtype)
                frames.append((offset, axis, joint))
                self._generators.append(rotation_generators(axis))
                joint += 1
            elif frame.joint.joint_type == "fixed":
                frames.append((offset, None, -1))
            else:
                raise InvalidInputError(f"joint {frame.joint.name} is {frame.joint.joint_type}: only revolute arms are supported")
        return frames

    def _link_anchors(self, urdf_bytes: bytes) -> dict[str, tuple[str, np.ndarray]]:
        """Link → (chain link, fixed offset): links off the chain (the fingers) ride rigidly on their
        nearest chain ancestor while the joints between are held at `fixed_joints`."""
        full = pk.build_chain_from_urdf(urdf_bytes).to(dtype=torch.float64)
        names = full.get_joint_parameter_names()
        rest = full.forward_kinematics(torch.tensor([[self.spec.fixed_joints.get(n, 0.0) for n in names]], dtype=torch.float64))
        parent_of = {joint.child: joint.parent for joint in self.urdf.robot.joints}
        anchors = {}
        for link in self.link_names:
            ancestor = link
            while ancestor not in self.chain_links and ancestor in parent_of:
                ancestor = parent_of[ancestor]
            if ancestor in self.chain_links:
                offset = torch.linalg.inv(rest[ancestor].get_matrix()[0]) @ rest[link].get_matrix()[0]
                anchors[link] = (ancestor, offset.numpy())
        return anchors

    @property
    def frames(self) -> list[tuple[torch.Tensor, torch.Tensor | None, int]]:
        """(static offset, unit joint axis or None if fixed, joint index or -1) per frame base→tip, as FK walks them."""
        return self._frames

    def has_anchor(self, link: str) -> bool:
        return link in self._anchors

    def anchor(self, link: str) -> tuple[str, np.ndarray]:
        """(chain link, (4, 4) offset) of any link that moves with the arm; InvalidInputError for others."""
        if link not in self._anchors:
            raise InvalidInputError(f"unknown robot link {link!r}; the arm's links are {', '.join(self._anchors)}")
        return self._anchors[link]

    def frame_pose(self, link: str, q: torch.Tensor | np.ndarray) -> np.ndarray:
        """(dof,) → (4, 4) float64 pose of any link in the base frame (`anchor` says which links)."""
        chain_link, offset = self.anchor(link)
        return self.link_poses(self.as_batch(q).double())[chain_link][0].cpu().numpy() @ offset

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

    def beyond_reach(self, target: torch.Tensor) -> str:
        """Why a (3,) target has no answer at any configuration ("" when it is within the arm's reach sphere)."""
        spec = self.spec
        distance = math.dist(target.tolist(), spec.reach_center)
        if distance <= spec.reach_radius:
            return ""
        return f"target is {distance:.3f} m from the shoulder; the arm reaches {spec.reach_radius:.3f} m"

    def within_limits(self, q: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        q = self.as_batch(q)
        return ((q >= self.lower - tol) & (q <= self.upper + tol)).all(dim=1)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    def uniform(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        u = torch.rand(n, self.dof, generator=generator, dtype=self.dtype, device=generator.device if generator else self.device)
        return (self.lower.to(u.device) + u * (self.upper - self.lower).to(u.device)).to(self.device)

    def _forward(
        self, q: torch.Tensor, links: dict[str, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """Tip transforms (B, 4, 4) and each joint's world (origin, axis); fills `links` with every link's pose."""
        b = q.shape[0]
        transform = torch.eye(4, dtype=q.dtype, device=q.device).expand(b, 4, 4)
        joints = []
        for (offset, axis, j), link in zip(self._frames, self.chain_links):
            transform = transform @ offset.to(q.dtype)
            if axis is not None:
                axis = axis.to(q.dtype)
                joints.append((transform[:, :3, 3], transform[:, :3, :3] @ axis))
                transform = transform @ axis_rotations(self._generators[j], q[:, j])
            if links is not None:
                links[link] = transform
        return transform, joints

    def joint_offsets(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each joint's fixed transform from the frame after the joint before it (the base, for the
        first) to its own frame (dof, 4, 4), and its unit axis there (dof, 3): the chain as a prior's
        frame features walk it, one drawn joint at a time."""
        offsets, axes, fixed = [], [], torch.eye(4, dtype=torch.float64)
        for offset, axis, _ in self._frames:
            fixed = fixed @ offset.detach().cpu().double()
            if axis is not None:
                offsets.append(fixed)
                axes.append(axis.detach().cpu().double() / axis.norm())
                fixed = torch.eye(4, dtype=torch.float64)
        return torch.stack(offsets).float(), torch.stack(axes).float()

    def _compiled_frames(self, q: torch.Tensor) -> torch.Tensor | None:
        """(B, F, 4, 4) every frame's pose by the compiled loop, in q's dtype; None where the torch
        path must run (another device, or a gradient to carry)."""
        if q.device.type != "cpu" or (q.requires_grad and torch.is_grad_enabled()):
            return None
        return torch.from_numpy(fk_kernel.frame_poses(fk_kernel.chain_of(self), fk_kernel.as_f64(q))).to(q.dtype)

    def link_poses(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, dof) → link name → (B, 4, 4) for every link of the base→tip chain."""
        frames = self._compiled_frames(q)
        if frames is not None:
            return {link: frames[:, f] for f, link in enumerate(self.chain_links)}
        links: dict[str, torch.Tensor] = {}
        self._forward(q, links)
        return links

    def kinematics(self, q: torch.Tensor) -> ChainKinematics:
        """One forward pass for refinement: tip, positional Jacobian, link poses, joint axes."""
        links: dict[str, torch.Tensor] = {}
        transform, joints = self._forward(self.as_batch(q), links)
        tip = transform[:, :3, 3]
        origins = torch.stack([o for o, _ in joints], dim=1)
        axes = torch.stack([a for _, a in joints], dim=1)
        jacobian = torch.linalg.cross(axes, (tip.unsqueeze(1) - origins), dim=2).transpose(1, 2)
        return ChainKinematics(tip, jacobian, links, origins, axes)

    @property
    def joints_moving(self) -> dict[str, int]:
        """Link name → how many of the first joints move it (joint j moves link L if j < count)."""
        counts, joint = {}, 0
        for (_, axis, _), link in zip(self._frames, self.chain_links):
            joint += axis is not None
            counts[link] = joint
        return counts

    def tip_position(self, q: torch.Tensor) -> torch.Tensor:
        """(B, dof) → (B, 3) tip position in the base frame."""
        return self.tip_pose(q)[:, :3, 3]

    def tip_pose(self, q: torch.Tensor) -> torch.Tensor:
        """(B, dof) → (B, 4, 4) tip transforms in the base frame (rotation and position)."""
        q = self.as_batch(q)
        frames = self._compiled_frames(q)
        return frames[:, -1] if frames is not None else self._forward(q)[0]

    def position_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, dof) → (tip positions (B, 3), positional Jacobians (B, 3, dof)): column j = z_j x (p_tip - p_j)."""
        transform, joints = self._forward(self.as_batch(q))
        tip = transform[:, :3, 3]
        columns = [torch.linalg.cross(axis, tip - origin, dim=1) for origin, axis in joints]
        return tip, torch.stack(columns, dim=2)


def rotation_generators(axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, K^2) as 4x4 blocks for a unit axis: the constant parts of Rodrigues' formula."""
    x, y, z = axis.tolist()
    k = torch.zeros(4, 4, dtype=axis.dtype, device=axis.device)
    k[:3, :3] = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=axis.dtype)
    return k, k @ k


def axis_rotations(generators: tuple[torch.Tensor, torch.Tensor], angle: torch.Tensor) -> torch.Tensor:
    """Batched homogeneous rotations: R = I + sin(a) K + (1 - cos(a)) K^2."""
    k, k2 = (g.to(angle.dtype) for g in generators)
    eye = torch.eye(4, dtype=angle.dtype, device=angle.device)
    return torch.addcmul(torch.addcmul(eye, torch.sin(angle).view(-1, 1, 1), k), (1 - torch.cos(angle)).view(-1, 1, 1), k2)
