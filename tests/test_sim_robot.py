"""SimRobot (sim.robot): command validation, trajectories with preemption, servo/jog, freedrive, gripper,
protective stop and the outputs."""

import mujoco
import numpy as np
import pytest

from sim.cell import CellParams, ContactParams, build_cell
from sim.collision import CollisionModel
from sim.kinematics import log_SO3, make_T
from sim.robot import CommandRejected, SimRobot


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


@pytest.fixture
def robot(cell):
    r = SimRobot(cell, seed=0)
    r.step(25)
    return r


def quintic(q0, q1, duration, n=21):
    ts = np.linspace(0.0, duration, n)
    s = ts / duration
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    return ts, q0 + np.outer(b, np.asarray(q1) - q0)


def run_until_idle(r, max_steps=20000):
    for _ in range(max_steps):
        if r.status().mode != "trajectory":
            return
        r.step()
    raise AssertionError("trajectory did not finish")


def test_trajectory_respects_position_and_velocity_limits(robot, cell):
    q0 = robot.reference()[0]
    q1 = q0.copy()
    q1[0] += 2.0  # fast base rotation
    q1[2] -= 0.6
    q1[5] = cell.joint_position_upper[5] - 0.01  # wrist 3 to 10 mrad short of its +2 pi limit
    # peak quintic velocity is 1.875 * dq / T: choose T for ~90 % of the limit on the fastest joint
    T = 1.875 * np.max(np.abs(q1 - q0) / cell.joint_velocity_limit) / 0.9
    T = max(T, np.sqrt(5.77 * np.max(np.abs(q1 - q0) / cell.joint_acceleration_limit)) * 1.05)
    ts, P = quintic(q0, q1, T, n=41)
    robot.set_trajectory(ts, P)
    vmax = np.zeros(6)
    err = 0.0
    while robot.status().mode == "trajectory":
        robot.step()
        q, qd = robot.q(), robot.qd()
        assert np.all(q <= cell.joint_position_upper) and np.all(q >= cell.joint_position_lower)
        vmax = np.maximum(vmax, np.abs(qd))
        err = max(err, np.max(np.abs(robot.reference()[0] - q)))
    assert np.all(vmax <= cell.joint_velocity_limit * 1.01), vmax / cell.joint_velocity_limit
    assert np.max(vmax / cell.joint_velocity_limit) > 0.8  # it really went fast
    assert err < 1e-3
    assert not robot.status().stopped, robot.status()
    robot.step(250)
    np.testing.assert_allclose(robot.q(), q1, atol=2e-4)
    assert robot.warnings() == {}


def _assert_refused(robot, fn, *words):
    q_before = robot.q()
    mode = robot.status().mode
    with pytest.raises(CommandRejected) as ei:
        fn()
    for w in words:
        assert w in ei.value.reason, ei.value.reason
    assert robot.status().mode == mode
    robot.step(100)
    np.testing.assert_allclose(robot.q(), q_before, atol=1e-6)
    return ei.value.reason


def test_bad_commands_are_refused_and_the_robot_does_not_move(robot, cell):
    q0 = robot.reference()[0]
    ts, P = quintic(q0, q0 + 0.3, 2.0)
    bad = P.copy()
    bad[5, 3] = np.nan
    _assert_refused(robot, lambda: robot.set_trajectory(ts, bad), "non-finite", "wrist_1_joint")
    over = P.copy()
    over[-1, 2] = cell.joint_position_upper[2] + 0.1
    _assert_refused(robot, lambda: robot.set_trajectory(ts, over), "elbow_joint", "above upper limit")
    fast_ts, fast_P = quintic(q0, q0 + np.array([3.0, 0, 0, 0, 0, 0]), 1.0)
    _assert_refused(robot, lambda: robot.set_trajectory(fast_ts, fast_P), "shoulder_pan_joint", "velocity",
                    "exceeds limit 3.15")
    acc_ts, acc_P = quintic(q0, q0 + np.array([0, 0, 0, 0, 0, 0.5]), 0.3)  # 3.1 rad/s but 32 rad/s^2
    _assert_refused(robot, lambda: robot.set_trajectory(acc_ts, acc_P), "wrist_3_joint", "acceleration")
    ts_bad = ts.copy()
    ts_bad[7] = ts_bad[6]
    _assert_refused(robot, lambda: robot.set_trajectory(ts_bad, P), "non-monotonic")
    _assert_refused(robot, lambda: robot.set_trajectory(ts, P + 0.05), "first point", "differs")
    _assert_refused(robot, lambda: robot.set_trajectory(ts, P, start_time=robot.time - 0.1), "in the past")
    _assert_refused(robot, lambda: robot.set_trajectory(ts, P, velocities=np.full_like(P, 5.0)), "velocity")
    _assert_refused(robot, lambda: robot.servo(np.full(6, np.inf)), "non-finite")
    _assert_refused(robot, lambda: robot.servo(cell.joint_position_upper + 0.01), "above upper limit")
    _assert_refused(robot, lambda: robot.jog([1.0, 0, 0, 0, 0, 0], "tool", 0.1), "linear speed")
    _assert_refused(robot, lambda: robot.jog([0.01, 0, 0, 0, 0, 0], "elbow", 0.1), "frame")
    _assert_refused(robot, lambda: robot.gripper(0.5), "outside")
    _assert_refused(robot, lambda: robot.gripper("close", force=-1.0), "force")
    _assert_refused(robot, lambda: robot.apply_wrench([np.nan] * 6), "non-finite")
    assert robot.status().mode == "hold"


