# Parameters of the mace_ros IK server (`ik_server`). Every one has the same default in code;
# empty strings mean "the shipped one". All but robot_config, robot_description_timeout, base_link, tip_link, prior_checkpoint,
# pose_prior_checkpoint, prior_precision, device, solver_process, solver_cpus, solver_processes, compiled_kernels,
# executor_threads and follow_move_group can be changed while the node runs (`ros2 param set`).
mace_ik_server:
  ros__parameters:
    robot_config: ""            # robot description extras (config/panda.yaml)
    robot_description_timeout: 60.0  # s to wait for /robot_description when robot_description_semantic comes without it
    base_link: panda_link0
    tip_link: panda_hand
    group_name: panda_arm       # accepted PositionIKRequest.group_name ("" too)
    prior_checkpoint: ""        # mace_ros/models/panda_prior.pt (position-only requests)
    pose_prior_checkpoint: ""   # mace_ros/models/panda_pose_prior.pt (full-pose requests)
    prior_precision: auto       # float32 | bfloat16 (hidden layers) | auto: bfloat16 where the CPU/GPU has it natively
    device: cpu                 # or cuda
    torch_threads: 2
    executor_threads: 16        # compute_ik_batch and sample_ik requests wait for their answers in these (more wait, stamped, for one); compute_ik holds none
    solver_process: true        # solve in a child process with its own interpreter lock (false: a thread of this one)
    solver_cpus: auto           # CPUs of the solver process: auto (with 2 or more, the highest is its alone) | none | "2,3"
    solver_processes: 2         # the first on solver_cpus; the others on the node's CPUs take the overflow under load (1 CPU: one)
    compiled_kernels: true      # on the CPU, each refinement iteration is one compiled (numba) kernel call; false: the torch path
    follow_move_group: false    # true: follow move_group's monitored_planning_scene and take its scene at start-up
    position_tolerance: 0.001   # m
    orientation_tolerance: 0.01 # rad, for full-pose requests
    position_only_ik: false     # MoveIt's name: true makes compute_ik ignore the pose's orientation
    collision_padding: 0.0      # m, clearance every answer keeps from obstacles (0 as in MoveIt)
    default_timeout: 0.1        # s, used when a request's timeout is zero
    max_solutions: 256
    cache_size: 16              # tuned posteriors kept (LRU), keyed by (scene version, target)
    tune_queue_size: 2          # tune goals that may wait behind the running one; more are refused
    max_batch: 32               # IK requests in the solver at once (rows go to them by deadline; what cannot finish is shed; a batch goal counts a sixteenth)
    static_frames: [""]         # "name x y z": a frame whose origin is at (x, y, z) in the base frame
    mace:
      n_samples: 256
      quantile: 0.0625
      steps_per_iteration: 4
      learning_rate: 0.0005
      pose_learning_rate: 0.0001  # for full-pose tunes
      default_time_budget: 3.0  # s, for ~/goal and a tune goal with a zero budget
      default_target_success_rate: 0.95
      score: refined            # what a tune optimises: refined (samples that refine into valid exact answers) | paper (Table 1's)
    goal_solutions: 8           # verified solutions published on ~/solutions after a goal job
    scene_tuning: true          # tune a scene model in the background once a scene with obstacles has stayed
    scene_model:
      budget: 120.0             # s of background tuning per scene version
      settle_time: 3.0          # s a scene must stay unchanged before background tuning starts
      default_budget: 10.0      # s, for a ~/tune_scene goal with a zero budget
