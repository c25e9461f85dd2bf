# yaml-language-server: $schema=pipeline.schema.json
# Pendant teaching: a synthetic operator jogs the UR5's TCP one Cartesian axis at a time with the pendant's speeds
# and incremental steps (teacher), closing and opening the gripper from the pendant; demo_recorder publishes the
# one pbd.Demonstration when the sample has been released, and the recorder writes it to the MCAP.
#   pbd launch pipelines/teach_pendant.yaml --duration 200 --rerun save
# The sim runs with rtf 0: afap_step_s of sim time per tick, tick_hz ticks a second (here 2x real time when the
# machine keeps up).
# The head of the polishing machine is raised (head_clearance 0.20 m, motor radius 0.03 m): with the default head
# no hole can be reached with the tool vertical (nodes/demonstration/teaching.py, teach_cell_params).
name: teach_pendant
cell:
  name: teach
  seed: 0
  overrides: {}   # the default cell
router: {port: 0}
nodes:
  sim_robot:
    type: sim_robot
    params: {rtf: 0.0, afap_step_s: 0.004, tick_hz: 500.0, seed: 0, truth_hz: 10.0}
    inputs: {jog: teacher/jog, gripper: teacher/gripper}
    restart: on-failure
  teacher:
    type: teacher
    inputs: {joint_states: sim_robot/joint_states}
    params: {method: pendant, subject: s2_fast, seed: 2, sample: 4, start_enabled: true}
    restart: on-failure
  demo_recorder:
    type: demo_recorder
    inputs: {joint_states: sim_robot/joint_states, gripper: teacher/gripper}
    params: {method: pendant, subject: s2_fast, sample: 4}
    restart: on-failure
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params: {mode: save}
    required: false
