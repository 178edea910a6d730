# Franka Emika Panda as the IK engine sees it. Facts from shared/notes/panda.md.
# `urdf`: a path, or "pybullet_data:<relative path>" for a description that ships with pybullet.
robot:
  name: panda
  urdf: "pybullet_data:franka_panda/panda.urdf"
  base_link: panda_link0
  tip_link: panda_hand
  joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  # Official franka_description limits (the URDF's <limit> tags are wider).
  lower: [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
  upper: [ 2.8973,  1.7628,  2.8973, -0.0698,  2.8973,  3.7525,  2.8973]
  # Joints that are not IK variables, held fixed for collision checks (fingers open).
  fixed_joints:
    panda_finger_joint1: 0.04
    panda_finger_joint2: 0.04
  # The 20 self-collision pairs MoveIt's Panda configuration leaves enabled; every other pair is
  # disabled (adjacent, never-colliding, and the default-disabled hand-link5, link5-link7, fingers).
  self_collision_pairs:
    - [panda_hand, panda_link0]
    - [panda_hand, panda_link1]
    - [panda_hand, panda_link2]
    - [panda_leftfinger, panda_link0]
    - [panda_leftfinger, panda_link1]
    - [panda_leftfinger, panda_link2]
    - [panda_leftfinger, panda_link5]
    - [panda_rightfinger, panda_link0]
    - [panda_rightfinger, panda_link1]
    - [panda_rightfinger, panda_link2]
    - [panda_rightfinger, panda_link5]
    - [panda_link0, panda_link5]
    - [panda_link0, panda_link6]
    - [panda_link0, panda_link7]
    - [panda_link1, panda_link5]
    - [panda_link1, panda_link6]
    - [panda_link1, panda_link7]
    - [panda_link2, panda_link5]
    - [panda_link2, panda_link6]
    - [panda_link2, panda_link7]
  # The tip stays inside this sphere (max distance over 5 M random configurations: 0.858 m).
  # A target outside it is reported unreachable without sampling.
  reach_center: [0.0, 0.0, 0.333]
  reach_radius: 0.86
