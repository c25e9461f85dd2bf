# yaml-language-server: $schema=pipeline.schema.json
# The simulated cell: sim_robot (MuJoCo, real time) -> depth_camera (D435), recorded and mirrored to rerun.
#   pbd launch pipelines/cell.yaml --duration 10 --rerun save
# The cell: section is the one description of the cell; every node that needs the cell is built from it.
name: cell
cell:
  name: cell        # key prefix pbd/cell/...
  seed: 0           # disk stop angle, sample heights, tray jitter
  overrides: {}     # e.g. {machine: {...}} : fields of sim.cell.CellParams that differ from the defaults
router: {port: 0}
# sim_robot never outruns the camera: each frame due at sim time t is rendered before the sim moves past
# t + one tick; rtf is then an upper bound (a slow machine runs slower, never differently). See pbd/pacing.py.
paced:
  nodes: [depth_camera]
  timeout_s: 5.0    # a paced node silent this long (or without liveliness) is dropped: the run is degraded
nodes:
  sim_robot:
    type: sim_robot
    params: {rtf: 1.0, tick_hz: 125.0, seed: 0}
    restart: on-failure
    max_restarts: 2
  depth_camera:
    type: depth_camera
    inputs: {state: sim_robot/state}
    params: {mode: "848x480", fps: 30.0, points_stride: 2}
    restart: on-failure
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params: {mode: save}     # the cell's meshes (from the cell: section), posed by sim_robot/state
    required: false
