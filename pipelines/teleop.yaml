# yaml-language-server: $schema=pipeline.schema.json
# Peg-in-hole by teleoperation: the whole cell, taught once through the data glove, then optimised and executed.
#   pbd launch pipelines/teleop.yaml               # then send pbd.TaskCommand on pbd/teleop/<you>/command:
#                                                  # teach (method teleoperation), optimise, execute / run SKILL
# Teaching (the master's teach phase): master --enable(node glove, mode teleoperation)--> glove
#   glove --imu (Cobra, 120 Hz), liberty (Liberty, 240 Hz)--> fusion_ik (Eq. 1-3 + the IV.A mapping)
#   fusion_ik --servo, gripper--> sim_robot (servo mode); fusion_ik --stop--> sim_robot when the glove goes stale
#   sim_robot --joint_states, gripper commands--> demo_recorder --demonstration--> master (then enable off: the
#   glove stops, fusion_ik's stale-stream stop holds the robot until the master moves it)
#   sim_robot --state--> glove: the operator's eyes (they correct by hand near the grasp and over the hole)
# Then, as pipelines/kinesthetic.yaml (same node set and master parameters):
#   sim_robot --state--> depth_camera --points, pose--> hole_estimator, tracker, obstacle_map
#   master --plan_request--> global_planner --result--> master (the skill)
#   master --plan (the skill's plan), trajectory--> local_replanner <--hole-- hole_estimator
#   local_replanner --trajectory (spliced tail), result--> master --trajectory, gripper, stop, cycle--> sim_robot
#   master --enable--> depth_camera, hole_estimator, tracker (on only in the phases that need them)
#   master --hole_target--> hole_estimator (the taught hole: where Algorithm 1 crops)
# The robot takes commands from two nodes: fusion_ik's servo stream while teaching, the master's trajectories
# after it (any valid motion command resumes a stopped robot); stop and gripper come from either (key wildcards).
# Pacing: none yet; the sim runs at rtf <= 1.
name: teleop
cell:
  name: teleop
  seed: 0                       # disk angle of the demonstration; every cycle then asks the sim for a new one
  overrides: {}                 # the default cell: every hole is reachable with the tool vertical (tests/test_sim_reach.py)
