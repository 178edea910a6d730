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
targets:  # found by `mace-ros scene-targets` (seed 0); witness = a verified solution
  - position: [0.67919, -0.05333, 0.41130]
    witness: [-0.39995, 0.38313, 0.38697, -1.85430, -2.89684, 1.96402, -0.08582]
  - position: [0.67294, 0.00713, 0.44712]
    witness: [-0.89191, 0.73254, 1.22926, -1.87184, -2.76473, 1.43867, -2.39227]
  - position: [0.60998, 0.06601, 0.54881]
    witness: [-0.07931, 0.96666, 1.12884, -0.66706, -1.89050, 0.17761, 1.21217]
  - position: [0.60641, -0.07866, 0.43413]
    witness: [-2.81498, -0.53162, 2.84772, -1.58776, -1.37949, 0.98741, 1.23472]
  - position: [0.67074, 0.11416, 0.42018]
    witness: [2.73722, -0.79537, -2.06335, -1.29554, 1.91563, 3.69446, 2.76524]
  - position: [0.67310, -0.00866, 0.55968]
    witness: [-2.88611, -0.71883, 2.40288, -1.25742, 2.35825, 0.71828, -0.21993]
  - position: [0.60433, 0.01828, 0.55827]
    witness: [2.88868, -1.12208, -1.52548, -0.76733, -2.45290, 0.00806, -2.49313]
  - position: [0.51406, -0.07096, 0.43002]
    witness: [0.39520, 0.04435, -0.30557, -2.26140, 1.31755, 3.53061, -1.76446]
  - position: [0.55312, -0.11125, 0.46092]
    witness: [0.76920, -0.02060, -0.86191, -2.14111, -1.79072, 2.01310, 0.60158]
  - position: [0.57018, -0.04272, 0.51320]
    witness: [-0.05370, 0.62318, 0.15369, -1.50543, -2.32986, 0.03970, 1.03927]