def test_preemption_replaces_the_tail(robot):
    q0 = robot.reference()[0]
    qa = q0 + np.array([0.6, -0.2, 0.3, 0.0, 0.2, 0.0])
    ts, P = quintic(q0, qa, 2.0)
    robot.set_trajectory(ts, P)
    t_start = robot.time
    robot.step(300)  # 0.6 s in
    t0 = robot.time + 0.2
    p_ref, v_ref = robot.reference(t0)
    qb = q0 + np.array([-0.2, 0.1, 0.0, 0.3, 0.0, 0.2])
    # a mismatching first point is refused and the running trajectory goes on untouched
    with pytest.raises(CommandRejected, match="running trajectory"):
        robot.set_trajectory([0.0, 1.5], [p_ref + 0.01, qb], start_time=t0)
    # the replanned tail: from the running state at t0 to qb
    t_new = np.linspace(0.0, 1.5, 16)
    s = t_new / 1.5
    h00, h10, h01 = 2 * s**3 - 3 * s**2 + 1, (s**3 - 2 * s**2 + s) * 1.5, -2 * s**3 + 3 * s**2
    P_new = np.outer(h00, p_ref) + np.outer(h10, v_ref) + np.outer(h01, qb)
    V_new = np.gradient(P_new, t_new, axis=0)
    V_new[0], V_new[-1] = v_ref, 0.0
    robot.set_trajectory(t_new, P_new, V_new, start_time=t0)
    # until t0 the old trajectory is followed
    old = robot.reference(t0 - 0.05)[0]
    ts_abs = t_start + ts
    np.testing.assert_allclose(old, [np.interp(t0 - 0.05, ts_abs, P[:, j]) for j in range(6)], atol=2e-3)
    run_until_idle(robot)
    robot.step(200)
    np.testing.assert_allclose(robot.q(), qb, atol=2e-4)


def test_servo_is_rate_limited(robot, cell):
    q0 = robot.q()
    target = q0 + np.array([1.0, 0.0, 0.0, 0.0, 0.0, -1.5])
    robot.servo(target)
    vmax = np.zeros(6)
    for _ in range(1500):
        robot.step()
        vmax = np.maximum(vmax, np.abs(robot.qd()))
    assert np.all(vmax <= cell.joint_velocity_limit * 1.01)
    assert vmax[5] > 0.8 * cell.joint_velocity_limit[5]
    np.testing.assert_allclose(robot.q(), target, atol=1e-3)
    # a 3 rad step cannot happen within 0.2 s
    robot.servo(target - np.array([0, 0, 0, 0, 0, 3.0]))
    robot.step(100)
    assert abs(robot.q()[5] - target[5]) < cell.joint_velocity_limit[5] * 0.2 + 1e-3