router: {port: 0}
nodes:
  sim_robot:
    type: sim_robot
    inputs:
      trajectory: master/trajectory       # the master moves the robot after teaching (it relays the replanner's tail)
      stop: pbd/teleop/*/stop             # hold in place, with the reason: master/stop and fusion_ik/stop
      cycle: master/cycle                 # a new disk angle at each cycle's start
      gripper: pbd/teleop/*/gripper       # fusion_ik's pinch while teaching, the master's after
      servo: fusion_ik/servo              # the teleoperation mapping's joint targets (teaching)
      jog: ""
      freedrive: ""
    params: {rtf: 1.0, tick_hz: 125.0, seed: 0}   # seed: the cycles' disk angles
    restart: never                        # a dead robot is a failed run (the master stops on stale joint_states)
  glove:
    type: glove
    inputs: {clock: sim_robot/clock, enable: master/enable, scene: sim_robot/state}
    # the synthetic operator; start_s after the master's enable; waits for it (start_enabled false)
    params: {subject: s1_steady, seed: 1, start_s: 0.5, start_enabled: false}
    restart: on-failure
  fusion_ik:
    type: fusion_ik
    inputs: {imu: glove/imu, liberty: glove/liberty, joint_states: sim_robot/joint_states}
    params:
      w_x: 0.97                           # Eq. (2) weights, summing to one
      w_r: 0.02
      w_s: 0.01
      stale_s: 0.1                        # s of sim time without a hand frame: stop the robot
      smoothing_hz: 2.0                   # Hz, low-pass of the hand pose (tremor, tracker noise)
    restart: on-failure
  demo_recorder:
    type: demo_recorder
    inputs: {joint_states: sim_robot/joint_states, gripper: fusion_ik/gripper, enable: master/enable}
    # records from the start (the master enables the glove, not this instance); the grasp-to-release teaching
    # time does not count the wait before the teach command
    params: {method: teleoperation, subject: s1_steady, sample: 4, start_enabled: true}
    restart: on-failure
  depth_camera:
    type: depth_camera
    inputs: {state: sim_robot/state, enable: master/enable}
    # 424x240: at 848x480 the D435's Min-Z (195 mm) hides the held sample; 15 Hz keeps the pipeline on 2 cores
    params: {mode: "424x240", fps: 15.0, points_stride: 1, start_enabled: false}
    restart: on-failure
  hole_estimator:
    type: hole_estimator
    inputs: {points: depth_camera/points, pose: depth_camera/pose, gripper: sim_robot/gripper_state,
             target: master/hole_target, enable: master/enable}
    params:
      crop_side: 0.08                     # l of Algorithm 1 (m): holds the nearest hole after a disk turn
      area_ratio_min: 0.6                 # rho
      start_enabled: false
    restart: on-failure
  tracker:
    type: tracker
    inputs: {points: depth_camera/points, camera_info: depth_camera/camera_info, gripper: sim_robot/gripper_state,
             enable: master/enable}
    params: {icp_distance: 0.003, start_enabled: false}   # m
    restart: on-failure
  obstacle_map:
    type: obstacle_map                    # recorded; the master does not send it to the planners yet
    inputs: {points: depth_camera/points, pose: depth_camera/pose, gripper: sim_robot/gripper_state, clear: ""}
    restart: on-failure
    required: false
  global_planner:
    type: global_planner
    inputs: {request: master/plan_request}
    params:
      planner: rrtstar
      check_budget: 1500                  # collision checks per non-functional part (deterministic)
      time_budget_s: 5.0                  # s, wall-clock safety net per part
    restart: on-failure
  local_replanner:
    type: local_replanner
    inputs: {plan: master/plan, trajectory: master/trajectory, hole: hole_estimator/hole}
    params:
      lookahead_s: 0.4                    # s: the tail starts this long after the observation (it reaches the
                                          # robot through the master; unpaced, 0.1 s was in the past on 2 loaded cores)
      replan_threshold: 0.002             # m: splice again when the goal moves more than this
    restart: on-failure
  master:
    type: master
    inputs:
      command: pbd/teleop/*/command       # whoever commands from outside the pipeline (pbd demo / pbd run)
      demonstration: demo_recorder/demonstration
    params:
      demo_node: glove                    # the teach phase switches the glove (the operator) on and off
      teach_timeout_s: 300.0              # s of sim time a teleoperated demonstration may take
      skill_file: ""                      # a skill file to load at start and to write when taught ('' = neither)
      grasp_dwell_s: 1.0                  # s at rest at the grasp while the gripper closes
      hole_wait_s: 5.0                    # s at rest above the taught hole after the transport, waiting for a
                                          # found estimate and its spliced tail (then stop: never guess the hole)
      approach_speed: 0.02                # m/s, the straight approach from the tail's end to above the hole
      # Z alignment in the estimated hole plane (m, s): a +-3 mm search with a 0.6 mm light press (1.2 mm and
      # more trip the sim's 30 N contact stop); then release and verify the released sample (release_first)
      z_amplitude: 0.003
      z_press_depth: 0.0006
      z_descent_s: 2.0
      z_pattern_s: 6.0
      release_first: true
      released_min_depth: 0.003           # m: a released sample this far below the disk top is in the hole
      # object model of the insertion check (m): 29.5 mm samples in 30.2 mm holes
      sample_radius: 0.01475
      hole_radius: 0.0151
      sample_height: 0.03
      lateral_margin: 0.0005              # m, tracker accuracy added to the 0.35 mm clearance
      # supervision, sim time (s)
      camera_timeout_s: 1.0
      tracker_timeout_s: 1.0
      replan_timeout_s: 0.5
      plan_timeout_s: 60.0
    restart: never                        # the master is the supervisor: if it dies the run has failed
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params: {mode: save}
    required: false
