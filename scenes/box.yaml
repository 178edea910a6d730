name: box
description: >
  The paper's box: an open-topped box (0.3 x 0.3 m, 0.25 m tall walls, 1 cm thick) on the floor
  in front of the robot, with the targets inside it.
obstacles:
  - id: box
    pose: {position: [0.5, 0.0, 0.0]}
    primitives:
      - {type: box, dimensions: [0.32, 0.32, 0.01], pose: {position: [0.0, 0.0, 0.005]}}
      - {type: box, dimensions: [0.01, 0.32, 0.25], pose: {position: [0.155, 0.0, 0.125]}}
      - {type: box, dimensions: [0.01, 0.32, 0.25], pose: {position: [-0.155, 0.0, 0.125]}}
      - {type: box, dimensions: [0.3, 0.01, 0.25], pose: {position: [0.0, 0.155, 0.125]}}
      - {type: box, dimensions: [0.3, 0.01, 0.25], pose: {position: [0.0, -0.155, 0.125]}}
target_region: {min: [0.42, -0.08, 0.12], max: [0.58, 0.08, 0.22]}
