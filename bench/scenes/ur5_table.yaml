name: ur5_table
robot: ur5
description: For the UR5 (its base at the origin), a table top (0.8 x 1.0 m at 0.25 m) with four legs in front of the robot; targets just above it.
obstacles:
  - id: table
    pose: {position: [0.65, 0.0, 0.0]}
    primitives:
      - {type: box, dimensions: [0.8, 1.0, 0.03], pose: {position: [0.0, 0.0, 0.235]}}
      - {type: cylinder, dimensions: [0.22, 0.02], pose: {position: [0.35, 0.45, 0.11]}}
      - {type: cylinder, dimensions: [0.22, 0.02], pose: {position: [0.35, -0.45, 0.11]}}
      - {type: cylinder, dimensions: [0.22, 0.02], pose: {position: [-0.35, 0.45, 0.11]}}
      - {type: cylinder, dimensions: [0.22, 0.02], pose: {position: [-0.35, -0.45, 0.11]}}
target_region: {min: [0.35, -0.35, 0.33], max: [0.75, 0.35, 0.45]}
