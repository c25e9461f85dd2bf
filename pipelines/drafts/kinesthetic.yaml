# yaml-language-server: $schema=../pipeline.schema.json
# DRAFT (master branch): peg-in-hole by kinesthetic teaching, the whole cell. It lives in drafts/ (not checked
# by tests/test_pipeline.py) until the missing nodes exist; then it moves to pipelines/kinesthetic.yaml.
#   pbd launch pipelines/kinesthetic.yaml          # then: teach, optimise, execute (pbd demo --method kinesthetic)
# Status of the nodes named here, on the master branch:
#   present: sim_robot, depth_camera, master, recorder, rerun_mirror
#   MISSING (other branches; type names are a guess, reconcile at integration):
#     demonstration   demo branch: the kinesthetic teacher (operator model pushing the arm in free drive,
#                     gripper trigger) that publishes pbd.Demonstration/1 on demonstration/demonstration
#     hole_estimator  perception branch: Algorithm 1 -> pbd.HoleEstimate on hole_estimator/hole
#     tracker         perception branch: FPFH + RANSAC then ICP -> pbd.ObjectPose on tracker/object_pose
#     global_planner  planning branch: segment / optimise / move requests -> results, by request id
#     local_replanner planning branch: Fig. 5 replan of the running tail -> a spliced trajectory
#   Every node the master switches (depth_camera, hole_estimator, tracker, demonstration) needs an input
#   `enable: master/enable` (pbd.Enable/1: act only on messages whose node is its own instance name); the
#   present depth_camera has none yet, so it renders all the time.
#   Pacing (pacing branch): sim_robot should pace on master, hole_estimator, tracker, local_replanner.
# `pbd check pipelines/drafts/kinesthetic.yaml` today: types, params and input names pass; it reports dangling inputs for
# the missing nodes, for `*/gripper` (the checker takes `*` for a node name; the engine supports the wildcard)
# and for `operator/command` (the CLI publishes commands: the checker needs to know of it).
name: kinesthetic
cell:
  name: cell
  seed: 0                       # disk stop angle of the demonstration (each later cycle: a new angle)
  overrides: {}
router: {port: 0}
nodes:
  sim_robot:
    type: sim_robot
    inputs:
      trajectory: master/trajectory     # the master alone moves the robot outside teaching
      stop: master/stop                 # hold in place, with the reason
      cycle: master/cycle               # the disk stops at a new angle before each cycle after the first
      gripper: "*/gripper"              # the teacher's trigger while teaching, the master while executing
      freedrive: demonstration/freedrive
    params: {rtf: 1.0, tick_hz: 125.0, seed: 0}
    restart: never                      # a dead robot is a failed run (the master stops on stale joint_states)
  depth_camera:
    type: depth_camera
    inputs: {state: sim_robot/state}
    params: {mode: "848x480", fps: 15.0, points_stride: 2}   # 15 Hz: hole estimate and tracker on 2 cores
    restart: on-failure
  master:
    type: master
    inputs:
      command: operator/command         # pbd demo / pbd run publish pbd.TaskCommand here
    params:
      skill_file: recordings/kinesthetic/skill.json   # written when taught; `pbd run` loads it
      # Z alignment in the estimated hole plane (m, s): a +-3 mm search with a 0.6 mm light press (1.2 mm and
      # more trip the sim's 30 N contact stop); then release and verify the released sample (release_first)
      z_amplitude: 0.003
      z_press_depth: 0.0006
      z_descent_s: 2.0
      z_pattern_s: 6.0
      release_first: true
      released_min_depth: 0.003         # a released sample this far below the disk top is in the hole
      # object model used for the insertion check (m): 29.5 mm samples in 30.2 mm holes
      sample_radius: 0.01475
      hole_radius: 0.0151
      sample_height: 0.03
      lateral_margin: 0.0005            # tracker accuracy added to the 0.35 mm clearance
      # supervision, sim time (s)
      camera_timeout_s: 1.0
      tracker_timeout_s: 1.0
      replan_timeout_s: 0.5
    restart: never                      # the master is the supervisor: if it dies the run has failed
  # --- MISSING on this branch (see the header) ---
  # demonstration:
  #   type: demonstration               # kinesthetic teacher (demo branch)
  #   inputs: {enable: master/enable, joint_states: sim_robot/joint_states, gripper_state: sim_robot/gripper_state}
  #   params: {method: kinesthetic, subject: s1, seed: 0}
  # hole_estimator:
  #   type: hole_estimator
  #   inputs: {points: depth_camera/points, enable: master/enable}
  #   params: {crop_side: 0.08}         # l of Algorithm 1 (m)
  # tracker:
  #   type: tracker
  #   inputs: {points: depth_camera/points, gripper_state: sim_robot/gripper_state, enable: master/enable}
  # global_planner:
  #   type: global_planner
  #   inputs: {request: master/plan_request}
  # local_replanner:
  #   type: local_replanner
  #   inputs: {request: master/replan_request}
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params: {mode: save}     # the cell's meshes (from the cell: section), posed by sim_robot/state
    required: false
