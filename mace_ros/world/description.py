"""A robot from its description as a ROS system publishes it: the URDF and SRDF as text (MoveIt's
`robot_description` and `robot_description_semantic`), turned into a robot config the engine loads.

The chain is the SRDF group's (or the given base and tip links), its joints and limits the URDF's,
the checked self-collision pairs every pair with geometry less the SRDF's `disable_collisions`.
Mesh URIs (`package://`, `file://`) are resolved once, here: through the given search path, the
ament index, then example-robot-data. The files are written where a cache keeps them by content,
so the solver process (and a restart) loads the same description from paths.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from mace_ros.errors import InvalidInputError
from mace_ros.world.robot import EXAMPLE_ROBOT_DATA, example_robot_data_share

log = logging.getLogger(__name__)

MOVABLE = ("revolute", "continuous")
REACH_MARGIN = 0.01  # m added to the reach bound: a target just outside it is still sampled


@dataclass(frozen=True)
class Chain:
    base_link: str
    tip_link: str
    group_name: str


def package_dir(package: str, search_path: Sequence[str]) -> Path | None:
    """The folder of a ROS package: `<entry>/<package>` on the search path, the ament index's share
    folder, or example-robot-data's."""
    for entry in search_path:
        if entry and (Path(entry) / package).is_dir():
            return Path(entry) / package
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            return Path(get_package_share_directory(package))
        except (PackageNotFoundError, ValueError, OSError):  # unknown package, or no AMENT_PREFIX_PATH at all
            pass
    except ImportError:  # no ROS wheels: the search path and example-robot-data only
        pass
    if package == EXAMPLE_ROBOT_DATA:
        return example_robot_data_share() / EXAMPLE_ROBOT_DATA
    return None


def resolve_uri(uri: str, search_path: Sequence[str], base_dir: Path | None = None) -> Path:
    """A mesh URI as a file: `file://`, `package://` (for a URDF read from a file, also a folder of that
    name above it: the ROS source layout), or a path relative to that file."""
    if uri.startswith("file://"):
        path = Path(uri[len("file://"):])
    elif uri.startswith("package://"):
        package, _, rest = uri[len("package://"):].partition("/")
        above = [folder.parent for folder in ((base_dir, *base_dir.parents) if base_dir else ()) if folder.name == package]
        folder = package_dir(package, [*search_path, *map(str, above)])
        if folder is None:
            raise InvalidInputError(f"robot_description: cannot resolve {uri}: package {package!r} is on neither "
                                    f"description_search_path nor the ament index")
        path = folder / rest
    else:
        path = (base_dir / uri) if base_dir is not None else Path(uri)
    if not path.is_absolute() or not path.is_file():
        raise InvalidInputError(f"robot_description: mesh {uri} not found (looked at {path})")
    return path


def _parse(text: str, what: str) -> ET.Element:
    try:
        return ET.fromstring(text)
    except ET.ParseError as error:
        raise InvalidInputError(f"{what} is not valid XML: {error}") from None


def srdf_chain(srdf: ET.Element | None, urdf: ET.Element, group_name: str) -> Chain | None:
    """The chain of the SRDF group `group_name` (or of its first group that is a chain): a `<chain>`,
    or a list of joints from the first joint's parent link to the last one's child."""
    if srdf is None:
        return None
    joints = {j.get("name"): j for j in urdf.findall("joint")}
    for group in srdf.iter("group"):
        if group_name and group.get("name") != group_name:
            continue
        chain, listed = group.find("chain"), [joints.get(j.get("name")) for j in group.findall("joint")]
        if chain is not None:
            return Chain(chain.get("base_link"), chain.get("tip_link"), group.get("name"))
        if listed and all(j is not None for j in listed):
            return Chain(listed[0].find("parent").get("link"), listed[-1].find("child").get("link"), group.get("name"))
    return None


