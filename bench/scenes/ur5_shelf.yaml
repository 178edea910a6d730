name: ur5_shelf
robot: ur5
description: >
  For the UR5 (its base at the origin), a shelf unit 0.55 m in front of it: side panels, a back panel and three boards at 0.2,
  0.5 and 0.8 m; the targets are on the two lower compartments.
obstacles:
  - id: shelf
    pose: {position: [0.7, 0.0, 0.0]}
    primitives:
      - {type: box, dimensions: [0.3, 0.8, 0.02], pose: {position: [0.0, 0.0, 0.2]}}
      - {type: box, dimensions: [0.3, 0.8, 0.02], pose: {position: [0.0, 0.0, 0.5]}}
      - {type: box, dimensions: [0.3, 0.8, 0.02], pose: {position: [0.0, 0.0, 0.8]}}
      - {type: box, dimensions: [0.3, 0.02, 0.9], pose: {position: [0.0, 0.41, 0.45]}}
      - {type: box, dimensions: [0.3, 0.02, 0.9], pose: {position: [0.0, -0.41, 0.45]}}
      - {type: box, dimensions: [0.02, 0.8, 0.9], pose: {position: [0.16, 0.0, 0.45]}}
target_region: {min: [0.56, -0.3, 0.28], max: [0.7, 0.3, 0.42]}
