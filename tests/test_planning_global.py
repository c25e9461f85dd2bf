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