def test_jog_moves_the_tcp_along_the_commanded_axis(robot):
    T0 = robot.ee_pose().tcp.matrix()
    for _ in range(10):
        robot.jog([0.0, 0.0, 0.05, 0.0, 0.0, 0.0], frame="tool", dt=0.02)
        robot.step(10)
    robot.step(300)
    T1 = robot.ee_pose().tcp.matrix()
    d = T1[:3, 3] - T0[:3, 3]
    assert np.dot(d, T0[:3, 2]) == pytest.approx(0.01, abs=1e-3)
    assert np.linalg.norm(d - np.dot(d, T0[:3, 2]) * T0[:3, 2]) < 5e-4
    robot.jog([0.0, 0.05, 0.0, 0.0, 0.0, 0.0], frame="base", dt=0.2)
    robot.step(400)
    d2 = robot.ee_pose().tcp.position - T1[:3, 3]
    np.testing.assert_allclose(d2, [0, 0.01, 0], atol=1e-3)


def _record_tcp(robot, max_steps, until=None):
    """Step until ``until()`` is true (checked before each step) or ``max_steps``; TCP positions (n, 3), incl. the
    start, and the speeds between consecutive steps (n - 1,) [m/s]."""
    P = [robot.ee_pose().tcp.position]
    for _ in range(max_steps):
        if until is not None and until():
            break
        robot.step()
        P.append(robot.ee_pose().tcp.position)
    P = np.array(P)
    return P, np.linalg.norm(np.diff(P, axis=0), axis=1) / robot.dt


def _lateral(P, axis):
    d = P - P[0]
    return float(np.max(np.linalg.norm(d - np.outer(d @ axis, axis), axis=1)))


def test_jog_runs_at_the_commanded_speed_along_the_axis(robot):
    # base frame, downwards at 5 cm/s for 1 s
    axis = np.array([0.0, 0.0, -1.0])
    robot.jog(0.05 * np.r_[axis, 0, 0, 0], frame="base", dt=1.0)
    assert robot.status().mode == "jog"
    P, v = _record_tcp(robot, 1000, until=lambda: robot.status().mode != "jog")
    assert robot.status().mode == "hold" and not robot.status().stopped
    assert len(v) * robot.dt == pytest.approx(1.0, abs=0.1)  # stops (holds) at dt, after the ramp-out
    assert np.max(v) < 0.05 * 1.1, np.max(v)
    assert np.median(v) == pytest.approx(0.05, rel=0.02)
    assert _lateral(P, axis) < 1e-3
    assert (P[-1] - P[0]) @ axis == pytest.approx(0.05, abs=2e-3)
    # tool frame: along the tool's y axis (which does not turn: no angular part) ...
    T0 = robot.ee_pose().tcp.matrix()
    robot.jog([0.0, 0.05, 0.0, 0.0, 0.0, 0.0], frame="tool", dt=0.6)
    P, v = _record_tcp(robot, 1000, until=lambda: robot.status().mode != "jog")
    assert np.max(v) < 0.05 * 1.1
    assert _lateral(P, T0[:3, 1]) < 1e-3
    assert (P[-1] - P[0]) @ T0[:3, 1] == pytest.approx(0.03, abs=2e-3)
    # ... and a turn about the tool axis keeps the TCP in place
    T0 = robot.ee_pose().tcp.matrix()
    robot.jog([0.0, 0.0, 0.0, 0.0, 0.0, 0.5], frame="tool", dt=1.0)
    P, _ = _record_tcp(robot, 1000, until=lambda: robot.status().mode != "jog")
    robot.step(100)
    T1 = robot.ee_pose().tcp.matrix()
    assert np.max(np.linalg.norm(P - P[0], axis=1)) < 1e-3
    np.testing.assert_allclose(log_SO3(T0[:3, :3].T @ T1[:3, :3]), [0, 0, 0.5], atol=5e-3)


def test_streamed_jog_steps_continue_without_a_stop(robot):
    axis = np.array([1.0, 0.0, 0.0])
    P = [robot.ee_pose().tcp.position]
    V = []
    for _ in range(10):  # a pendant streaming 0.1 s jog steps every 0.1 s
        robot.jog(0.05 * np.r_[axis, 0, 0, 0], frame="base", dt=0.1)
        p, v = _record_tcp(robot, 50)
        P.extend(p[1:])
        V.extend(v)
        assert robot.status().mode == "jog"
    p, v = _record_tcp(robot, 500, until=lambda: robot.status().mode != "jog")
    P, V = np.array(P + list(p[1:])), np.array(V + list(v))
    assert robot.status().mode == "hold"
    assert np.max(V) < 0.05 * 1.1
    assert np.min(V[50:500]) > 0.05 * 0.95  # past the ramp-in, no dip between the steps
    assert _lateral(P, axis) < 1e-3
    assert (P[-1] - P[0]) @ axis == pytest.approx(0.05, abs=2e-3)


