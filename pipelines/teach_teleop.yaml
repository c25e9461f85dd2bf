# yaml-language-server: $schema=pipeline.schema.json
# Teleoperated teaching: a synthetic operator wears the data glove (Cobra IMUs + Liberty tracker, emulated in sim
# time); fusion_ik corrects the IMU hand with the fingertip sensors (Eq. 1-3) and maps the hand onto the UR5
# (relative translation, absolute rotation, pinch -> gripper) as servo targets; a stale glove stream stops the robot.
# demo_recorder publishes the one pbd.Demonstration (from fusion_ik's gripper commands and the robot's joints) when
# the sample has been released; the recorder writes it to the MCAP.
# The glove starts at once (start_enabled); it sees the scene (sim_robot/state) as the operator's eyes do.
# The full task (teach, optimise, execute) is pipelines/teleop.yaml.
#   pbd launch pipelines/teach_teleop.yaml --duration 90 --rerun save
name: teach_teleop
cell:
  name: teleop
  seed: 0
router: {port: 0}
# Pacing (DESIGN rule 10): the sim never outruns the glove and fusion IK. Unpaced, a loaded machine let the sim run
# ahead of the glove (its start-up builds the operator's motion for seconds): its frames then reached fusion_ik
# already older than stale_s against the robot's clock, and the mapping never drove the robot.
paced:
  nodes: [glove, fusion_ik]
  clock: sim_robot
  timeout_s: 10.0               # s of wall time a paced node may hold the sim back before it is dropped (degraded)
nodes:
  sim_robot:
    type: sim_robot
    params: {rtf: 1.0, tick_hz: 125.0, seed: 0}
    inputs: {servo: fusion_ik/servo, gripper: fusion_ik/gripper, stop: fusion_ik/stop}
    restart: on-failure
  glove:
    type: glove
    inputs: {clock: sim_robot/clock, scene: sim_robot/state, enable: ""}
    params: {subject: s1_steady, seed: 1, start_s: 0.5, start_enabled: true}
    restart: on-failure
  fusion_ik:
    type: fusion_ik
    inputs: {imu: glove/imu, liberty: glove/liberty, joint_states: sim_robot/joint_states}
    params: {w_x: 0.97, w_r: 0.02, w_s: 0.01, stale_s: 0.1}
    restart: on-failure
  demo_recorder:
    type: demo_recorder
    inputs: {joint_states: sim_robot/joint_states, gripper: fusion_ik/gripper}
    params: {method: teleoperation, subject: s1_steady, sample: 4}
    restart: on-failure
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params: {mode: save}
    required: false
