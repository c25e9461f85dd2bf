# yaml-language-server: $schema=pipeline.schema.json
# The simulated cell: sim_robot (MuJoCo, real time) -> depth_camera (D435), recorded and mirrored to rerun.
#   pbd launch pipelines/cell.yaml --duration 10 --rerun save
# Both sim_robot and depth_camera build the cell from the same description; cell_seed must match.
name: cell
cell: cell
router: {port: 0}
nodes:
  sim_robot:
    type: sim_robot
    params: {rtf: 1.0, tick_hz: 125.0, cell_seed: 0, seed: 0}
    restart: on-failure
    max_restarts: 2
  depth_camera:
    type: depth_camera
    inputs: {state: sim_robot/state}
    params: {mode: "848x480", fps: 30.0, points_stride: 2, cell_seed: 0}
    restart: on-failure
  recorder:
    type: recorder
    restart: on-failure
  rerun:
    type: rerun_mirror
    params:
      mode: save
      scene: "sim.rerun_scene:log_scene"    # the cell's meshes, posed by sim_robot/state
      scene_args: '{"cell_seed": 0}'
    required: false