def test_streamed_jog_stops_before_a_joint_limit(robot, cell):
    q = robot.reference()[0]
    q[5] = cell.joint_position_upper[5] - 0.08
    robot.set_trajectory(*quintic(robot.reference()[0], q, 4.5))
    run_until_idle(robot)
    J = robot.kinematics.jacobian(q, "tcp", reference="tool")
    w = np.r_[0, 0, 0, 0, 0, np.sign(J[5, 5])]  # turn about the tool axis so that wrist 3 goes up, at 1 rad/s
    refused = 0
    for _ in range(20):
        try:
            robot.jog(w, frame="tool", dt=0.02)
        except CommandRejected as exc:
            assert "wrist_3_joint" in exc.reason and "above upper limit" in exc.reason
            refused += 1
        for _ in range(10):
            robot.step()
            assert robot.reference()[0][5] <= cell.joint_position_upper[5]
            assert robot.q()[5] <= cell.joint_position_upper[5] + 1e-4
    assert refused > 0
    robot.step(200)
    assert robot.status().mode == "hold" and not robot.status().stopped
    assert robot.q()[5] > cell.joint_position_upper[5] - 0.03


def test_freedrive_moves_with_force_and_holds_without(robot):
    robot.freedrive(True)
    p0 = robot.ee_pose().flange.position
    robot.step(500)
    assert np.linalg.norm(robot.ee_pose().flange.position - p0) < 1e-6  # gravity compensated
    robot.apply_wrench([0.0, 15.0, 0.0, 0.0, 0.0, 0.0], "base")
    robot.step(250)
    p1 = robot.ee_pose().flange.position
    assert p1[1] - p0[1] > 0.02
    robot.apply_wrench(np.zeros(6))
    robot.freedrive(False)
    robot.step(100)
    q_hold = robot.q()
    robot.step(500)
    np.testing.assert_allclose(robot.q(), q_hold, atol=1e-4)
    assert robot.status().mode == "hold"


def _move_tcp(robot, T, duration):
    res = robot.kinematics.ik(T, robot.reference()[0])
    assert res.success, res
    ts, P = quintic(robot.reference()[0], res.q, duration)
    robot.set_trajectory(ts, P)
    run_until_idle(robot)
    robot.step(50)


def test_gripper_closes_on_a_sample_and_holds_it_when_lifted(robot, cell):
    name, h, xy = cell.sample_body_names[4], cell.sample_heights[4], cell.sample_xy[4]
    plate = cell.params.tray.plate_size[2]
    R_down = np.diag([1.0, -1.0, -1.0])
    z = plate + h - min(0.012, h - 0.0165)
    robot.gripper(0.05)
    _move_tcp(robot, make_T(R_down, (xy[0], xy[1], z + 0.08)), 2.0)
    _move_tcp(robot, make_T(R_down, (xy[0], xy[1], z)), 1.0)
    assert not robot.status().stopped, robot.status()
    assert not robot.gripper_state().grasped
    robot.gripper("close", force=25.0)
    robot.step(500)
    gs = robot.gripper_state()
    assert gs.grasped and gs.object == name
    assert gs.force == pytest.approx(25.0, rel=0.05)
    assert 0.030 < gs.opening < 0.035
    b = robot.model.body(name).id
    z_before = robot.data.xpos[b][2]
    _move_tcp(robot, make_T(R_down, (xy[0], xy[1], z + 0.10)), 1.0)
    robot.step(250)
    assert robot.data.xpos[b][2] - z_before == pytest.approx(0.10, abs=2e-3)
    assert robot.gripper_state().grasped and not robot.status().stopped
    # the held sample's contacts with the world are unexpected: pressing it into the tray plate stops the robot
    _move_tcp(robot, make_T(R_down, (xy[0], xy[1], z - 0.02)), 1.5)
    st = robot.status()
    assert st.stopped and name in st.reason and "tray" in st.reason, st
    assert robot.gripper_state().grasped
    robot.gripper("open")
    robot.step(500)
    assert not robot.gripper_state().grasped
    assert robot.warnings() == {}


