# Universal Robots UR5 as the IK engine sees it: example-robot-data's ur_description (the URDF's
# limits, STL collision meshes, the SRDF's disabled pairs). The chain ends at tool0, the flange, as in
# MoveIt's ur_moveit_config.
robot:
  name: ur5
  urdf: "example-robot-data:robots/ur_description/urdf/ur5_robot.urdf"
  srdf: "example-robot-data:robots/ur_description/srdf/ur5.srdf"
  base_link: base_link
  tip_link: tool0
  group_name: manipulator
  # The SRDF names no group state: the ready pose is the middle of the limits (all zeros).
  ready_state: home
  joint_names: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]
  lower: [-6.28318530718, -6.28318530718, -3.14159265359, -6.28318530718, -6.28318530718, -6.28318530718]
  upper: [ 6.28318530718,  6.28318530718,  3.14159265359,  6.28318530718,  6.28318530718,  6.28318530718]
  # The tool flange stays inside this sphere about the shoulder (max distance over 200 k random configurations: 0.950 m).
  reach_center: [0.0, 0.0, 0.089159]
  reach_radius: 0.96
