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
targets:  # found by `mace-ros scene-targets` (seed 0); witness = a verified solution
  - position: [0.52168, -0.01911, 0.18267]
    witness: [2.80512, -0.54137, -2.63888, -2.11563, 1.73658, 3.36638, -2.51157]
  - position: [0.52055, 0.01107, 0.18018]
    witness: [-2.09454, -0.68687, 2.11229, -2.27803, 1.98427, 2.19488, 0.48491]
  - position: [0.46921, -0.02910, 0.21940]
    witness: [1.90870, -1.52911, -1.53992, -2.23160, -1.72833, 0.69563, 2.38754]
  - position: [0.47655, 0.03396, 0.21558]
    witness: [-0.00347, 0.46326, 0.09174, -1.96239, -0.06798, 1.35295, 0.70998]
  - position: [0.49818, -0.05567, 0.20892]
    witness: [2.63528, -0.35448, -2.64193, -2.23493, 2.07062, 2.96192, 0.76867]
  - position: [0.49033, -0.03424, 0.19144]
    witness: [-1.34116, 1.05875, 1.30755, -2.18113, -0.88961, 1.79875, 1.70435]
  - position: [0.48775, -0.02680, 0.13595]
    witness: [-0.46421, 0.53695, 0.43114, -2.15223, -0.44944, 1.99889, -2.87184]
  - position: [0.50591, -0.03905, 0.16711]
    witness: [-2.81328, -0.41764, 2.75672, -2.28417, 0.12102, 2.46354, -0.63948]
  - position: [0.46427, 0.02758, 0.17082]
    witness: [0.91471, 0.79061, -1.03158, -2.09700, -2.18149, 3.58647, -0.95132]
  - position: [0.47537, 0.00306, 0.21838]
    witness: [0.61244, 0.24531, -0.54995, -2.38342, 2.30038, 2.63042, -1.47311]
