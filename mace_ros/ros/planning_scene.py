"""moveit_msgs/PlanningScene ⇄ the collision world, with MoveIt's semantics (moveit_core planning_scene.cpp).

`edits_from_planning_scene` turns a PlanningScene (a full scene or a diff) into one batch of scene edits
for `CollisionWorld.apply`, which applies all of them or none: a message MoveIt would half-apply (an
unknown link, a REMOVE of an unknown object, NaN, a zero quaternion) is refused whole here, with a
message naming the field. The batch is planned in MoveIt's order — robot state (joint positions, then
attached objects), then world objects — each edit checked against the scene the earlier ones leave.

What MoveIt does and this server does too:
- `is_diff` false replaces every world object and every held object by the message's; true applies its
  operations. World objects: ADD (replaces), APPEND, MOVE (new object pose, shapes ignored), REMOVE (an
  empty id removes every world object). Frames: '' and the base link, any robot link (at the joint
  positions of `robot_state.joint_state`) and the node's static frames (`frame_to_base`).
- Attached objects (`robot_state.attached_collision_objects`; `robot_state.is_diff` false replaces the
  held set whenever the robot state is applied): ADD with shapes attaches them, their pose in
  `object.header.frame_id` (the link itself: no joint positions needed; the base or another link:
  converted at the message's joint positions); ADD without shapes takes world object `id` into the hand
  where it is; APPEND adds shapes to a held object; REMOVE detaches back into the world at FK(q) (an
  empty id detaches every object, or every object on `link_name`); `touch_links`.
- An all-zero object pose (w = 0 too) is MoveIt's "unset" pose: a lone shape's pose becomes the object's.

What is refused, and why:
- Octomaps: the checkers hold primitives and meshes only. Planes (`CollisionObject.planes`): infinite
  half-spaces have no place in the sphere model or the bounded FCL scene; send a large thin box.
- Attached MOVE (MoveIt does not implement it either), modifying attached objects when
  `robot_state.is_diff` is false (MoveIt ignores them), an unknown `link_name` (MoveIt detaches every
  object when REMOVE names an unknown link with an empty id; a typo should not drop the hand's load).
- A world object and a held object with the same id (MoveIt allows both; the core keeps ids unique).
- Joint positions where a conversion needs them and neither the message nor `current_q` gives them
  (MoveIt would use its current state; the core keeps none).
- `allowed_collision_matrix`: the core's rules are fixed — self pairs by the SRDF, no robot link or held
  object may touch the world, a held object may touch its link and `touch_links`. Entries that agree with
  them (move_group's own matrix does) are accepted; one that disagrees (allows a robot link to touch a
  world object, re-enables an SRDF-disabled pair, ...) is refused. Pairs with an unknown name, two world
  objects, a link without geometry, or a held object and one of its touch links (which MoveIt allows
  whatever the matrix says) are ignored; an empty matrix keeps the rules. Default entries that allow
  contact are refused, ones that forbid it are accepted.
- `link_padding` other than the server's `collision_padding`, `link_scale` other than 1: one padding
  applies to every link. Colours, object types, subframes and `fixed_frame_transforms` are not stored.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import numpy as np
from geometry_msgs.msg import Point, TransformStamped
from moveit_msgs.msg import (
    AllowedCollisionEntry, AllowedCollisionMatrix, AttachedCollisionObject, CollisionObject, LinkPadding, LinkScale,
    PlanningScene, PlanningSceneComponents,
)
from sensor_msgs.msg import JointState
from shape_msgs.msg import Mesh, MeshTriangle, SolidPrimitive

from mace_ros.errors import InvalidInputError, UnknownFrameError, UnknownObjectError
from mace_ros.ros.conversions import PRIMITIVE_KINDS, edit_from_msg, pose_to_msg
from mace_ros.world.collision import (
    AddObject, AppendObject, AttachObject, AttachWorldObject, DetachObject, Edit, MoveObject,
    RemoveObject, Scene, plan_edits,
)
from mace_ros.world.robot import RobotModel
from mace_ros.world.shapes import AttachedObject, Obstacle, Pose, Primitive, TriangleMesh

FrameToBase = Callable[[str], tuple[float, float, float]]
ALL_COMPONENTS = 2 * PlanningSceneComponents.OBJECT_COLORS - 1  # every PlanningSceneComponents bit
PRIMITIVE_TYPES = {kind: code for code, kind in PRIMITIVE_KINDS.items()}
ADD, REMOVE, APPEND, MOVE = (op[0] for op in (CollisionObject.ADD, CollisionObject.REMOVE, CollisionObject.APPEND, CollisionObject.MOVE))


def _operation(msg: CollisionObject) -> int:
    op = msg.operation
    return op[0] if isinstance(op, (bytes, bytearray)) else int(op)


def _has_shapes(msg: CollisionObject) -> bool:
    return bool(msg.primitives or msg.meshes or msg.planes)


def _pose_is_unset(msg: CollisionObject) -> bool:
    p, o = msg.pose.position, msg.pose.orientation
    return not any((p.x, p.y, p.z, o.x, o.y, o.z, o.w))


def _in_header_frame(msg: CollisionObject) -> Edit:
    """The message as an edit whose poses are in its header frame (the caller moves them to the base).

    An unset pose (all zeros) is MoveIt's: identity, and a lone shape's pose becomes the object's."""
    unset = _pose_is_unset(msg)
    if unset:
        msg = copy.deepcopy(msg)
        msg.pose.orientation.w = 1.0
    edit = edit_from_msg(msg, lambda frame: (0.0, 0.0, 0.0))
    if unset and isinstance(edit, (AddObject, AppendObject)) and len(edit.obstacle.primitives) + len(edit.obstacle.meshes) == 1:
        o = edit.obstacle
        shape = (o.primitives or o.meshes)[0]
        lone = Primitive(shape.kind, shape.dimensions) if isinstance(shape, Primitive) else TriangleMesh(shape.vertices, shape.triangles)
        obstacle = Obstacle(o.id, shape.pose, (lone,) if o.primitives else (), (lone,) if o.meshes else ())
        edit = type(edit)(obstacle)
    return edit