@pytest.mark.parametrize("offset_y", [0.0, 0.02])
def test_closed_gripper_pushed_onto_a_sample_stops(robot, cell, offset_y):
    """Fingers/pads on a sample that is not held between them are unexpected contact (as in the collision model):
    the closed, empty gripper driven down onto a tray sample (both pads on its top, or one finger) stops."""
    i = 4
    name, h, xy = cell.sample_body_names[i], cell.sample_heights[i], cell.sample_xy[i]
    top = cell.params.tray.plate_size[2] + h
    R_down = np.diag([1.0, -1.0, -1.0])
    robot.gripper("close")
    _move_tcp(robot, make_T(R_down, (xy[0], xy[1] + offset_y, top + 0.06)), 2.0)
    assert not robot.status().stopped
    pad_bottom = cell.params.gripper.pad_height / 2  # pads centred on the TCP
    T_deep = make_T(R_down, (xy[0], xy[1] + offset_y, top + pad_bottom - 0.03))  # 3 cm into the sample
    q_deep = robot.kinematics.ik(T_deep, robot.reference()[0]).q
    # the planners' collision model counts the same contact
    hits = CollisionModel(cell).contacts(q_deep, gripper_opening=cell.params.gripper.opening_range[0])
    assert any(name in (c.body1, c.body2) and ({c.body1, c.body2} & set(cell.gripper_body_names)) for c in hits)
    robot.set_trajectory(*quintic(robot.reference()[0], q_deep, 2.0))
    run_until_idle(robot)
    st = robot.status()
    assert st.stopped and name in st.reason and ("pad" in st.reason or "finger" in st.reason), st
    assert not robot.gripper_state().grasped  # resting on its top is not holding it
    assert robot.ee_pose().tcp.position[2] > T_deep[2, 3] + 0.02  # stopped right at the contact


def test_sim_and_collision_model_agree_on_free_and_colliding_paths(robot, cell):
    cm = CollisionModel(cell)
    cm.set_scene_qpos(robot.state().qpos)
    q0 = robot.reference()[0]
    # a straight joint move in free space: free for the planner, no stop in the sim
    q1 = q0 + np.array([0.6, -0.25, 0.35, 0.4, -0.5, 1.0])
    ts, P = quintic(q0, q1, 2.0, n=201)
    assert not np.any(cm.in_collision_batch(P))
    robot.set_trajectory(ts, P)
    run_until_idle(robot)
    robot.step(50)
    assert not robot.status().stopped, robot.status()
    np.testing.assert_allclose(robot.q(), q1, atol=1e-3)
    # a straight joint move down into the table: the planner sees the collision, the sim stops there
    q2 = q1.copy()
    q2[1] = 0.6
    ts, P = quintic(q1, q2, 2.0, n=401)
    coll = cm.in_collision_batch(P)
    assert coll[-1]
    t_first = ts[np.argmax(coll)]
    t0 = robot.time
    robot.set_trajectory(ts, P)
    run_until_idle(robot)
    st = robot.status()
    assert st.stopped and "table" in st.reason, st
    t_stop = float(st.reason.rsplit("t=", 1)[1].split()[0]) - t0
    assert t_first - 0.05 < t_stop < t_first + 0.1, (t_first, t_stop)


def test_unexpected_contact_stops_the_robot(robot, cell):
    T = robot.ee_pose().tcp.matrix()
    T_low = T.copy()
    T_low[2, 3] = -0.05  # TCP 5 cm into the table
    res = robot.kinematics.ik(T_low, robot.reference()[0])
    ts, P = quintic(robot.reference()[0], res.q, 2.0)
    robot.set_trajectory(ts, P)
    run_until_idle(robot)
    st = robot.status()
    assert st.stopped and st.mode == "stopped"
    assert "unexpected contact" in st.reason and "table" in st.reason
    q_stop = robot.q()
    robot.step(200)
    np.testing.assert_allclose(robot.q(), q_stop, atol=2e-3)
    # pushing further into the table stops it again ...
    res2 = robot.kinematics.ik(T_low @ make_T(None, (0, 0, 0.05)), robot.reference()[0])
    robot.set_trajectory(*quintic(robot.reference()[0], res2.q, 1.0))
    run_until_idle(robot)
    assert robot.status().stopped and "table" in robot.status().reason
    # ... but moving away again is possible (the pressing contact is acknowledged)
    ts, P = quintic(robot.reference()[0], np.array(cell.params.robot.home_q), 2.0)
    robot.set_trajectory(ts, P)
    run_until_idle(robot)
    robot.step(100)
    assert not robot.status().stopped
    np.testing.assert_allclose(robot.q(), cell.params.robot.home_q, atol=1e-3)


