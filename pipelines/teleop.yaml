# yaml-language-server: $schema=pipeline.schema.json
# Peg-in-hole by teleoperation: the whole cell, taught once through the data glove in the pipeline, optimised,
# then executed every cycle with the carrier disk at a new angle. The same nodes and master parameters as
# kinesthetic.yaml and pendant.yaml; the teacher is replaced by the glove and fusion IK.
#   pbd launch pipelines/teleop.yaml               # then send pbd.TaskCommand on pbd/teleop/<you>/command:
#                                                  # teach (method teleoperation, auto: optimise + execute after
#                                                  # it), optimise, execute / run (cycles, skill)
# Teaching (the master's teach phase): master --enable(node glove, mode teleoperation)--> glove, fusion_ik (it
#   follows the glove's switch: when the master switches the glove off, the glove's silence stops nothing)
#   glove --imu (Cobra, 120 Hz), liberty (Liberty, 240 Hz)--> fusion_ik (Eq. 1-3 + the IV.A mapping)
#   fusion_ik --servo, gripper--> sim_robot (servo mode); fusion_ik --stop--> sim_robot when the glove goes stale
#   sim_robot --joint_states--> demo_recorder --demonstration--> master (then enable off: the glove stops)
#   sim_robot --state--> glove: the operator's eyes (they correct by hand near the grasp and over the hole)
# Then, as pipelines/kinesthetic.yaml:
#   master --plan_request--> global_planner --result--> master (the skill: segmented, non-functional parts re-planned)
#   master --trajectory, gripper, stop, cycle--> sim_robot --state--> depth_camera --points, pose--> hole_estimator,
#   tracker, obstacle_map;  master --plan (the skill's plan), trajectory--> local_replanner <--hole-- hole_estimator
#   local_replanner --trajectory (spliced tail), result--> master --trajectory (relayed)--> sim_robot
#   master --enable--> depth_camera, hole_estimator, tracker: on only from the transport's end to the end of the Z
#   master --hole_target--> hole_estimator (the taught hole: where Algorithm 1 crops)
# The robot takes commands from two nodes: fusion_ik's servo stream while teaching, the master's trajectories
# after it; stop and gripper come from either (key wildcards).
# Pacing: the sim never outruns the glove, fusion IK, the camera and the perception nodes (DESIGN rule 10); rtf 1
# is an upper bound (a loaded machine runs slower, never differently).
name: teleop
cell:
  name: teleop
  seed: 0                       # disk angle of the demonstration; every cycle then asks the sim for a new one
  overrides: {}                 # the default cell: every hole is reachable with the tool vertical (tests/test_sim_reach.py)
router: {port: 0}
paced:
  nodes: [depth_camera, hole_estimator, tracker, glove, fusion_ik]
  clock: sim_robot
  timeout_s: 10.0               # s of wall time a paced node may hold the sim back before it is dropped (degraded)
