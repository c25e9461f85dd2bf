"""Planning: demonstration segmentation, RRT* optimisation of the non-functional parts (paper IV.C, Algorithm 2),
ball-restricted local replanning (Fig. 5) and time parameterisation (toppra). Pure logic: no bus, no wall clock
(except measuring planning time for reported figures, and the wall-clock cap that keeps a search from hanging).

Modules (each names its units and frames):

* `scene`: `PlanningScene(cell)` — what every planner checks: the cell through `sim.collision.CollisionModel`
  (same model, scene and contact rule), an optional voxel obstacle map (`set_obstacles(centres (N, 3) m,
  voxel_size m)`), the gripper opening and held sample (`set_attachment(opening, HeldObject)`); `valid(q)`,
  `valid_batch(Q)` (exact, one `CollisionModel.in_collision_batch` call), `check_path(path)` (fine re-check of a
  polyline, exact, batched), `check_trajectory(HermiteTrajectory)` (the same along the executed curve,
  `densify_trajectory`), `check_states(Q)`, `densify`, `tcp_length(path)` (Table I's measure, m). Uses only
  `sim.collision`'s public API.
* `fastcheck`: `FastChecker(collision_model).check(Q, clearance) -> FastResult(cell_free, voxel_free)`: a
  conservative sphere filter (batched FK, sphere covers, environment distance grid, joint-space distance tables);
  optional in `PlanningScene` (``SceneParams.fast_filter``, off by default: see its docstring for why).
* `segment`: `Demonstration`, `SegmentParams`, `segment_demonstration(demo, tcp_positions) -> [Segment]`,
  `assemble(q, segments, replacement)`.
* `plan`: `PlannerParams` (planner in `PLANNERS`: rrtstar, rrtconnect, informed_rrtstar, bitstar, aorrtc),
  `plan_between(scene, q_start, q_goal, params, seed) -> PlanResult`, `JointSpaceProblem` (optionally restricted
  to a ball).
* `tcp_shortcut`: `tcp_shortcut(scene, path, rng) -> (path, info)`: straight TCP lines where valid and shorter.
* `optimize`: `optimize_demonstration(scene, demo, planner_params, seed=...) -> OptimizedDemonstration`.
* `timing`: `time_parameterize(path, vmax, amax, TimingParams, v_start=None) -> TimedPath`,
  `to_joint_trajectory(timed, joint_names, start_ns)`, `check_limits` (the sim's own check).
* `local`: `LocalReplanner(scene).replan(running HermiteTrajectory, t_observ, T_goal_tcp, q_goal_old, seed) ->
  LocalResult` (direct tails first: `shifted_tail`, `shift_starts`; then Fig. 5's ball search), `splice`,
  `goal_from_hole`, `deformed_tail`.
* `demos`: `DemoGenerator(scene).generate(rng)`: synthetic sub-optimal demonstrations in the cell.
* `bench`: `bench_plan(demos, seed) -> dict`, `bench_replan(trials, seed) -> dict`,
  `bench_fastcheck(samples, seed) -> dict` (the filter against the exact model: missed collisions, false positives).
"""
