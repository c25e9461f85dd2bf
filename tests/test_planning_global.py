"""Global planning (Algorithm 2 through OMPL) against the cell's MuJoCo collision model and in the sim."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.planning.demos import DemoGenerator
from nodes.planning.plan import PLANNERS, JointSpaceProblem, PlannerParams, plan_between
from nodes.planning.scene import PlanningScene
from nodes.planning.segment import segment_demonstration
from nodes.planning.timing import check_limits, time_parameterize, to_joint_trajectory
from sim.cell import build_cell
from sim.collision import CollisionModel
from sim.robot import SimRobot


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


@pytest.fixture(scope="module")
def scene(cell):
    return PlanningScene(cell)


@pytest.fixture(scope="module")
def demo(scene):
    return DemoGenerator(scene).generate(np.random.default_rng(0))


@pytest.fixture(scope="module")
def parts(scene, demo):
    segs = segment_demonstration(demo, scene.tcp_positions(demo.q))
    return {s.kind: s for s in segs}


def _mujoco_free(cell, path, opening, held, resolution=0.002):
    """Independent check: the cell's own CollisionModel on the path densified to ``resolution`` [m]."""
    sc = PlanningScene(cell)
    D = sc.densify(path, resolution)
    return not np.any(CollisionModel(cell).in_collision_batch(D, opening, held)), D


def test_fast_check_agrees_with_the_collision_model(cell, scene, demo):
    rng = np.random.default_rng(1)
    cm = CollisionModel(cell)
    Q = demo.q[rng.integers(0, len(demo.q), 300)] + rng.normal(0, 0.15, (300, 6))
    for opening, held in ((demo.opening_free, None), (demo.opening_grasp, demo.held)):
        scene.set_attachment(opening, held)
        ours = np.array([scene.valid(q) for q in Q])
        ref = ~cm.in_collision_batch(Q, opening, held) & np.all((Q >= cell.joint_position_lower)
                                                                & (Q <= cell.joint_position_upper), axis=1)
        assert 0.3 < ref.mean() < 1.0  # both kinds of configurations are in the sample
        np.testing.assert_array_equal(ours, ref)


@pytest.mark.parametrize("planner", PLANNERS)
def test_planned_transport_is_collision_free_in_mujoco_and_continuous(cell, scene, demo, parts, planner):
    s = parts["transport"]
    scene.set_attachment(demo.opening_grasp, demo.held)
    seg = demo.q[s.start:s.end + 1]
    res = plan_between(scene, seg[0], seg[-1], PlannerParams(planner=planner, check_budget=1500), seed=2,
                       extra_states=seg)
    assert res.success, res.reason
    assert np.array_equal(res.path[0], seg[0]) and np.array_equal(res.path[-1], seg[-1])
    free, D = _mujoco_free(cell, res.path, demo.opening_grasp, demo.held)
    assert free
    # continuous: fine steps only (joints, and the arm's points by at most the resolution's 2 mm)
    assert np.max(np.abs(np.diff(D, axis=0))) < 0.05
    K = np.array([scene.key_points(q) for q in D])
    assert np.max(np.linalg.norm(np.diff(K, axis=0), axis=2)) <= 0.002 + 1e-9
    assert res.tcp_length < scene.tcp_length(seg)


def test_a_time_parameterised_plan_runs_in_the_sim_without_a_stop(cell, scene, demo, parts):
    s = parts["reach"]
    scene.set_attachment(demo.opening_free, None)
    seg = demo.q[s.start:s.end + 1]
    res = plan_between(scene, seg[0], seg[-1], PlannerParams(planner="rrtconnect"), seed=0, extra_states=seg)
    assert res.success, res.reason
    tp = time_parameterize(res.path, cell.joint_velocity_limit, cell.joint_acceleration_limit)
    assert check_limits(tp, cell.joint_velocity_limit, cell.joint_acceleration_limit) == ""
    msg = to_joint_trajectory(tp, cell.arm_joint_names)
    robot = SimRobot(cell, seed=0)
    robot.gripper(demo.opening_free)
    robot.step(50)
    robot.set_trajectory(msg.times, msg.positions, msg.velocities)  # the sim's own limit checks
    worst = 0.0
    while robot.status().mode == "trajectory":
        robot.step(10)
        worst = max(worst, float(np.max(np.abs(robot.q() - robot.reference()[0]))))
    robot.step(100)
    assert not robot.status().stopped, robot.status().reason
    assert np.max(np.abs(robot.q() - seg[-1])) < 2e-3
    assert worst < 0.02