def _moved(obstacle: Obstacle, frame: np.ndarray) -> Obstacle:
    return obstacle.moved(Pose.from_matrix(frame @ obstacle.pose.matrix()))


def _joint_positions(msg: JointState, robot: RobotModel, current_q: Sequence[float] | None) -> tuple[float, ...] | None:
    """The arm's joints from `robot_state.joint_state`, missing ones from `current_q` (MoveIt updates
    only the joints a state names); None when neither gives all of them."""
    if len(msg.name) != len(msg.position):
        raise InvalidInputError(f"robot_state.joint_state has {len(msg.name)} names but {len(msg.position)} positions")
    given = dict(zip(msg.name, (float(v) for v in msg.position)))
    bad = [n for n in robot.spec.joint_names if n in given and not np.isfinite(given[n])]
    if bad:
        raise InvalidInputError(f"robot_state.joint_state: positions of {bad} are NaN or inf")
    if current_q is not None:
        given = {**dict(zip(robot.spec.joint_names, (float(v) for v in current_q))), **given}
    if not all(n in given for n in robot.spec.joint_names):
        return None
    return tuple(given[n] for n in robot.spec.joint_names)


class _Plan:
    """The edits of one message, each checked against the scene the previous ones leave (MoveIt's order),
    so the first bad operation is refused with its own reason and the batch is known to apply."""

    def __init__(self, current: Scene, robot: RobotModel, q: tuple[float, ...] | None, frame_to_base: FrameToBase | None):
        self.robot, self.q, self.frame_to_base = robot, q, frame_to_base
        self.world: dict[str, Obstacle] = dict(current.obstacles)
        self.held: dict[str, AttachedObject] = dict(current.attached)
        self.edits: list[Edit] = []

    def emit(self, *edits: Edit) -> None:
        self.world, self.held = plan_edits(self.world, edits, self.held, self.robot)
        self.edits.extend(edits)

    def joints(self, why: str) -> tuple[float, ...]:
        if self.q is None:
            raise InvalidInputError(
                f"{why} needs the robot's joint positions: give {', '.join(self.robot.spec.joint_names)} in robot_state.joint_state"
            )
        return self.q

    def frame(self, frame_id: str, why: str) -> np.ndarray:
        """(4, 4) pose of `frame_id` in the base frame, as MoveIt resolves header frames."""
        frame_id = frame_id.removeprefix("/")
        if frame_id in ("", self.robot.spec.base_link):
            return np.eye(4)
        if frame_id in self.robot.link_names:
            return self.robot.frame_pose(frame_id, self.joints(f"{why} in frame {frame_id!r}"))
        if self.frame_to_base is None:
            raise UnknownFrameError(f"unknown frame {frame_id!r}: use {self.robot.spec.base_link!r} or a robot link")
        m = np.eye(4)
        m[:3, 3] = self.frame_to_base(frame_id)
        return m

    def drop_held(self) -> None:
        """Forget every held object (MoveIt's clearAttachedBodies): the core has no such edit, so each is
        detached (at any configuration) and removed at once."""
        anywhere = self.q or tuple((lo + hi) / 2 for lo, hi in zip(self.robot.spec.lower, self.robot.spec.upper))
        for object_id in list(self.held):
            self.emit(DetachObject(object_id, anywhere), RemoveObject(object_id))

    def collision_object(self, msg: CollisionObject) -> None:
        op = _operation(msg)
        if op == REMOVE and not msg.id:
            self.emit(*(RemoveObject(i) for i in self.world))
            return
        edit = _in_header_frame(msg)
        if isinstance(edit, RemoveObject):
            self.emit(edit)
            return
        frame = self.frame(msg.header.frame_id, f"object {msg.id!r}")
        if isinstance(edit, MoveObject):
            self.emit(MoveObject(edit.id, Pose.from_matrix(frame @ edit.pose.matrix())))
        else:
            self.emit(type(edit)(_moved(edit.obstacle, frame)))

    def attached_object(self, msg: AttachedCollisionObject, state_is_diff: bool) -> None:
        op, object_id, link = _operation(msg.object), msg.object.id, msg.link_name
        if not state_is_diff and op != ADD:
            raise InvalidInputError(
                f"attached object {object_id!r}: robot_state.is_diff is false, so attached objects can only be added (operation ADD)"
            )
        if link and link not in self.robot.link_names:
            raise InvalidInputError(f"attached object {object_id!r}: unknown link {link!r}; the robot's links are {', '.join(self.robot.link_names)}")
        if op == REMOVE:
            self.detach(object_id, link)
        elif op in (ADD, APPEND):
            self.attach(msg, op)
        elif op == MOVE:
            raise InvalidInputError(f"attached object {object_id!r}: MOVE is not supported for attached objects (nor by MoveIt); detach, move, attach")
        else:
            raise InvalidInputError(f"attached object {object_id!r}: unknown operation {op}")

    def detach(self, object_id: str, link: str) -> None:
        if not object_id:
            ids = [i for i, h in self.held.items() if not link or h.link == link]
        elif object_id in self.held and link and self.held[object_id].link != link:
            raise InvalidInputError(
                f"attached object {object_id!r} is attached to {self.held[object_id].link}, not {link}: leave link_name empty or name the right link"
            )
        elif object_id not in self.held:
            raise UnknownObjectError(f"cannot detach {object_id!r}: the robot holds no such object")
        else:
            ids = [object_id]
        for i in ids:
            self.emit(DetachObject(i, self.joints(f"detaching {i!r} (it goes back into the world where its link is)")))

    def attach(self, msg: AttachedCollisionObject, op: int) -> None:
        object_id, link, touch = msg.object.id, msg.link_name, tuple(msg.touch_links)
        if not link:
            raise InvalidInputError(f"attached object {object_id!r} needs a link_name")
        if not object_id:
            raise InvalidInputError(f"an attached object on {link!r} has an empty id")
        if op == ADD and not _has_shapes(msg.object):
            if object_id not in self.world:
                raise InvalidInputError(
                    f"cannot attach {object_id!r} to {link!r}: no geometry given and the world has no object {object_id!r}"
                )
            self.emit(AttachWorldObject(object_id, link, self.joints(f"attaching world object {object_id!r}"), touch))
            return
        added = _in_header_frame(msg.object)
        header = msg.object.header.frame_id.removeprefix("/")
        if header == link:
            obstacle = added.obstacle
        else:
            to_link = np.linalg.inv(self.robot.frame_pose(link, self.joints(f"attaching {object_id!r} with a pose in frame {header!r}")))
            obstacle = _moved(added.obstacle, to_link @ self.frame(header, f"attached object {object_id!r}"))
        if op == APPEND and object_id in self.held:
            old = self.held[object_id]
            if old.link != link:
                raise InvalidInputError(f"cannot append to {object_id!r} on {link!r}: it is attached to {old.link}")
            obstacle, touch = old.obstacle.appended(obstacle), tuple(sorted(old.touch_links | set(touch)))
        if object_id in self.world:  # MoveIt: a world object of that name is replaced by what the hand holds
            self.emit(RemoveObject(object_id))
        self.emit(AttachObject(link, obstacle, touch))


