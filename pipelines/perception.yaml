# yaml-language-server: $schema=pipeline.schema.json
# The cell with its perception: sim_robot -> depth_camera -> hole_estimator, tracker, obstacle_map; recorded.
#   pbd launch pipelines/perception.yaml --duration 10
# The hole estimator waits for a demonstrated target (input `target`, the master's once it exists); the tracker
# tracks whatever sample the gripper holds. The camera runs at 424x240: at 848x480 its Min-Z (195 mm) hides a
# held sample entirely (it is 90-130 mm from the lens).
name: perception
cell:
  name: perception
  seed: 0
router: {port: 0}
nodes:
  sim_robot:
    type: sim_robot
    params: {rtf: 1.0, tick_hz: 125.0, seed: 0}
    restart: on-failure
    max_restarts: 2
  depth_camera:
    type: depth_camera
    inputs: {state: sim_robot/state}
    params: {mode: "424x240", fps: 30.0, points_stride: 1}
    restart: on-failure
  hole_estimator:
    type: hole_estimator
    inputs: {points: depth_camera/points, pose: depth_camera/pose, gripper: sim_robot/gripper_state, target: ""}
    restart: on-failure
  tracker:
    type: tracker
    inputs: {points: depth_camera/points, camera_info: depth_camera/camera_info, gripper: sim_robot/gripper_state}
    restart: on-failure
  obstacle_map:
    type: obstacle_map
    inputs: {points: depth_camera/points, pose: depth_camera/pose, gripper: sim_robot/gripper_state, clear: ""}
    restart: on-failure
  recorder:
    type: recorder
    restart: on-failure