def test_same_seed_same_path(scene, demo, parts):
    s = parts["reach"]
    scene.set_attachment(demo.opening_free, None)
    seg = demo.q[s.start:s.end + 1]
    p = PlannerParams(planner="rrtstar", check_budget=600, time_budget_s=60.0, simplify=False)
    a = plan_between(scene, seg[0], seg[-1], p, seed=5, extra_states=seg)
    b = plan_between(scene, seg[0], seg[-1], p, seed=5, extra_states=seg)
    assert a.success and b.success
    np.testing.assert_array_equal(a.path, b.path)


def test_invalid_and_unreachable_goals_fail_clearly(scene, demo, parts):
    s = parts["reach"]
    scene.set_attachment(demo.opening_free, None)
    q0 = demo.q[s.start]
    into_table = q0.copy()
    into_table[1] += 1.2  # shoulder down through the table
    r = plan_between(scene, q0, into_table, PlannerParams(planner="rrtstar"), seed=0)
    assert not r.success and "goal state invalid" in r.reason and "collision" in r.reason
    beyond = q0.copy()
    beyond[2] = 4.0  # elbow beyond its limit
    r = plan_between(scene, q0, beyond, PlannerParams(planner="rrtconnect"), seed=0)
    assert not r.success and "joint limits" in r.reason
    # a valid goal caged by obstacles, but for the arm's own silhouette there (a tunnel without slack): the
    # budget ends the search, with the reason
    goal = demo.q[s.end]
    Tg = scene.kin.T_base_tcp(goal)[:3, 3]
    g = np.arange(-0.2, 0.2001, 0.02)
    shell = np.array([(x, y, z) for x in g for y in g for z in g if max(abs(x), abs(y), abs(z)) > 0.17]) + Tg
    scene.set_obstacles(shell, 0.02)
    from scipy.spatial import cKDTree
    d, _ = cKDTree(scene.robot_points(goal)).query(shell)
    shell = shell[d > scene._voxel_thr + 1e-3]
    scene.set_obstacles(shell, 0.02)
    try:
        assert scene.valid(goal)
        r = plan_between(scene, q0, goal, PlannerParams(planner="rrtconnect", check_budget=400), seed=0)
        assert not r.success and "no path within the budget" in r.reason and r.checks <= 450
    finally:
        scene.set_obstacles(None)


def test_the_obstacle_map_is_avoided(cell, scene, demo, parts):
    s = parts["reach"]
    scene.set_attachment(demo.opening_free, None)
    seg = demo.q[s.start:s.end + 1]
    straight = np.linspace(seg[0], seg[-1], 40)
    mid = scene.tcp_positions(straight[18:22]).mean(0)
    g = np.arange(-0.06, 0.0601, 0.02)
    blob = np.array([(x, y, z) for x in g for y in g for z in g]) + mid
    scene.set_obstacles(blob, 0.02)
    from scipy.spatial import cKDTree
    for q in (seg[0], seg[-1]):  # keep the end states free
        d, _ = cKDTree(scene.robot_points(q)).query(blob)
        blob = blob[d > scene._voxel_thr + 1e-3]
    scene.set_obstacles(blob, 0.02)
    try:
        assert scene.first_invalid(straight) >= 0
        r = plan_between(scene, seg[0], seg[-1], PlannerParams(planner="rrtconnect", check_budget=3000), seed=0,
                         extra_states=seg)
        assert r.success, r.reason
        D = scene.densify(r.path)
        assert scene.first_invalid(D) < 0
        P = scene.tcp_positions(D)
        assert np.min(np.linalg.norm(P[:, None] - blob[None], axis=2)) > 0.01 + 0.01 * np.sqrt(3)
    finally:
        scene.set_obstacles(None)