def test_outputs_reproduce_the_scene_in_a_renderer_copy(robot, cell):
    robot.set_trajectory(*quintic(robot.reference()[0], robot.reference()[0] + 0.2, 1.0))
    robot.step(300)
    st = robot.state()
    m = cell.model()
    d = mujoco.MjData(m)
    d.qpos[:] = st.qpos
    mujoco.mj_kinematics(m, d)
    assert st.cell == cell.id
    for name, pos, quat in zip(st.body_names, st.positions, st.orientations):
        b = m.body(name).id
        np.testing.assert_allclose(d.xpos[b], pos, atol=1e-12)
        np.testing.assert_allclose(d.xquat[b], quat, atol=1e-12)
    assert set(cell.sample_body_names) <= set(st.body_names) and cell.disk_body in st.body_names
    js = robot.joint_state()
    assert tuple(js.name) == cell.arm_joint_names and js.position.shape == (6,) and np.all(np.isfinite(js.effort))
    ee = robot.ee_pose()
    np.testing.assert_allclose(ee.flange.matrix(), robot.kinematics.fk(js.position), atol=1e-9)
    np.testing.assert_allclose(ee.tcp.matrix(), robot.kinematics.T_base_tcp(js.position), atol=1e-9)
    gt = robot.truth()
    assert gt.disk_angle == pytest.approx(cell.disk_angle, abs=1e-6)
    np.testing.assert_allclose(gt.hole_poses[:, :3], cell.hole_poses()[:, :3, 3], atol=1e-6)
    assert len(gt.contacts) > 0 and all(c.normal_force >= 0 for c in gt.contacts)
    # contact positions (base frame): the samples stand on the tray plate's top face within their footprint
    plate_top = cell.params.tray.plate_size[2]
    r_sample = cell.params.tray.sample_diameter / 2
    on_tray = [c for c in gt.contacts if {c.body1, c.body2} & set(cell.sample_body_names) and "tray" in
               (c.body1, c.body2)]
    assert on_tray
    for c in on_tray:
        assert c.position.shape == (3,) and abs(c.position[2] - plate_top) < 1e-3
        k = gt.sample_names.index(c.body1 if c.body1 in gt.sample_names else c.body2)
        assert np.linalg.norm(c.position[:2] - gt.sample_poses[k, :2]) < r_sample + 1e-3


def test_timestep_comes_from_the_cell_only():
    cell = build_cell(CellParams(timestep=0.001), seed=0)
    r = SimRobot(cell)
    assert r.dt == 0.001 and r.model.opt.timestep == 0.001
    r.step(100)
    assert r.time == pytest.approx(0.1)
    with pytest.raises(TypeError):
        SimRobot(cell, timestep=0.002)  # no second source
    with pytest.raises(ValueError, match="solref"):  # contact time constant 4 ms < 2 time steps
        SimRobot(build_cell(CellParams(timestep=0.003), seed=0))
    SimRobot(build_cell(CellParams(timestep=0.003, contact=ContactParams(solref=(0.006, 1.0))), seed=0))


def test_next_cycle_turns_the_disk_deterministically(cell):
    angles = []
    for _ in range(2):
        r = SimRobot(cell, seed=5)
        a1 = r.next_cycle()
        r.step(200)
        angles.append(a1)
        assert r.truth().disk_angle == pytest.approx(a1, abs=1e-4)
        np.testing.assert_allclose(r.truth().hole_poses[:, :3], cell.hole_poses(a1)[:, :3, 3], atol=1e-4)
    assert angles[0] == angles[1] and angles[0] != pytest.approx(cell.disk_angle)
    assert SimRobot(cell, seed=6).next_cycle() != angles[0]


