"""`~/markers`: the scene's obstacles and the latest answers' tips, for RViz."""

from __future__ import annotations

import torch
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from mace_ros.world.robot import RobotModel
from mace_ros.world.shapes import Obstacle, Primitive


class SceneMarkers:
    """Publishes the whole marker set on every change (the topic is latched). Each obstacle's markers
    are made once (obstacles never change; an edit makes a new one): rclpy's message constructors cost
    a scene edit more than the edit itself."""

    def __init__(self, publisher, robot: RobotModel):
        self.publisher, self.robot = publisher, robot
        self._made: dict[str, tuple[Obstacle, list[Marker]]] = {}  # obstacle id -> (the obstacle, its markers)

    def publish(self, obstacles: list[Obstacle], solutions: torch.Tensor | None = None) -> None:
        markers = MarkerArray()
        markers.markers.append(Marker(action=Marker.DELETEALL))
        made = {}
        for obstacle in obstacles:
            entry = self._made.get(obstacle.id)
            if entry is None or entry[0] is not obstacle:
                entry = (obstacle, self._obstacle_markers(obstacle))
            made[obstacle.id] = entry
            markers.markers.extend(entry[1])
        self._made = made
        if solutions is not None and len(solutions):
            tips = Marker(ns="solutions", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD, color=ColorRGBA(g=0.9, a=1.0))
            tips.header.frame_id = self.robot.spec.base_link
            tips.scale.x = tips.scale.y = tips.scale.z = 0.02
            tips.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in self.robot.tip_position(solutions).tolist()]
            markers.markers.append(tips)
        self.publisher.publish(markers)

    def _obstacle_markers(self, obstacle: Obstacle) -> list[Marker]:
        out = []
        for j, (shape, pose) in enumerate(obstacle.shapes_in_base()):
            m = Marker(ns=obstacle.id, id=j, action=Marker.ADD, color=ColorRGBA(r=0.3, g=0.4, b=0.9, a=0.6))
            m.header.frame_id = self.robot.spec.base_link
            m.pose.position.x, m.pose.position.y, m.pose.position.z = pose.position
            m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = pose.orientation
            if isinstance(shape, Primitive) and shape.kind != "cone":
                d = shape.dimensions
                m.type = {"box": Marker.CUBE, "sphere": Marker.SPHERE, "cylinder": Marker.CYLINDER}[shape.kind]
                m.scale.x, m.scale.y, m.scale.z = (
                    d if shape.kind == "box" else (2 * d[0],) * 3 if shape.kind == "sphere" else (2 * d[1], 2 * d[1], d[0])
                )
            else:  # a mesh or a cone: a small sphere at its origin
                m.type, m.scale.x, m.scale.y, m.scale.z = Marker.SPHERE, 0.05, 0.05, 0.05
            out.append(m)
        return out
