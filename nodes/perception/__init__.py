"""Perception for pbd (paper, section IV.B): pure, importable algorithms; the node shells are
``nodes/hole_estimator.py``, ``nodes/tracker.py`` and ``nodes/obstacle_map.py``.

* `gripper_filter`: the distance-limit filter that removes the gripper, fingers and held sample from a camera
  cloud (`GripperFilter(cell).mask(points_optical, opening, T_tcp_object=None)`; `.occluders(opening)`: the hulls
  of what of it can hide the scene).
* `hole`: Algorithm 1 step by step (`transform_cloud`, `crop_cube`, `segment_plane`, `project_inliers`,
  `concave_hull` and its fast paths `raster_regions` + `raster_contour` (default) or `traced_contour`,
  `object_projected_area`, `area_ratio`,
  `select_candidate`), the circle refinement (`fit_circle`, `HoleEstimator.refine_centre` with the D435's edge
  filter modelled: `edge_offsets`, `fit_circle_offsets`), what hides the disk (`shadow_on_plane` of the
  gripper's `occluders`, `outside_footprint` of the image, `HoleEstimator.occluded_candidate`),
  `HoleEstimator(object_points).estimate(points, T_base_target, T_base_points, camera_position, occluders,
  viewpoints, intrinsics) -> HoleResult` (reason and detail when not found), and `HoleFusion` over successive
  views; `box_precut` (a cheap superset cut of a cloud to a box of another frame, before transforming it).
* `tracker`: `InHandTracker(cell, model_points, model_normals).update(points_optical, opening) -> TrackResult`
  (FPFH + RANSAC, then point-to-plane ICP; pose in tcp), `cylinder_model`.
* `occupancy`: `OccupancyMap` (sparse voxels merged over views; centres for the planners).
* `convert`: results as `pbd.HoleEstimate/2`, `pbd.ObjectPose/2`, `pbd.OccupancyGrid/1`.
* `camera_frames`: pairs the camera's ``points`` and ``pose`` by stamp.
* `scenes` (sim side, reads truth: benchmarks and tests only; `tool_vertical_q`: the master's observation poses)
  and `bench` (`bench_hole` with the master's viewpoint classes, `bench_track`).
"""
