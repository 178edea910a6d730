name: window
description: >
  The paper's window: a vertical plate 0.4 m in front of the robot with a 0.3 m square hole centred
  at height 0.5 m; the targets are beyond the hole.
obstacles:
  - id: window
    pose: {position: [0.4, 0.0, 0.5]}
    primitives:
      - {type: box, dimensions: [0.02, 1.2, 0.35], pose: {position: [0.0, 0.0, 0.325]}}
      - {type: box, dimensions: [0.02, 1.2, 0.35], pose: {position: [0.0, 0.0, -0.325]}}
      - {type: box, dimensions: [0.02, 0.45, 0.3], pose: {position: [0.0, 0.375, 0.0]}}
      - {type: box, dimensions: [0.02, 0.45, 0.3], pose: {position: [0.0, -0.375, 0.0]}}
target_region: {min: [0.48, -0.12, 0.4], max: [0.7, 0.12, 0.6]}