def _origin(joint: ET.Element) -> np.ndarray:
    origin = joint.find("origin")
    xyz = [float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
    rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    transform[:3, 3] = xyz
    return transform


def chain_joints(urdf: ET.Element, base_link: str, tip_link: str) -> list[ET.Element]:
    """The joints from `base_link` to `tip_link`, base first."""
    by_child = {joint.find("child").get("link"): joint for joint in urdf.findall("joint")}
    links = {link.get("name") for link in urdf.findall("link")}
    for link in (base_link, tip_link):
        if link not in links:
            raise InvalidInputError(f"robot_description has no link {link!r}")
    joints, link = [], tip_link
    while link != base_link:
        joint = by_child.get(link)
        if joint is None:
            raise InvalidInputError(f"robot_description: {tip_link!r} does not descend from {base_link!r}")
        joints.append(joint)
        link = joint.find("parent").get("link")
    return joints[::-1]


def joint_limits(joint: ET.Element) -> tuple[float, float]:
    """The URDF's `<limit>` (a continuous joint: one turn each way); a differing safety controller is noted."""
    name, limit = joint.get("name"), joint.find("limit")
    if joint.get("type") == "continuous":
        return -math.pi, math.pi
    if limit is None or limit.get("lower") is None or limit.get("upper") is None:
        raise InvalidInputError(f"robot_description: revolute joint {name!r} has no <limit lower upper>")
    lower, upper = float(limit.get("lower")), float(limit.get("upper"))
    safety = joint.find("safety_controller")
    if safety is not None:
        soft = (float(safety.get("soft_lower_limit", lower)), float(safety.get("soft_upper_limit", upper)))
        if soft != (lower, upper):
            log.warning("joint %s: <limit> [%g, %g] and safety controller [%g, %g] differ; the IK uses <limit>",
                        name, lower, upper, *soft)
    return lower, upper


def reach_bound(joints: list[ET.Element]) -> tuple[tuple[float, float, float], float]:
    """(centre, radius): the first moving joint's origin at the zero pose, and the sum of the offsets
    after it, a bound no configuration's tip exceeds."""
    transform, centre, radius, moving = np.eye(4), None, 0.0, False
    for joint in joints:
        offset = _origin(joint)
        if moving:
            radius += float(np.linalg.norm(offset[:3, 3]))
        transform = transform @ offset
        if joint.get("type") in MOVABLE and centre is None:
            centre, moving = transform[:3, 3].copy(), True
    if centre is None:
        raise InvalidInputError("robot_description: the chain has no revolute joint")
    return tuple(float(v) for v in centre), radius + REACH_MARGIN


def robot_config_from_description(urdf_text: str, srdf_text: str = "", base_link: str = "", tip_link: str = "",
                                  group_name: str = "", search_path: Sequence[str] = (), base_dir: Path | None = None,
                                  cache_dir: str | os.PathLike | None = None) -> Path:
    """Write the description (mesh URIs made absolute paths) and a robot config for it; return the
    config's path. `base_dir`: the folder of the URDF's file, when it was read from one.
    InvalidInputError says what in the description cannot be served."""
    urdf = _parse(urdf_text, "robot_description")
    srdf = _parse(srdf_text, "robot_description_semantic") if srdf_text.strip() else None
    group = srdf_chain(srdf, urdf, group_name)
    if not (base_link and tip_link) and group is None:
        raise InvalidInputError("robot_description: give base_link and tip_link, or an SRDF group with a <chain>"
                                + (f" named {group_name!r}" if group_name else ""))
    chain = Chain(base_link or group.base_link, tip_link or group.tip_link, group_name or (group.group_name if group else "arm"))
    for mesh in urdf.iter("mesh"):
        mesh.set("filename", str(resolve_uri(mesh.get("filename", ""), search_path, base_dir)))
    joints = chain_joints(urdf, chain.base_link, chain.tip_link)
    for joint in joints:
        if joint.get("type") not in (*MOVABLE, "fixed"):
            raise InvalidInputError(f"robot_description: joint {joint.get('name')!r} is {joint.get('type')}; only revolute arms are served")
    moving = [j for j in joints if j.get("type") in MOVABLE]
    limits = [joint_limits(j) for j in moving]
    on_chain = {j.get("name") for j in joints}
    held = {}
    for joint in urdf.findall("joint"):  # joints off the chain (fingers): held at 0 within their limits
        if joint.get("name") not in on_chain and joint.get("type") in (*MOVABLE, "prismatic"):
            limit = joint.find("limit")
            lo = float(limit.get("lower", 0.0)) if limit is not None else 0.0
            hi = float(limit.get("upper", 0.0)) if limit is not None else 0.0
            held[joint.get("name")] = min(max(0.0, lo), hi)
    centre, radius = reach_bound(joints)
    names = {j.get("name") for j in moving}
    ready = next((state.get("name") for state in (srdf.iter("group_state") if srdf is not None else ())  # a named pose of the chain
                  if names <= {j.get("name") for j in state.iter("joint")}), "")

    urdf_out = ET.tostring(urdf, encoding="unicode")
    digest = hashlib.sha256("\0".join((urdf_out, srdf_text, chain.base_link, chain.tip_link, chain.group_name)).encode()).hexdigest()[:16]
    folder = Path(cache_dir or Path(tempfile.gettempdir()) / f"mace_ros-{os.getuid()}" / "descriptions") / digest
    folder.mkdir(parents=True, exist_ok=True)
    config = {"robot": {
        "name": urdf.get("name") or "robot",
        "urdf": str(folder / "robot.urdf"),
        "srdf": str(folder / "robot.srdf") if srdf is not None else "",
        "base_link": chain.base_link,
        "tip_link": chain.tip_link,
        "group_name": chain.group_name,
        "ready_state": ready,
        "joint_names": [j.get("name") for j in moving],
        "lower": [lo for lo, _ in limits],
        "upper": [hi for _, hi in limits],
        "fixed_joints": held,
        "reach_center": list(centre),
        "reach_radius": radius,
    }}
    files = {"robot.urdf": urdf_out, "robot.yaml": yaml.safe_dump(config, sort_keys=False)}
    if srdf is not None:
        files["robot.srdf"] = srdf_text
    for name, text in files.items():
        path = folder / name
        if not path.is_file() or path.read_text() != text:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(text)
            os.replace(tmp, path)
    return folder / "robot.yaml"
