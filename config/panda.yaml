# Franka Emika Panda as the IK engine sees it.
# `urdf`, `srdf`: paths, or "example-robot-data:<path>" for a file of PyPI's example-robot-data, which
# ships franka_description's Panda (official limits, STL collision meshes, MoveIt's SRDF).
robot:
  name: panda
  urdf: "example-robot-data:robots/panda_description/urdf/panda.urdf"
  srdf: "example-robot-data:robots/panda_description/srdf/panda.srdf"
  base_link: panda_link0
  tip_link: panda_hand
  # The planning group requests name: MoveIt's panda_moveit_config calls the arm's chain panda_arm.
  group_name: panda_arm
  # The SRDF group state used as the ready pose (warm-up, tests): franka_description's "default".
  ready_state: default
  joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  # Official franka_description limits (the same as the URDF's <limit> tags; the prior records them).
  lower: [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
  upper: [ 2.8973,  1.7628,  2.8973, -0.0698,  2.8973,  3.7525,  2.8973]
  # Joints that are not IK variables, held fixed for collision checks (fingers open).
  fixed_joints:
    panda_finger_joint1: 0.04
    panda_finger_joint2: 0.04
  # Self-collision pairs are not listed here: every pair of links with collision geometry is checked
  # except the SRDF's disable_collisions (MoveIt's rule); for the Panda that leaves 20.
  # The tip stays inside this sphere (max distance over 5 M random configurations: 0.858 m).
  # A target outside it is reported unreachable without sampling.
  reach_center: [0.0, 0.0, 0.333]
  reach_radius: 0.86
