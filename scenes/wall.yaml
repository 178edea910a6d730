name: wall
description: >
  The paper's wall: a vertical plate 0.45 m in front of the robot, 0.8 m wide and 0.65 m tall;
  the targets are behind it, so the arm must reach over the top.
obstacles:
  - id: wall
    pose: {position: [0.45, 0.0, 0.325]}
    primitives:
      - {type: box, dimensions: [0.02, 0.8, 0.65]}
target_region: {min: [0.52, -0.25, 0.15], max: [0.72, 0.25, 0.5]}