def test_the_ball_problem_never_checks_outside_its_ball(scene, demo, parts):
    """JointSpaceProblem with a ball: every state handed to the collision checker lies in the ball."""
    s = parts["reach"]
    scene.set_attachment(demo.opening_free, None)
    a, b = demo.q[s.start], demo.q[s.end]
    c, r = (a + b) / 2, float(np.linalg.norm(a - b))
    seen = []
    orig = scene.valid

    def spy(q, check_limits=True):
        seen.append(np.array(q))
        return orig(q, check_limits)

    scene.valid = spy
    try:
        prob = JointSpaceProblem(scene, a, b, PlannerParams(planner="rrtstar", check_budget=400, weights=(1.0,) * 6,
                                                            range=0.0, stop_ratio=-1.0), ball=(c, r))
        prob.solve(simplify=False)
    finally:
        del scene.valid
    S = np.array(seen)
    assert len(S) > 300 and prob.outside_ball > 0  # it did propose states outside; none was checked
    assert np.all(np.linalg.norm(S - c, axis=1) <= r * (1 + 1e-9))


# ---------------------------------------------------------------- functional parts: the fitted timing path

def test_rdp_keeps_the_corners_and_drops_points_within_tolerance():
    from nodes.planning.timing import polyline_distance, rdp

    rng = np.random.default_rng(0)
    corners = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.05, 0], [0.0, 0.05, 0.02]])
    Y = np.vstack([np.linspace(a, b, 200, endpoint=False) for a, b in zip(corners[:-1], corners[1:])]
                  + [corners[-1:]])
    Y[1:-1] += rng.uniform(-1e-4, 1e-4, Y[1:-1].shape)
    K = rdp(Y, 5e-4)
    assert K[0] == 0 and K[-1] == len(Y) - 1 and np.all(np.diff(K) > 0)
    for c in corners[1:-1]:  # every corner kept (a vertex within the noise of it)
        assert np.min(np.linalg.norm(Y[K] - c, axis=1)) < 4e-4
    assert len(K) < 20
    assert np.max(polyline_distance(Y[K], Y)) <= 5e-4


def _tremulous_part(scene, demo, parts, rng, hover: int = 250, noise: float = 1e-4):
    """The synthetic demonstration's grasp approach as a teleoperated one looks: sampled densely, a hover of
    ``hover`` samples half way, hand tremor of ``noise`` [rad] on every sample but the two ends."""
    s = parts["grasp_approach"]
    clean = scene.densify(demo.q[s.start:s.end + 1], 0.0005)
    m = len(clean) // 2
    Q = np.vstack([clean[:m], np.repeat(clean[m:m + 1], hover, axis=0), clean[m:]])
    Q[1:-1] += rng.normal(0.0, noise, Q[1:-1].shape)
    return Q


def _executed_deviation(scene, Q, tp, lever):
    """(largest distance of a demonstrated sample to the executed curve, of the executed curve to the
    demonstrated polyline) [m] on the tool points, the executed curve (the Hermite knots, as the sim runs them)
    sampled every 0.5 ms."""
    from nodes.planning.optimize import tool_points
    from nodes.planning.timing import curve_deviation

    P, _, _ = tp.hermite().sample(np.arange(0.0, tp.duration, 5e-4))
    d_demo, d_curve = curve_deviation(tool_points(scene, Q, lever), tool_points(scene, P, lever))
    return float(d_demo.max()), float(d_curve.max())


