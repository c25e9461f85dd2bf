"""The global_planner and local_replanner shells driven by messages (no bus): request ids, round trips through
the codec, failures as results, the replan threshold."""

from __future__ import annotations

import numpy as np
import pytest

import schemas
from nodes.global_planner import NODE as GLOBAL
from nodes.local_replanner import NODE as LOCAL
from nodes.planning.demos import DemoGenerator
from nodes.planning.scene import PlanningScene
from schemas import Header, HoleEstimate, PlanRequest, Pose
from sim.cell import build_cell


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


@pytest.fixture(scope="module")
def request_msg(cell):
    scene = PlanningScene(cell)
    d = DemoGenerator(scene).generate(np.random.default_rng(0))
    T_obj = d.T_base_target @ d.held.T_tcp_object
    holes = cell.hole_poses()
    hole = holes[int(np.argmin(np.linalg.norm(holes[:, :2, 3] - T_obj[:2, 3], axis=1)))]
    return PlanRequest(header=Header(stamp_ns=10**9, frame_id="base"), request_id="demo-1", planner="rrtconnect",
                       seed=3, joint_names=list(cell.arm_joint_names), times=d.times, positions=d.q,
                       t_close=d.t_close, t_open=d.t_open, grasp_pose=Pose.from_matrix(d.T_base_grasp),
                       target_pose=Pose.from_matrix(d.T_base_target), hole_pose=Pose.from_matrix(hole),
                       held_object=d.held.name, object_in_tcp=Pose.from_matrix(d.held.T_tcp_object),
                       opening_free=d.opening_free, opening_grasp=d.opening_grasp)


@pytest.fixture(scope="module")
def plan(cell, request_msg):
    logic = GLOBAL.make_logic({"check_budget": 1200}, cell=cell)
    req = schemas.decode(schemas.encode(request_msg))  # as it arrives from the bus
    [(name, res)] = logic.handle("request", req)
    assert name == "result"
    return schemas.decode(schemas.encode(res))


def test_global_planner_answers_a_request_with_its_id(plan, request_msg):
    assert plan.success, plan.reason
    assert plan.request_id == "demo-1" and plan.header.stamp_ns == request_msg.header.stamp_ns
    assert plan.segment_kinds[0] == "reach" and "transport" in plan.segment_kinds
    assert len(plan.trajectories) == len(plan.segment_kinds)
    assert plan.path.tcp_length < plan.demo_tcp_length
    # functional segments keep the demonstrated samples (bit for bit) as their trajectories' ends
    for kind, functional, tr in zip(plan.segment_kinds, plan.segment_functional, plan.trajectories):
        assert tr.positions.shape[1] == 6 and tr.times[0] == 0.0
        assert np.any(np.all(request_msg.positions == tr.positions[0], axis=1))
        assert np.any(np.all(request_msg.positions == tr.positions[-1], axis=1))
        assert functional == (kind not in ("reach", "transport"))
    assert plan.exec_time_s > 0


def test_global_planner_failures_are_results(cell, request_msg):
    logic = GLOBAL.make_logic({}, cell=cell)
    bad = schemas.decode(schemas.encode(request_msg))
    bad.planner = "prm"
    [(_, res)] = logic.handle("request", bad)
    assert not res.success and "unknown planner" in res.reason and res.request_id == "demo-1"
    q = np.array(cell.params.robot.home_q)
    goal = q.copy()
    goal[1] += 1.2  # into the table
    query = PlanRequest(request_id="q-2", start=q, goal=goal)
    [(_, res)] = logic.handle("request", query)
    assert not res.success and "goal state invalid" in res.reason and res.request_id == "q-2"
    with pytest.raises(schemas.SchemaError):
        schemas.decode(schemas.encode(PlanRequest(request_id="")))


def test_local_replanner_splices_on_a_moved_hole_and_respects_the_threshold(cell, plan):
    logic = LOCAL.make_logic({"replan_threshold": 0.003}, cell=cell)
    assert logic.handle("plan", plan) == []
    k = plan.segment_kinds.index("transport")
    running = plan.trajectories[k]
    running.start_ns = 5 * 10**9
    assert logic.handle("trajectory", running) == []
    hole = plan.hole_pose.matrix()
    hole[:2, 3] += [0.008, -0.006]
    t_obs_ns = running.start_ns + int(0.6 * running.times[-1] * 1e9)
    lost = HoleEstimate(header=Header(stamp_ns=t_obs_ns, frame_id="base"), found=False, reason="empty_crop",
                        pose=plan.hole_pose)  # no hole seen: the estimator hands back the taught target
    assert logic.handle("hole", lost) == [] and logic.replanner.last_goal_tcp is None
    est = HoleEstimate(header=Header(stamp_ns=t_obs_ns, frame_id="base"), found=True, pose=Pose.from_matrix(hole))
    out = dict(logic.handle("hole", schemas.decode(schemas.encode(est))))
    res, tail = out["result"], out["trajectory"]
    assert res.success, res.reason
    assert res.request_id == str(t_obs_ns)
    assert tail.start_ns == res.start_ns  # x_start_loc: at least lookahead_s after x_observ, before the end
    assert t_obs_ns + int(round(0.1 * 1e9)) <= tail.start_ns < running.start_ns + int(running.times[-1] * 1e9)
    from sim.motion import from_message
    run = from_message(running, running.start_ns * 1e-9)
    p, v, _ = run.evaluate(tail.start_ns * 1e-9)
    assert np.max(np.abs(tail.positions[0] - p)) < 1e-9 and np.max(np.abs(tail.velocities[0] - v)) < 1e-6
    np.testing.assert_allclose(res.ball_center, (res.q_start + res.q_goal) / 2)
    # an estimate that moved less than the threshold: nothing; more: a new tail
    near = hole.copy()
    near[:2, 3] += [0.002, 0.002]  # 2.8 mm
    est.pose = Pose.from_matrix(near)
    assert logic.handle("hole", est) == []
    hole2 = hole.copy()
    hole2[0, 3] += 0.006
    est.pose = Pose.from_matrix(hole2)
    out = dict(logic.handle("hole", est))
    assert out["result"].success, out["result"].reason
