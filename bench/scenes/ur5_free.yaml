name: ur5_free
robot: ur5
description: The UR5 in free space; targets anywhere in a box around it, above the floor it stands on.
obstacles: []
target_region: {min: [-0.6, -0.6, 0.05], max: [0.7, 0.6, 0.7]}