def _where(what: str, plan: Callable[[], None]) -> None:
    """Run one step of the plan; its error names the message field, keeping its type (MoveIt's answer)."""
    try:
        plan()
    except (InvalidInputError, UnknownObjectError) as error:
        raise type(error)(f"{what}: {error}") from None


def _check_settings(msg: PlanningScene, padding: float) -> None:
    if len(msg.world.octomap.octomap.data):
        raise InvalidInputError("world.octomap: octomaps are not supported; send the occupied space as boxes or meshes")
    for entry in msg.link_padding:
        if abs(entry.padding - padding) > 1e-9:
            raise InvalidInputError(
                f"link_padding {entry.padding} for {entry.link_name!r}: this server pads every link by its collision_padding ({padding})"
            )
    for entry in msg.link_scale:
        if abs(entry.scale - 1.0) > 1e-9:
            raise InvalidInputError(f"link_scale {entry.scale} for {entry.link_name!r}: links cannot be scaled (1 only)")


def _check_acm(acm: AllowedCollisionMatrix, robot: RobotModel, world: dict[str, Obstacle], held: dict[str, AttachedObject]) -> None:
    """Refuse a matrix that asks for something the core's fixed collision rules do not do (module doc)."""
    names = list(acm.entry_names)
    if len(acm.entry_values) != len(names) or any(len(e.enabled) != len(names) for e in acm.entry_values):
        raise InvalidInputError(f"allowed_collision_matrix: {len(names)} entry_names need as many entry_values of as many values each")
    if len(acm.default_entry_values) != len(acm.default_entry_names):
        raise InvalidInputError("allowed_collision_matrix: default_entry_names and default_entry_values differ in length")
    for name, allowed in zip(acm.default_entry_names, acm.default_entry_values):
        if allowed:
            raise InvalidInputError(f"allowed_collision_matrix: a default entry lets {name!r} touch everything; name the pairs instead")
    geometry = {link.name for link in robot.urdf.robot.links if link.collisions}
    checked = {frozenset(pair) for pair in robot.spec.self_collision_pairs}

    def core_allows(a: str, b: str) -> bool | None:
        """The core's rule for a pair, or None where a matrix entry cannot matter."""
        if b in robot.link_names and a not in robot.link_names:
            a, b = b, a
        if a in robot.link_names:
            if a not in geometry or (b in robot.link_names and b not in geometry):
                return None
            if b in robot.link_names:
                return frozenset((a, b)) not in checked
            if b in world:
                return False
            if b in held:
                return None if a in held[b].allowed else False
            return None
        if a in held and b in held:
            return None if held[a].link == held[b].link else False
        if {a, b} <= set(world) | set(held) and not {a, b} <= set(world):
            return False
        return None

    for i, a in enumerate(names):
        for j, b in enumerate(names[:i]):
            value = bool(acm.entry_values[i].enabled[j])
            if value != bool(acm.entry_values[j].enabled[i]):
                raise InvalidInputError(f"allowed_collision_matrix: the entries for {a!r} and {b!r} disagree (the matrix must be symmetric)")
            rule = core_allows(a, b)
            if rule is not None and rule != value:
                if value:
                    raise InvalidInputError(
                        f"allowed_collision_matrix allows {b!r} to touch {a!r}: this server checks that pair (self pairs come from the"
                        " SRDF, nothing may touch a world object, a held object touches only its link and touch_links)"
                    )
                raise InvalidInputError(
                    f"allowed_collision_matrix forbids {b!r} touching {a!r}: the robot's SRDF disables that pair and this server cannot check it"
                )


