# yaml-language-server: $schema=pipeline.schema.json
# Kinesthetic teaching: the UR5 in free-drive, pushed along a synthetic operator's intended path by the hand's
# spring-damper wrench at the flange (teacher), the gripper on the external trigger; demo_recorder publishes the
# one pbd.Demonstration when the sample has been released, and the recorder writes it to the MCAP.
#   pbd launch pipelines/teach_kinesthetic.yaml --duration 60 --rerun save
# The sim runs with rtf 0: afap_step_s of sim time per tick, tick_hz ticks a second (here 2x real time when the
# machine keeps up; the teacher answers each joint_states sample, so its wrench lags the sim by about a tick).
# The head of the polishing machine is raised (head_clearance 0.20 m, motor radius 0.03 m): with the default head
# no hole can be reached with the tool vertical (nodes/demonstration/teaching.py, teach_cell_params).
name: teach_kinesthetic
cell:
  name: teach
  seed: 0
  overrides: {}   # the default cell
router: {port: 0}
nodes:
  sim_robot:
    type: sim_robot
    params: {rtf: 0.0, afap_step_s: 0.004, tick_hz: 500.0, seed: 0, truth_hz: 10.0}
    inputs: {freedrive: teacher/freedrive, gripper: teacher/gripper}
    restart: on-failure
  teacher:
    type: teacher
    inputs: {joint_states: sim_robot/joint_states}
    params: {method: kinesthetic, subject: s2_fast, seed: 2, sample: 4, start_enabled: true}
    restart: on-failure
  demo_recorder:
    type: demo_recorder
    inputs: {joint_states: sim_robot/joint_states, gripper: teacher/gripper}
    params: {method: kinesthetic, subject: s2_fast, sample: 4}
    restart: on-failure
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params: {mode: save}
    required: false
