"""Fig. 5 local replanning: the ball, the splice (continuous position and velocity, accepted by the sim's
trajectory preemption), failures, the replan threshold; toppra timing under the limits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nodes.planning.demos import DemoGenerator
from nodes.planning.local import LocalParams, LocalReplanner, deformed_tail, goal_from_hole, splice
from nodes.planning.optimize import optimize_demonstration
from nodes.planning.plan import PlannerParams
from nodes.planning.scene import PlanningScene
from nodes.planning.timing import check_limits, time_parameterize, to_joint_trajectory
from sim.cell import build_cell
from sim.kinematics import make_T
from sim.robot import SimRobot


@pytest.fixture(scope="module")
def setup():
    cell = build_cell(seed=0)
    scene = PlanningScene(cell)
    demo = DemoGenerator(scene).generate(np.random.default_rng(0))
    opt = optimize_demonstration(scene, demo, PlannerParams(planner="rrtconnect"), seed=0)
    assert opt.success, opt.reason
    k = [i for i, s in enumerate(opt.segments) if s.kind == "transport"][0]
    scene.set_attachment(demo.opening_grasp, demo.held)
    running = opt.timed[k].hermite(0.0)
    q_goal_old = opt.parts[k][-1]
    T_goal_old = scene.kin.T_base_tcp(q_goal_old)
    X = scene.kin.T_base_tcp
    t_obs = float(running.t[int(np.argmax([np.linalg.norm(X(q)[:3, 3] - T_goal_old[:3, 3]) < 0.25
                                           for q in running.p]))])
    return cell, scene, demo, running, q_goal_old, T_goal_old, t_obs


def _goal(T_old, dx, dy):
    return make_T(T_old[:3, :3], T_old[:3, 3] + [dx, dy, 0.0])


def test_splice_is_continuous_and_the_sim_accepts_it(setup):
    cell, scene, demo, running, q_goal_old, T_goal_old, t_obs = setup
    lr = LocalReplanner(scene)
    res = lr.replan(running, t_obs, _goal(T_goal_old, 0.012, -0.008), q_goal_old, seed=0)
    assert res.success, res.reason
    assert res.info["searches"] == ["skipped: shifted running tail free"]  # the direct tail, no search
    # x_start_loc at least lookahead_s after x_observ, inside the running trajectory
    assert t_obs + LocalParams().lookahead_s <= res.t_start <= running.t[-1] - LocalParams().end_margin_s
    p_run, v_run, _ = running.evaluate(res.t_start)
    np.testing.assert_array_equal(res.tail.positions[0], p_run)
    np.testing.assert_allclose(res.tail.velocities[0], v_run, atol=1e-9)
    assert np.linalg.norm(v_run) > 0.05  # spliced at speed, not at rest
    c, r = res.ball  # Fig. 5's ball of this x_start_loc; the executed tail stays inside it
    np.testing.assert_allclose(c, (res.q_start_loc + res.q_goal) / 2)
    assert r == pytest.approx(np.linalg.norm(res.q_start_loc - res.q_goal))
    assert np.all(np.linalg.norm(scene.densify_trajectory(res.tail.hermite()) - c, axis=1) <= r * (1 + 1e-9))
    assert check_limits(res.tail, cell.joint_velocity_limit, cell.joint_acceleration_limit) == ""
    # it ends at the IK goal for the new TCP pose, at rest
    np.testing.assert_allclose(scene.kin.T_base_tcp(res.tail.positions[-1])[:3, 3], T_goal_old[:3, 3]
                               + [0.012, -0.008, 0], atol=1e-4)
    assert np.all(res.tail.velocities[-1] == 0)
    whole = splice(running, res)
    for dt in (-1e-4, 1e-4):  # position and velocity continuous across the seam
        a, va, _ = whole.evaluate(res.t_start + dt)
        b, vb, _ = running.evaluate(res.t_start + dt) if dt < 0 else whole.evaluate(res.t_start)[:3]
        assert np.max(np.abs(a - b)) < 5e-4 and np.max(np.abs(va - vb)) < 0.05
    # the sim's preemption: the running trajectory, then the tail at start_ns, through the sim's own checks
    robot = SimRobot(cell, seed=0)
    q0 = running.p[0]
    robot.set_trajectory([0.0, 3.0], [robot.q(), q0])  # to the start, at rest
    robot.step(int(3.2 / robot.dt))
    msg = to_joint_trajectory(type(res.tail)(running.t - running.t[0], running.p, running.v), cell.arm_joint_names)
    robot.set_trajectory(msg.times, msg.positions, msg.velocities)
    t0 = robot.time
    robot.step(int(round(t_obs / robot.dt)))
    tail = to_joint_trajectory(res.tail, cell.arm_joint_names, start_ns=int((t0 + res.t_start) * 1e9))
    robot.set_trajectory(tail.times, tail.positions, tail.velocities, start_time=tail.start_ns * 1e-9)
    ref, _ = robot.reference(t0 + res.t_start + res.tail.duration + 0.01)
    np.testing.assert_allclose(ref, res.tail.positions[-1], atol=1e-9)


def test_the_ball_is_fig5s_and_the_local_search_stays_inside(setup):
    _, scene, _, running, q_goal_old, T_goal_old, t_obs = setup
    # no direct tails (they would go around the voxels below): the search's own straight-segment test first;
    # budgets in collision checks only (the voxel test is slow: a wall-clock cap would make this load-dependent)
    lp = LocalParams()
    lr = LocalReplanner(scene, LocalParams(deformed_tail=False, direct=(), connect_checks=600,
                                           rrtstar=dataclasses.replace(lp.rrtstar, time_budget_s=10.0),
                                           fallback=dataclasses.replace(lp.fallback, time_budget_s=10.0)))
    T_new = _goal(T_goal_old, 0.01, 0.01)
    res0 = lr.replan(running, t_obs, T_new, q_goal_old, seed=1)
    assert res0.success, res0.reason
    assert res0.info["searches"] == ["skipped: straight segment free"]
    # block the straight segment with an obstacle voxel next to its middle, clear of both ends: Fig. 5's search
    # must run
    q_loc, q_goal = res0.q_start_loc, res0.q_goal
    from scipy.spatial import cKDTree
    ends = np.vstack([scene.robot_points(q_loc), scene.robot_points(q_goal)])
    scene.set_obstacles(ends[:1], 0.01)
    tree, vox = cKDTree(ends), []
    # two voxels on the robot at each of 7 states about the segment's middle (one state alone may fall between
    # the states the motion check samples), clear of both ends
    for u in np.linspace(0.35, 0.65, 7):
        cand = scene.robot_points(q_loc + u * (q_goal - q_loc))
        d, _ = tree.query(cand)
        c = cand[d > scene._voxel_thr + 0.01]
        vox += list(c[1::max(1, len(c) // 2)][:2])
    assert len(vox)
    scene.set_obstacles(np.array(vox), 0.01)
    seen, searching = [], [False]
    orig_valid, orig_ball = scene.valid, lr._ball_plan

    def spy(q, check_limits=True):
        if searching[0]:
            seen.append(np.array(q))
        return orig_valid(q, check_limits)

    def ball_plan(*a, **k):
        searching[0] = True
        try:
            return orig_ball(*a, **k)
        finally:
            searching[0] = False

    scene.valid, lr._ball_plan = spy, ball_plan
    try:
        res = lr.replan(running, t_obs, T_new, q_goal_old, seed=1)
    finally:
        del scene.valid
        scene.set_obstacles(None)
    c, r = res.ball
    np.testing.assert_allclose(c, (res.q_start_loc + res.q_goal) / 2)  # O = (x_start_loc + x_goal_final) / 2
    assert r == pytest.approx(np.linalg.norm(res.q_start_loc - res.q_goal))  # r = ||x_start_loc - x_goal_final||
    # the straight segment x_start_loc -> goal blocked: Fig. 5's search ran (a later, shorter connection may be straight)
    assert res.info["searches"] and not res.info["searches"][0].startswith("skipped")
    assert "global fallback" not in res.info["searches"]
    S = np.array(seen)
    assert len(S) > 20
    big = max(rb for _, rb in res.info["balls"])  # Fig. 5's ball, or a widening of it (same centre)
    assert all(np.array_equal(cb, c) for cb, _ in res.info["balls"][:1])
    assert np.all(np.linalg.norm(S - c, axis=1) <= big * (1 + 1e-9))  # no state outside the ball was checked
    assert res.success, res.reason


def test_unreachable_and_colliding_goals_fail_clearly(setup):
    _, scene, _, running, q_goal_old, T_goal_old, t_obs = setup
    lr = LocalReplanner(scene)
    far = make_T(T_goal_old[:3, :3], [2.0, 0.0, 0.3])  # beyond the UR5's reach
    res = lr.replan(running, t_obs, far, q_goal_old)
    assert not res.success and "unreachable" in res.reason and res.tail is None
    low = make_T(T_goal_old[:3, :3], T_goal_old[:3, 3] - [0.0, 0.0, 0.2])  # the sample into the machine
    res = lr.replan(running, t_obs, low, q_goal_old)
    assert not res.success and ("invalid" in res.reason or "unreachable" in res.reason)


def test_replan_threshold(setup):
    _, scene, _, running, q_goal_old, T_goal_old, t_obs = setup
    lr = LocalReplanner(scene, LocalParams(replan_threshold=0.003))
    assert lr.needs_replan(T_goal_old)
    assert lr.replan(running, t_obs, _goal(T_goal_old, 0.005, 0.0), q_goal_old).success
    assert not lr.needs_replan(_goal(T_goal_old, 0.007, 0.0))
    assert lr.needs_replan(_goal(T_goal_old, 0.0085, 0.0))


def test_goal_from_hole_and_deformed_tail(setup):
    _, _, _, running, q_goal_old, T_goal_old, _ = setup
    T_h0 = make_T(np.eye(3), [0.5, -0.2, 0.2])
    T_h1 = make_T(np.eye(3), [0.51, -0.19, 0.2])
    T = goal_from_hole(T_h0, T_h1, T_goal_old)
    np.testing.assert_allclose(T[:3, 3] - T_goal_old[:3, 3], [0.01, 0.01, 0.0])
    np.testing.assert_array_equal(T[:3, :3], T_goal_old[:3, :3])
    t = float(running.t[len(running.t) // 2])
    q_new = q_goal_old + 0.01
    P = deformed_tail(running, t, q_new)
    np.testing.assert_array_equal(P[0], running.evaluate(t)[0])
    np.testing.assert_array_equal(P[-1], q_new)
    d0 = P[1] - P[0]
    v = running.evaluate(t)[1]
    assert np.dot(d0, v) / np.linalg.norm(d0) / np.linalg.norm(v) > 0.999  # leaves along the running direction


def test_toppra_respects_the_limits_and_the_start_velocity():
    cell = build_cell(seed=0)
    rng = np.random.default_rng(0)
    path = np.vstack([np.zeros(6), np.full(6, 0.6), np.full(6, 0.6) + rng.normal(0, 0.3, 6)])
    vmax, amax = cell.joint_velocity_limit, cell.joint_acceleration_limit
    tp = time_parameterize(path, vmax, amax)
    assert check_limits(tp, vmax, amax) == ""
    np.testing.assert_array_equal(tp.positions[0], path[0])
    np.testing.assert_array_equal(tp.positions[-1], path[-1])
    d = path[1] - path[0]
    v0 = 0.5 * d / np.linalg.norm(d)
    tp2 = time_parameterize(path, vmax, amax, v_start=v0)
    np.testing.assert_allclose(tp2.velocities[0], v0)
    assert check_limits(tp2, vmax, amax) == ""
    msg = to_joint_trajectory(tp2, cell.arm_joint_names, start_ns=5)
    assert msg.start_ns == 5 and msg.positions.shape == (len(tp2.times), 6)


def test_x_start_loc_stays_inside_the_running_trajectory(setup):
    """Seen near the end of the transport: x_start_loc is end_margin_s before the running trajectory's end (a
    splice exactly at its end would not be inside it, and the sim refuses a future start from a moving set
    point); seen later than that, a clear failure, no tail."""
    cell, scene, demo, running, q_goal_old, T_goal_old, t_obs = setup
    p = LocalParams()
    lr = LocalReplanner(scene)
    t_end = float(running.t[-1])
    late = t_end - p.end_margin_s - 0.5 * p.lookahead_s
    res = lr.replan(running, late, _goal(T_goal_old, 0.004, 0.0), q_goal_old, seed=0)
    assert res.t_start == pytest.approx(t_end - p.end_margin_s)
    assert res.t_start < t_end
    too_late = LocalReplanner(scene).replan(running, t_end - 0.5 * p.end_margin_s, _goal(T_goal_old, 0.004, 0.0),
                                            q_goal_old, seed=0)
    assert not too_late.success and "before the running trajectory ends" in too_late.reason


def test_shifted_tail_keeps_the_running_state_and_ends_on_the_new_goal(setup):
    cell, scene, _, running, q_goal_old, _, t_obs = setup
    from nodes.planning.local import shift_starts, shifted_tail
    q_new = q_goal_old + np.array([0.02, -0.01, 0.015, 0.0, 0.01, -0.02])
    vmax, amax = cell.joint_velocity_limit, cell.joint_acceleration_limit
    starts = shift_starts(running, t_obs, q_new, vmax, amax)
    assert starts == sorted(starts, reverse=True) and starts[-1] == t_obs and all(t >= t_obs for t in starts)
    T = running.t[-1] - starts[0]  # the first window: the bend adds at most a quarter of the limits
    d = np.abs(q_new - running.p[-1])
    assert np.all(1.875 * d / T <= 0.25 * vmax + 1e-12) and np.all(5.774 * d / T**2 <= 0.25 * amax * (1 + 1e-3))
    for t_b in starts:
        tail = shifted_tail(running, t_b, q_new, knot_dt=0.05)
        p0, v0, _ = running.evaluate(t_b)
        np.testing.assert_array_equal(tail.positions[0], p0)  # the splice: same position and velocity
        np.testing.assert_array_equal(tail.velocities[0], v0)
        np.testing.assert_array_equal(tail.positions[-1], q_new)
        assert np.all(tail.velocities[-1] == 0) and np.all(np.diff(tail.times) <= 0.05 + 1e-12)
        assert tail.times[0] == 0 and tail.times[-1] == pytest.approx(running.t[-1] - t_b)
        # half way the offset is half done (smootherstep(1/2) = 1/2), on top of the running trajectory
        h = tail.hermite(t_b)
        tm = (t_b + running.t[-1]) / 2
        np.testing.assert_allclose(h.evaluate(tm)[0], running.evaluate(tm)[0] + 0.5 * (q_new - running.p[-1]),
                                   atol=2e-3)
    assert check_limits(shifted_tail(running, starts[0], q_new), vmax, amax) == ""


def test_the_fine_recheck_follows_the_executed_curve(setup):
    """`densify_trajectory` samples the Hermite between the knots (what the sim runs), not their polyline: a
    curve that bulges between two knots is checked where it goes, and every key point moves less than the
    resolution between checked states."""
    _, scene, _, running, _, _, _ = setup
    from sim.motion import HermiteTrajectory
    q0, q1 = running.p[0], running.p[0] + 0.05
    bulge = HermiteTrajectory(np.array([0.0, 1.0]), np.vstack([q0, q1]), np.vstack([np.full(6, 1.0), np.full(6, -1.0)]))
    D = scene.densify_trajectory(bulge, 0.005)
    np.testing.assert_array_equal(D[0], q0)
    np.testing.assert_array_equal(D[-1], q1)
    assert np.max(D[:, 0]) > q1[0] + 0.05  # off the straight chord: the curve's overshoot is sampled
    np.testing.assert_allclose(D, bulge.sample(np.linspace(0, 1, len(D)))[0], atol=1e-12)
    moved = np.linalg.norm(np.diff([scene.key_points(q) for q in D], axis=0), axis=2).max()
    assert moved <= 0.005  # the resolution (the safety factor covers the uneven speed along a segment)


def test_within_limits_gives_the_verdict_of_check_limits():
    """`within_limits` (the lean test of the shifted tail) says what `check_limits` says, on random cubic Hermite
    tails near the limits, both ways."""
    from nodes.planning.local import within_limits
    from nodes.planning.timing import TimedPath
    rng = np.random.default_rng(0)
    vmax, amax = np.full(6, 3.0), np.full(6, 8.0)
    seen = set()
    for _ in range(400):
        k = int(rng.integers(2, 8))
        t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.02, 0.3, k - 1))])
        P = np.cumsum(rng.normal(0, 0.1, (k, 6)), axis=0)
        V = rng.normal(0, 1.0, (k, 6)) * rng.uniform(0.05, 1.5)
        tp = TimedPath(t, P, V)
        ok = within_limits(tp, vmax, amax)
        assert ok == (check_limits(tp, vmax, amax) == "")
        seen.add(ok)
    assert seen == {True, False}


def test_the_recheck_skips_only_the_splice_state_and_the_checked_goal(setup):
    """A tail's re-check leaves out its first state when it is the running trajectory's state at the splice and
    its last when it is the (already checked) goal, bit for bit; any other state is checked, so a colliding one
    inside the tail is found."""
    cell, scene, _, running, q_goal_old, _, _ = setup
    rng = np.random.default_rng(1)
    lo, hi = np.array(cell.joint_position_lower), np.array(cell.joint_position_upper)
    bad = next(q for q in rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi), (500, 6))
               if scene.in_limits(q) and not scene.valid(q))
    lr = LocalReplanner(scene)
    q0, q1 = running.p[0], q_goal_old
    D = np.vstack([q0, (q0 + q1) / 2, q1])
    c0 = scene.checks
    assert lr._check_states(D, q0, q1, "test") == (True, "", 1) and scene.checks - c0 == 1
    assert lr._check_states(D, q0 + 1e-12, q1, "test")[2] == 2  # not bit-identical: checked
    ok, why, n = lr._check_states(np.vstack([q0, bad, q1]), q0, q1, "test")
    assert not ok and n == 1 and "state 0 of 1 (test)" in why
    assert not lr._check_states(np.vstack([bad, q1]), q0, q1, "test")[0]