def world_diff(objects: Sequence[CollisionObject]) -> PlanningScene:
    """A planning-scene diff that only changes these world objects (how a lone CollisionObject reads)."""
    scene = PlanningScene(is_diff=True)
    scene.robot_state.is_diff = True
    scene.world.collision_objects = list(objects)
    return scene


def edits_from_planning_scene(
    msg: PlanningScene, current: Scene, robot: RobotModel, *, frame_to_base: FrameToBase | None = None,
    current_q: Sequence[float] | None = None, padding: float = 0.0,
) -> list[Edit]:
    """The edits that make `current` the scene `msg` describes (a full scene or a diff), for one
    `CollisionWorld.apply`; InvalidInputError / UnknownObjectError (nothing to apply) where it is refused.

    `frame_to_base`: the node's static frames (raises UnknownFrameError for others); `current_q`: the
    arm's joint positions when the node knows them, for joints the message leaves out; `padding`: the
    world's collision_padding, the only `link_padding` accepted."""
    _check_settings(msg, padding)
    state = msg.robot_state
    q = _joint_positions(state.joint_state, robot, current_q)
    plan = _Plan(current, robot, q, frame_to_base)
    if not msg.is_diff or state.joint_state.name or state.attached_collision_objects:  # MoveIt applies the robot state then
        if not state.is_diff:
            plan.drop_held()
        for k, attached in enumerate(state.attached_collision_objects):
            _where(f"robot_state.attached_collision_objects[{k}]", lambda a=attached: plan.attached_object(a, state.is_diff))
    if not msg.is_diff:
        plan.emit(*(RemoveObject(i) for i in plan.world))
    for k, obj in enumerate(msg.world.collision_objects):
        _where(f"world.collision_objects[{k}] {obj.id!r}", lambda o=obj: plan.collision_object(o))
    if msg.allowed_collision_matrix.entry_names:
        _check_acm(msg.allowed_collision_matrix, robot, plan.world, plan.held)
    return plan.edits