def test_a_tremulous_functional_part_is_timed_along_its_fit_within_tolerance(cell, scene, demo, parts):
    from nodes.planning.optimize import time_functional
    from nodes.planning.timing import FitParams

    Q = _tremulous_part(scene, demo, parts, np.random.default_rng(4))
    scene.set_attachment(demo.opening_free, None)
    vmax, amax = 0.2 * cell.joint_velocity_limit, 0.2 * cell.joint_acceleration_limit
    fit = FitParams()
    tp, info = time_functional(scene, Q, vmax, amax, fit=fit)
    assert "fit_failed" not in info, info
    assert info["fit_vertices"] < len(Q) / 10
    assert np.array_equal(tp.positions[0], Q[0]) and np.array_equal(tp.positions[-1], Q[-1])  # the seams
    assert not np.any(tp.velocities[[0, -1]])
    assert check_limits(tp, vmax, amax) == ""
    # the executed curve stays within the tolerance of the demonstration, both ways (sampling slack: 0.5 ms
    # at the speed of the tool points)
    d_demo, d_curve = _executed_deviation(scene, Q, tp, fit.tool_lever)
    assert d_curve <= fit.tolerance + 1e-5 and d_demo <= fit.tolerance + 1e-4, (d_demo, d_curve)
    # the tremor's curvature made the raw samples' timing crawl; the fit does not
    raw = time_parameterize(Q, vmax, amax)
    assert tp.duration < 0.5 * raw.duration, (tp.duration, raw.duration)
    # the hover costs next to nothing: the same part without it takes about as long
    tp0, _ = time_functional(scene, _tremulous_part(scene, demo, parts, np.random.default_rng(4), hover=0), vmax,
                             amax, fit=fit)
    assert tp.duration < tp0.duration + 0.3, (tp.duration, tp0.duration)


def test_the_fitted_timing_path_adds_no_contact_the_demonstration_does_not_make(cell, scene, demo, parts):
    from nodes.planning.optimize import contacts_as_demonstrated

    s = parts["reach"]
    scene.set_attachment(demo.opening_free, None)
    q0 = demo.q[s.start]
    down = q0.copy()
    down[1] += 1.2  # shoulder down through the table
    line = np.linspace(q0, down, 400)
    ok = np.array([scene.valid(q) for q in line])
    first = int(np.argmin(ok))
    assert 0 < first < 300
    touching = line[:first + 20]  # a demonstration into a contact (as a held sample touches its holder)
    vmax, amax = 0.2 * cell.joint_velocity_limit, 0.2 * cell.joint_acceleration_limit
    assert contacts_as_demonstrated(scene, touching, time_parameterize(touching, vmax, amax), 5e-4) == (True, "")
    deeper = line[:first + 60]  # a timing path going 40 samples (~20 mm) deeper than demonstrated
    ok, why = contacts_as_demonstrated(scene, touching, time_parameterize(deeper, vmax, amax), 5e-4)
    assert not ok and "the demonstration does not make" in why and "collision" in why
    free = line[:first - 10]
    assert contacts_as_demonstrated(scene, free, time_parameterize(free, vmax, amax), 5e-4) == (True, "")


def test_bad_fit_parameters_are_refused():
    from nodes.planning.timing import FitParams

    for bad in ({"tolerance": 0.0}, {"check_step": 1.5}, {"smoothing": -1.0}, {"max_rounds": 0}):
        with pytest.raises(ValueError, match="FitParams"):
            FitParams(**bad)


def test_samples_kept_raw_are_vertices_of_the_fit_bit_for_bit(scene, demo, parts):
    """time_functional keeps the demonstrated samples raw where a fit made a contact the demonstration does not:
    fit_path's keep_raw makes them vertices with their demonstrated values, the rest smoothed."""
    from nodes.planning.optimize import tool_points
    from nodes.planning.timing import FitParams, fit_path

    Q = _tremulous_part(scene, demo, parts, np.random.default_rng(5), hover=50)
    keep = np.zeros(len(Q), dtype=bool)
    keep[100:107] = True
    fp = fit_path(Q, lambda X: tool_points(scene, X), FitParams(), keep_raw=keep)
    at = np.searchsorted(fp.indices, np.flatnonzero(keep))
    assert np.array_equal(fp.indices[at], np.flatnonzero(keep))
    assert np.array_equal(fp.vertices[at], Q[keep])
    assert np.array_equal(fp.vertices[[0, -1]], Q[[0, -1]])
    inner = np.setdiff1d(np.arange(1, len(fp.indices) - 1), at)
    assert not np.array_equal(fp.vertices[inner], Q[fp.indices[inner]])  # elsewhere: the smoothed samples
    assert fp.deviation <= FitParams().tolerance
