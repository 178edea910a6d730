name: shelf
description: >
  A shelf unit 0.55 m in front of the robot: side panels, a back panel and three boards at 0.2,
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
targets:  # found by `mace-ros scene-targets` (seed 0); witness = a verified solution
  - position: [0.56782, -0.09631, 0.32179]
    witness: [0.63636, 0.74247, -1.14537, -2.12328, 2.29512, 0.89669, -2.16163]
  - position: [0.60301, 0.25165, 0.36334]
    witness: [1.59072, 1.44271, -1.55228, -1.90264, -2.60848, 2.30021, 2.06488]
  - position: [0.56794, 0.29075, 0.30942]
    witness: [2.67911, -0.98252, -2.05573, -2.04780, 2.85915, 1.23632, -2.25985]
  - position: [0.67053, -0.12344, 0.34816]
    witness: [-0.15167, 1.39014, -0.91119, -0.51300, 2.48076, 0.32781, -0.19958]
  - position: [0.58258, 0.05582, 0.37898]
    witness: [0.59753, 0.18018, -0.45120, -2.23138, -2.68482, 1.80409, -1.80217]
  - position: [0.56747, -0.19297, 0.36664]
    witness: [-2.42561, -1.20756, 1.95784, -1.71685, 1.89770, 3.72753, 1.11780]
  - position: [0.56898, -0.28359, 0.36048]
    witness: [-2.50686, -0.73381, 1.84725, -2.01912, 2.52623, 1.99945, -2.78891]
  - position: [0.62860, -0.20790, 0.31668]
    witness: [-1.23410, 0.86537, 0.96379, -1.89393, -0.89140, 3.20941, 1.31322]
  - position: [0.59839, -0.05229, 0.37589]
    witness: [-1.96356, -0.73320, 1.67958, -2.10898, -0.91564, 2.85319, -1.80476]
  - position: [0.58412, 0.05214, 0.28312]
    witness: [2.21331, -0.59866, -2.15618, -2.08332, 1.51236, 2.16021, -1.84450]