nodes:
  sim_robot:
    type: sim_robot
    inputs:
      trajectory: master/trajectory       # the master alone moves the robot (it relays the replanner's tail)
      stop: pbd/teleop/*/stop             # hold in place, with the reason: master/stop and fusion_ik/stop
      cycle: master/cycle                 # a new disk angle at each cycle's start
      gripper: pbd/teleop/*/gripper       # fusion_ik's pinch while teaching, the master's after
      servo: fusion_ik/servo              # the teleoperation mapping's joint targets (teaching)
      jog: ""
      freedrive: ""
    # 4 ms of sim time a tick; seed: the cycles' disk angles (not the cell's seed: its first would be the taught one); reload_tray: each cycle's sample on the tray again
    params: {rtf: 1.0, tick_hz: 250.0, seed: 1, reload_tray: true}
    restart: never                        # a dead robot is a failed run (the master stops on stale joint_states)
  glove:
    type: glove                           # a synthetic operator wearing the glove: s1_steady
    inputs: {clock: sim_robot/clock, enable: master/enable, scene: sim_robot/state}
    # start_s after the master's enable; waits for it (start_enabled false)
    params: {subject: s1_steady, seed: 1, start_s: 0.5, start_enabled: false}
    restart: on-failure
  fusion_ik:
    type: fusion_ik
    inputs: {imu: glove/imu, liberty: glove/liberty, joint_states: sim_robot/joint_states, enable: master/enable}
    params:
      follow: glove                       # the master's switch of the glove: on, the hand drives the robot and a
      start_enabled: false                # stale stream stops it; off (teaching over), the master commands it
      w_x: 0.97                           # Eq. (2) weights, summing to one
      w_r: 0.02
      w_s: 0.01
      stale_s: 0.1                        # s of sim time without a hand frame: stop the robot
      smoothing_hz: 2.0                   # Hz, low-pass of the hand pose (tremor, tracker noise)
    restart: on-failure
  demo_recorder:
    type: demo_recorder
    inputs: {joint_states: sim_robot/joint_states, gripper: fusion_ik/gripper, enable: master/enable}
    params: {method: teleoperation, subject: s1_steady, sample: 4, follow: glove, start_enabled: false,
             end_after_s: 2.5}            # s of sim time after the release (the operator's retreat): published
    restart: on-failure
  depth_camera:
    type: depth_camera
    inputs: {state: sim_robot/state, enable: master/enable}
    # 424x240: at 848x480 the D435's Min-Z (195 mm) hides the held sample; 15 Hz (sim time) keeps it on 2 cores
    params: {mode: "424x240", fps: 15.0, points_stride: 1, start_enabled: false}
    restart: on-failure
  hole_estimator:
    type: hole_estimator
    inputs: {points: depth_camera/points, pose: depth_camera/pose, gripper: sim_robot/gripper_state,
             target: master/hole_target, enable: master/enable}
    params:
      # crop: the default 0.13 m slab (crop_side x crop_side x crop_height) holds the hole a disk turn brought
      # (<= 41 mm from the taught one, half the 60 deg pitch on the 80 mm ring)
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
      # functional parts, kept as demonstrated: the TCP within *_radius (m) of the grasp / the release pose (a
      # sphere: *_height 0), or with *_height > 0 within *_radius of its vertical axis up to *_height above it.
      # The cylinder 0.005 / 0.05 (grasp), 0.005 / 0.025 (target) re-plans the operators' hover and corrections
      # over the hole: kinesthetic 23 %, teleoperation 35 % shorter in teaching + optimisation, but its transport
      # ends over the hole and the executed skill then fails (wrist vs machine head in align / verify, or the
      # sample released beside the hole; 0 of 3 trials): not used until the master's legs cope with it
      grasp_radius: 0.06
      grasp_height: 0.0
      target_radius: 0.06
      target_height: 0.0
    restart: on-failure
  local_replanner:
    type: local_replanner
    inputs: {plan: master/plan, trajectory: master/trajectory, hole: hole_estimator/hole}
    params:
      lookahead_s: 1.0                    # s of sim time: the tail starts this long after the observation, inside
                                          # the master's dwell at the observation pose (observe_dwell_s)
      replan_threshold: 0.002             # m: splice again when the goal moves more than this
    restart: on-failure
  master:
    type: master
    inputs:
      command: pbd/teleop/*/command       # whoever commands from outside the pipeline (pbd demo / pbd run)
      demonstration: demo_recorder/demonstration
    params:
      demo_node: glove                    # the node the master enables to teach (mode: the method)
      skill_file: ""                      # a skill file to load at start and to write when taught ('' = neither)
      start_lead_s: 0.2                   # s of sim time between sending a trajectory and its start (the master
                                          # is not paced: its messages reach the sim a little later)
      grasp_dwell_s: 1.0                  # s at rest at the grasp while the gripper closes
      # the hole seen from an observation pose after the transport (the sample over the hole hides it): the
      # tool vertical, the taught hole at observe_row of the image height, observe_distance away (m)
      observe: true
      camera_mode: "424x240"
      observe_distance: 0.22              # m, camera to the taught hole (Min-Z at 424x240: 0.105 m)
      observe_row: 0.3                    # 1, from the top of the image
      observe_dwell_s: 1.5                # s of rest there while the hole estimator fuses views
      observe_speed: 1.0                  # rad/s, peak joint speed of the moves there and back
      hole_wait_s: 3.0                    # s after the trajectory's end without a found estimate and its spliced
                                          # tail: stop, never guess the hole
      approach_speed: 0.03                # m/s, the straight approach from the tail's end to above the hole
      # Z alignment in the estimated hole plane (m, s): a +-3 mm search with a 0.6 mm light press (1.2 mm and
      # more trip the sim's 30 N contact stop); then release and verify the released sample (release_first)
      z_amplitude: 0.003
      z_press_depth: 0.0006
      z_descent_s: 2.0
      z_pattern_s: 6.0
      release_first: true
      release_after_descent: true         # release in the hole's mouth after the descent at the estimated centre
                                          # (the sim's firm grip keeps a held sample from dropping in; the strokes
                                          # rub it on the disk top past the 30 N contact stop)
      verify_lift: 0.05                   # m: after the release the open gripper rises, then the camera's points
                                          # verify the released sample (top face lower than on the disk, within
                                          # the hole's edges; the tracker follows only a held sample)
      # object model of the insertion check (m): 29.5 mm samples in 30.2 mm holes (sample_height: when the cell
      # does not describe the held sample's)
      sample_radius: 0.01475
      hole_radius: 0.0151
      sample_height: 0.03
      lateral_margin: 0.0005              # m, tracker accuracy added to the 0.35 mm clearance
      # supervision, sim time (s): the camera and perception are paced, so their gaps are sim-time gaps
      camera_timeout_s: 1.0
      tracker_timeout_s: 1.0
      hole_timeout_s: 1.5
      replan_timeout_s: 0.5
      plan_timeout_s: 60.0                # s of sim time (<= wall time at rtf <= 1) for the global planner
      teach_timeout_s: 600.0              # s of sim time for the demonstration (the pendant is slow: ~90 s)
    restart: never                        # the master is the supervisor: if it dies the run has failed
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params: {mode: save}
    required: false