def edits_from_attached_collision_object(
    msg: AttachedCollisionObject, current: Scene, robot: RobotModel, *, q: Sequence[float] | None = None,
    frame_to_base: FrameToBase | None = None,
) -> list[Edit]:
    """One AttachedCollisionObject (MoveIt's `attached_collision_object` topic) as edits; `q`: the arm's
    joint positions, needed to attach by id, detach, or convert a pose given outside the link's frame."""
    plan = _Plan(current, robot, None if q is None else tuple(float(v) for v in q), frame_to_base)
    _where("attached collision object", lambda: plan.attached_object(msg, True))
    return plan.edits


# ---- the reverse: get_planning_scene ---------------------------------------------------------------
def _collision_object_msg(obstacle: Obstacle, frame_id: str) -> CollisionObject:
    msg = CollisionObject()
    msg.header.frame_id, msg.id, msg.operation = frame_id, obstacle.id, CollisionObject.ADD
    msg.pose = pose_to_msg(obstacle.pose)
    for p in obstacle.primitives:
        msg.primitives.append(SolidPrimitive(type=PRIMITIVE_TYPES[p.kind], dimensions=list(p.dimensions)))
        msg.primitive_poses.append(pose_to_msg(p.pose))
    for m in obstacle.meshes:
        msg.meshes.append(Mesh(
            vertices=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in m.vertices],
            triangles=[MeshTriangle(vertex_indices=[int(v) for v in t]) for t in m.triangles],
        ))
        msg.mesh_poses.append(pose_to_msg(m.pose))
    return msg