def test_holds_a_5kg_payload_with_small_deflection(robot, cell):
    # stretch the arm out (TCP ~0.8 m from the shoulder axis), then hang 5 kg (49 N) on the TCP
    q = np.array(cell.params.robot.home_q)
    q[1], q[2] = -0.35, 0.35
    robot.set_trajectory(*quintic(robot.reference()[0], q, 2.0))
    run_until_idle(robot)
    robot.step(100)
    p0 = robot.ee_pose().tcp.position
    robot.apply_wrench([0.0, 0.0, -5.0 * 9.81, 0.0, 0.0, 0.0], "base")
    robot.step(1000)
    p1 = robot.ee_pose().tcp.position
    assert np.linalg.norm(p1 - p0) < 3e-3
    assert np.all(np.abs(robot.joint_state().effort) < cell.joint_effort_limit)
    assert robot.status().mode == "hold" and np.max(np.abs(robot.qd())) < 1e-3


def test_same_commands_same_result(cell):
    runs = []
    for _ in range(2):
        r = SimRobot(cell, seed=1)
        q0 = r.reference()[0]
        r.set_trajectory(*quintic(q0, q0 + np.array([0.3, -0.2, 0.2, 0.1, 0.3, -0.4]), 1.0))
        r.gripper("close")
        r.step(700)
        r.next_cycle()
        r.step(10)
        runs.append(r.state().qpos)
    np.testing.assert_array_equal(runs[0], runs[1])


def _held_by_rule(robot) -> int:
    """The grasp rule of `SimRobot._grasped_index` written contact by contact (the test's oracle): the lowest
    sample index pushed by a left and by a right finger/pad contact towards the other finger (normal within
    60 deg of the closing axis), else -1."""
    d, m = robot.data, robot.model
    left_id, right_id = m.body("finger_left").id, m.body("finger_right").id
    u = d.xpos[right_id] - d.xpos[left_id]
    u = u / np.linalg.norm(u)
    side_of = {m.body(f"{k}_{s}").id: i for i, s in enumerate(("left", "right")) for k in ("pad", "finger")}
    sample_of = {m.body(s).id: i for i, s in enumerate(robot.cell.sample_body_names)}
    pushed = {0: set(), 1: set()}
    for c in (d.contact[i] for i in range(d.ncon)):
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        for pad, smp, sign in ((b1, b2, 1.0), (b2, b1, -1.0)):
            if pad in side_of and smp in sample_of:
                push = sign * float(np.dot(c.frame[:3], u))  # finger/pad -> sample, along left -> right
                if (push if side_of[pad] == 0 else -push) > 0.5:
                    pushed[side_of[pad]].add(sample_of[smp])
    both = pushed[0] & pushed[1]
    return min(both) if both else -1


def test_grasp_detection_and_cheap_accessors_agree_with_the_rule_at_every_step(robot, cell):
    """At every step of an approach, a grasp, a lift and a release: the sim's grasp detection equals the rule
    written contact by contact, and ``stopped`` / ``mode`` / ``reason`` / ``sample_poses()`` equal what
    ``status()`` and ``truth()`` say."""
    h, xy = cell.sample_heights[4], cell.sample_xy[4]
    R_down = np.diag([1.0, -1.0, -1.0])
    z = cell.params.tray.plate_size[2] + h - min(0.012, h - 0.0165)
    robot.gripper(0.05)
    _move_tcp(robot, make_T(R_down, (xy[0], xy[1], z + 0.03)), 1.5)
    res = robot.kinematics.ik(make_T(R_down, (xy[0], xy[1], z)), robot.reference()[0])
    ts, P = quintic(robot.reference()[0], res.q, 0.6)
    robot.set_trajectory(ts, P)
    held, checked = [], 0
    for k in range(1400):
        if k == 400:
            robot.gripper("close", force=25.0)
        if k == 700:
            res = robot.kinematics.ik(make_T(R_down, (xy[0], xy[1], z + 0.05)), robot.reference()[0])
            robot.set_trajectory(*quintic(robot.reference()[0], res.q, 0.5))
        if k == 1100:
            robot.gripper("open")
        robot.step()
        i = robot._grasped_index()
        assert i == _held_by_rule(robot), k
        held.append(i)
        checked += robot.data.ncon > 0
        st = robot.status()
        assert (robot.stopped, robot.mode, robot.reason) == (st.stopped, st.mode, st.reason)
    assert np.array_equal(robot.sample_poses(), robot.truth().sample_poses)
    assert 4 in held and held[-1] == -1 and held[0] == -1 and checked > 1000  # not held, held, released
