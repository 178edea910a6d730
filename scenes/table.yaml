name: table
description: A table top (0.8 x 1.0 m at 0.25 m) with four legs in front of the robot; targets just above it.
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
targets:  # found by `mace-ros scene-targets` (seed 0); witness = a verified solution
  - position: [0.55378, -0.03675, 0.35288]
    witness: [-2.60774, -0.11897, 2.54794, -2.18305, 2.61627, 2.55016, -2.61470]
  - position: [0.67919, -0.05333, 0.41130]
    witness: [-0.39995, 0.38313, 0.38697, -1.85430, -2.89684, 1.96402, -0.08582]
  - position: [0.60638, 0.20402, 0.44156]
    witness: [0.10541, 0.45124, 0.51230, -1.64948, 1.52898, 3.69598, 2.41291]
  - position: [0.51804, 0.17158, 0.37856]
    witness: [2.29539, -0.48540, -1.68291, -2.23700, -1.97920, 1.38151, -2.61667]
  - position: [0.70971, 0.04597, 0.44457]
    witness: [0.04447, 1.29142, 2.81669, -0.13456, -2.83276, 0.80236, -0.62914]
  - position: [0.61454, 0.28989, 0.36240]
    witness: [-0.59813, 1.01967, 1.30856, -1.69426, 0.06864, 2.27138, 2.49764]
  - position: [0.35754, -0.22731, 0.41836]
    witness: [2.23008, 0.43358, -2.79827, -2.61011, -0.22566, 2.49037, 1.80305]
  - position: [0.58404, -0.10894, 0.44265]
    witness: [2.24502, -1.50033, -1.07863, -1.22294, -1.14884, 0.45419, -0.47801]
  - position: [0.42609, 0.06363, 0.44679]
    witness: [-1.29369, -1.29959, 1.51432, -2.57335, -1.87153, 1.59480, -2.86987]
  - position: [0.54169, 0.29388, 0.43409]
    witness: [0.56214, 0.14266, -0.07069, -1.97325, -1.43548, 2.46798, -1.98839]