def _attached_msg(held: AttachedObject) -> AttachedCollisionObject:
    """As MoveIt reports a held object: in its link's frame, operation ADD."""
    return AttachedCollisionObject(link_name=held.link, object=_collision_object_msg(held.obstacle, held.link), touch_links=sorted(held.touch_links))


def _acm_msg(scene: Scene, robot: RobotModel) -> AllowedCollisionMatrix:
    """The core's rules as a matrix: the SRDF's disabled self pairs, held objects with their touch links."""
    links = [link.name for link in robot.urdf.robot.links if link.collisions]
    checked = {frozenset(pair) for pair in robot.spec.self_collision_pairs}
    names = links + list(scene.attached)

    def allowed(a: str, b: str) -> bool:
        if a == b:
            return False
        if a in scene.attached or b in scene.attached:
            h, other = (scene.attached[a], b) if a in scene.attached else (scene.attached[b], a)
            return other in h.allowed or (other in scene.attached and scene.attached[other].link == h.link)
        return frozenset((a, b)) not in checked

    return AllowedCollisionMatrix(entry_names=names, entry_values=[AllowedCollisionEntry(enabled=[allowed(a, b) for b in names]) for a in names])


def planning_scene_from(
    scene: Scene, robot: RobotModel, components: int | PlanningSceneComponents = ALL_COMPONENTS, *,
    q: Sequence[float] | None = None, padding: float = 0.0,
) -> PlanningScene:
    """The scene as `get_planning_scene` answers (MoveIt's getPlanningSceneMsg): a full scene
    (`is_diff` false) with the parts `components` asks for. `q`: the arm's joint positions, if known,
    for ROBOT_STATE; `padding`: the world's collision_padding, reported as every link's padding."""
    bits = components.components if isinstance(components, PlanningSceneComponents) else int(components)
    C = PlanningSceneComponents
    base = robot.spec.base_link
    msg = PlanningScene(is_diff=False)
    if bits & C.SCENE_SETTINGS:
        msg.robot_model_name = robot.spec.name
    if bits & C.TRANSFORMS:
        identity = TransformStamped()
        identity.header.frame_id = identity.child_frame_id = base
        msg.fixed_frame_transforms = [identity]
    if bits & (C.ROBOT_STATE | C.ROBOT_STATE_ATTACHED_OBJECTS):
        if q is not None:
            msg.robot_state.joint_state = JointState(name=list(robot.spec.joint_names), position=[float(v) for v in q])
        if bits & C.ROBOT_STATE_ATTACHED_OBJECTS:
            msg.robot_state.attached_collision_objects = [_attached_msg(h) for h in scene.attached.values()]
    if bits & C.ALLOWED_COLLISION_MATRIX:
        msg.allowed_collision_matrix = _acm_msg(scene, robot)
    if bits & C.LINK_PADDING_AND_SCALING:
        links = [link.name for link in robot.urdf.robot.links if link.collisions]
        msg.link_padding = [LinkPadding(link_name=n, padding=float(padding)) for n in links]
        msg.link_scale = [LinkScale(link_name=n, scale=1.0) for n in links]
    if bits & C.WORLD_OBJECT_GEOMETRY:
        msg.world.collision_objects = [_collision_object_msg(o, base) for o in scene.obstacles.values()]
    elif bits & C.WORLD_OBJECT_NAMES:
        msg.world.collision_objects = [CollisionObject(id=i) for i in scene.obstacles]
    if bits & C.OCTOMAP:
        msg.world.octomap.header.frame_id = base
    return msg
