"""Operators, kinesthetic and pendant teaching logic, the Demonstration record, and one kinesthetic
demonstration on the sim (free-drive pushed by the hand's spring-damper) checked against the sim's truth."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.demonstration.operator import SUBJECTS, OperatorModel, PendantOperator, TaskGeometry, min_jerk
from nodes.demonstration.teaching import (DemonstrationRecorder, KinestheticParams, KinestheticTeacher,
                                          run_demonstration)
from schemas import Demonstration, decode, encode
from schemas.geometry import make_T, rot_z
from sim.cell import build_cell


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


@pytest.fixture(scope="module")
def task(cell):
    return TaskGeometry.from_cell(cell)


def _path_len(p):
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def test_min_jerk_profile():
    s = np.linspace(0, 1, 101)
    b = min_jerk(s)
    assert b[0] == 0 and b[-1] == 1 and np.all(np.diff(b) >= 0)
    assert min_jerk(np.array([0.5]))[0] == pytest.approx(0.5)


def test_operators_differ_are_seeded_and_tremble_at_8_to_12_hz(task):
    paths = {sj.name: OperatorModel(sj, "kinesthetic", seed=0).intended_path(task) for sj in SUBJECTS}
    again = OperatorModel(SUBJECTS[0], "kinesthetic", seed=0).intended_path(task)
    np.testing.assert_array_equal(again.p, paths[SUBJECTS[0].name].p)
    durations = [p.t_release - p.t_grasp for p in paths.values()]
    assert len(set(np.round(durations, 2))) == len(SUBJECTS)
    for sj in SUBJECTS:
        ip = paths[sj.name]
        # the path starts at the start and ends where it should: grasp and release at the task's poses
        i_g, i_r = np.searchsorted(ip.t, [ip.t_grasp, ip.t_release])
        assert np.linalg.norm(ip.p[i_g] - task.T_grasp[:3, 3]) < 2e-3
        assert np.linalg.norm(ip.p[i_r] - task.T_release[:3, 3]) < 2e-3
        # tremor: the band 8-12 Hz holds the spectrum's peak above 4 Hz, sub-mm amplitude
        x = ip.p[:, 0] - np.convolve(ip.p[:, 0], np.ones(24) / 24, mode="same")
        f = np.fft.rfftfreq(len(x), 1 / 240.0)
        spec = np.abs(np.fft.rfft(x[100:-100] if len(x) > 300 else x, n=len(x)))
        band = (f > 4) & (f < 40)
        assert 7.5 < f[band][np.argmax(spec[band])] < 12.5
        assert np.std(x[200:-200]) < 1e-3


def test_teleoperation_is_slower_with_more_corrections_than_kinesthetic(task):
    for sj in SUBJECTS:
        k = OperatorModel(sj, "kinesthetic", seed=1).intended_path(task)
        t = OperatorModel(sj, "teleoperation", seed=1).intended_path(task)
        assert t.t_release - t.t_grasp > 1.4 * (k.t_release - k.t_grasp)


def _transport_and_goal_lengths(ip, task, zone=0.06):
    """The intended path without its tremor (a 0.1 s moving average): (length [m] from the grasp to where it first
    comes within ``zone`` of the release, length from there to the release)."""
    i_g, i_r = np.searchsorted(ip.t, [ip.t_grasp, ip.t_release])
    p = np.stack([np.convolve(ip.p[:, k], np.ones(24) / 24, mode="same") for k in range(3)], -1)[i_g:i_r - 12]
    i_n = int(np.argmax(np.linalg.norm(p - task.T_release[:3, 3], axis=1) < zone))
    return _path_len(p[:i_n + 1]), _path_len(p[i_n:])


def test_teleoperators_lose_their_extra_path_in_the_transport_not_over_the_hole(task):
    """From the safety distance they swing wider and overshoot in the transport (the paper's Fig. 6); over the
    hole they correct more often, but their extra path there stays below the transport's."""
    k = [_transport_and_goal_lengths(OperatorModel(sj, "kinesthetic", seed=s).intended_path(task), task)
         for sj in SUBJECTS for s in (1, 2)]
    t = [_transport_and_goal_lengths(OperatorModel(sj, "teleoperation", seed=s).intended_path(task), task)
         for sj in SUBJECTS for s in (1, 2)]
    (kt, kg), (tt, tg) = np.mean(k, axis=0), np.mean(t, axis=0)
    assert tt > kt + 0.03   # wider transports
    assert tg > kg          # more corrections over the hole
    assert tt - kt > tg - kg


def test_kinesthetic_wrench_is_a_clamped_spring_damper():
    h = KinestheticTeacher(KinestheticParams(stiffness=500.0, damping=40.0, max_force=50.0))
    T = make_T(rot_z(0.2), [0.3, 0.1, 0.2])
    np.testing.assert_allclose(h.wrench(T, np.zeros(3), T, np.zeros(3), np.zeros(3)), 0.0, atol=1e-12)
    w = h.wrench(make_T(rot_z(0.2), [0.31, 0.1, 0.2]), np.zeros(3), T, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(w[:3], [5.0, 0.0, 0.0], atol=1e-9)  # K * 10 mm towards the goal
    w = h.wrench(T, np.zeros(3), T, np.array([0.0, 0.1, 0.0]), np.zeros(3))
    np.testing.assert_allclose(w[:3], [0.0, -4.0, 0.0], atol=1e-9)  # damps the velocity error
    w = h.wrench(make_T(rot_z(0.2), [1.3, 0.1, 0.2]), np.zeros(3), T, np.zeros(3), np.zeros(3))
    assert np.linalg.norm(w[:3]) == pytest.approx(50.0)
    w = h.wrench(make_T(rot_z(0.3), [0.3, 0.1, 0.2]), np.zeros(3), T, np.zeros(3), np.zeros(3))
    assert w[5] > 0 and abs(w[3]) < 1e-9  # turns it towards the goal about z


def test_pendant_jogs_one_cartesian_axis_at_a_time(task):
    rng = np.random.default_rng(0)
    po = PendantOperator(SUBJECTS[0], task, rng)
    p, yaw, t = task.T_start[:3, 3].copy(), task.yaw, 0.0
    jogs = []
    for _ in range(5000):
        t = max(t, po.t_next)
        cmd = po.decide(t, p, yaw)
        if cmd is None:
            continue
        if cmd[0] == "done":
            break
        if cmd[0] == "jog":
            jogs.append(cmd)
            if cmd[1] == 5:
                yaw -= cmd[2] * cmd[3]
            else:
                p[cmd[1]] += cmd[2] * cmd[3]
    assert cmd == ("done",)
    assert po.t_grasp is not None and po.t_release > po.t_grasp
    assert {j[1] for j in jogs} <= {0, 1, 2, 5}
    assert all(abs(j[2]) in (0.25, 0.05, 0.01, 0.5) for j in jogs)
    assert any(j[2] == pytest.approx(0.01) and j[3] <= 0.5 for j in jogs), "fine steps near the goal"
    assert np.linalg.norm(p - po.plan[-1]) < 2e-3


def test_recorder_builds_the_demonstration(task):
    rec = DemonstrationRecorder("kinesthetic", "s", ("a", "b"), make_T(None, (0, 0, -0.01)), np.zeros(3),
                                object="sample_4", target="hole_5")
    for k in range(101):
        t = 0.1 * k
        rec.sample(t, [t, -t], make_T(np.diag([1.0, -1.0, -1.0]), [0.01 * k, 0.0, 0.2]))
        if k == 20:
            rec.gripper(t, "close", 0.02)
        if k == 70:
            rec.gripper(t, "open", 0.09)
    d = rec.build(stamp_ns=5)
    assert isinstance(d, Demonstration)
    assert d.teach_time_s == pytest.approx(5.0) and d.grasp_time_s == pytest.approx(2.0)
    assert d.object_path_length == pytest.approx(0.5, rel=1e-9)  # 50 steps of 1 cm while held
    np.testing.assert_allclose(d.target_pose.position, [0.7, 0.0, 0.21], atol=1e-12)  # object 1 cm below the TCP
    back = decode(encode(d))
    assert back.teach_time_s == d.teach_time_s and back.positions.shape == (101, 2)
    with pytest.raises(ValueError, match="two samples"):
        DemonstrationRecorder("pendant", "s", ("a",), np.eye(4), np.zeros(3)).build()


def test_kinesthetic_demonstration_on_the_sim_puts_the_sample_in_the_hole(cell, task):
    r = run_demonstration(cell, SUBJECTS[1], "kinesthetic", seed=2)
    d = r.demo
    assert r.completed and r.in_hole, r.reason
    assert [e.action for e in d.gripper_events] == ["close", "open"]
    assert 5.0 < d.teach_time_s < 40.0
    # the record's object path is the object's (grasp to release) and at least the straight line
    i_g, i_r = np.searchsorted(d.times, [d.grasp_time_s, d.release_time_s])
    direct = np.linalg.norm(d.object_positions[i_r] - d.object_positions[i_g])
    assert direct < d.object_path_length < 3 * direct
    assert np.linalg.norm(d.release_pose.position[:2] - task.hole_T[:2, 3]) < 2e-3
    assert np.all(d.positions >= cell.joint_position_lower) and np.all(d.positions <= cell.joint_position_upper)


def test_rest_passes_time_without_integrating_only_while_the_cell_is_static(cell):
    from sim.robot import SimRobot

    a, b = SimRobot(cell, seed=0, sleep=True), SimRobot(cell, seed=0, sleep=True)
    for r in (a, b):
        r.step(300)  # the samples settle, the arm holds
    assert a.at_rest()
    skipped = a.rest(1.0)
    b.step(500)
    assert skipped > 450 and a.time == pytest.approx(b.time, abs=1e-9)
    assert np.abs(a.q() - b.q()).max() < 1e-5  # what 1 s of integration would have done to a static cell
    assert np.abs(a.truth().sample_poses[:, :3] - b.truth().sample_poses[:, :3]).max() < 1e-5
    # a jog moves the arm: rest integrates through it, skipping nothing, and ends where stepping ends
    for r in (a, b):
        r.jog([0.0, 0.0, 0.02, 0.0, 0.0, 0.0], frame="base", dt=0.3)
    assert not a.at_rest()
    q0 = a.q()
    assert a.rest(0.2) == 0
    b.step(100)
    assert np.linalg.norm(a.q() - q0) > 1e-3 and np.abs(a.q() - b.q()).max() < 1e-9
    # the gripper closing is motion too, though the arm stands still
    a.rest(0.5)
    a.gripper("close")
    assert not a.at_rest()


def test_closed_form_rotations_match_scipy():
    from scipy.spatial.transform import Rotation

    from nodes.demonstration.fusion import _R_to_quat_wxyz
    from nodes.demonstration.hand_model import euler_yxz, euler_yzx, euler_zyx
    from nodes.demonstration.teleop import exp_so3

    R = Rotation.random(500, random_state=3)
    M = R.as_matrix()
    for f, seq in ((euler_zyx, "ZYX"), (euler_yxz, "YXZ"), (euler_yzx, "YZX")):
        np.testing.assert_allclose(f(M), R.as_euler(seq), atol=1e-9)
    x = R.as_quat()
    q = np.concatenate([x[:, 3:], x[:, :3]], axis=1) * np.where(x[:, 3:] < 0, -1.0, 1.0)
    np.testing.assert_allclose(_R_to_quat_wxyz(M), q, atol=1e-12)
    for rv in R.as_rotvec()[:20]:
        np.testing.assert_allclose(exp_so3(rv), Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)


def test_operator_eyes_put_the_sample_over_the_hole_and_never_push_it_sideways_in_it(task):
    from nodes.demonstration.operator import OperatorEyes

    ip = OperatorModel(SUBJECTS[0], "teleoperation", seed=0).intended_path(task)
    eyes = OperatorEyes(ip, task, gain=1.5, delay=0.25, period=0.1)
    grip_offset = np.array([0.0, 0.0004, 0.0])  # the sample sits 0.4 mm off the tool axis in the fingers
    bias = np.array([0.003, -0.002, 0.001])  # where the mapping puts the tool against the operator's intent
    corr, t = np.zeros(3), 0.0
    hist = []
    while t < ip.t_release + 1.0:
        p_int, _ = ip.at(t)
        tcp = p_int + bias + corr  # their hand correction moves the tool
        c = eyes.look(t, tcp, tcp - np.array([0, 0, 0.01]) + grip_offset)
        if c is not None:
            corr = c
        hist.append((t, p_int.copy(), tcp.copy(), corr.copy()))
        t += 0.02
    # just before the release the sample (not the tool) is over the hole: the grip offset is corrected too
    t_hover = max(h[0] for h in hist if h[0] < ip.t_release and h[1][2] > task.T_release[2, 3] + 0.02)
    hover = [h for h in hist if t_hover - 1.0 <= h[0] <= t_hover]
    err = np.mean([h[2] + grip_offset - h[1] for h in hover], axis=0)  # seen sample (x, y), tool z vs intended
    assert np.abs(err[:2]).max() < 2e-4 and abs(err[2]) < 5e-4, err
    # while the sample goes down into the hole the sideways correction is frozen
    r = task.T_release[:3, 3]
    low = [h for h in hist if ip.t_grasp < h[0] < ip.t_release and h[1][2] < r[2] + 0.01
           and np.hypot(*(h[1][:2] - r[:2])) < 0.005]
    assert low and np.ptp([h[3][:2] for h in low], axis=0).max() == 0.0
    # after the release nothing changes
    assert all(np.array_equal(h[3], hist[-1][3]) for h in hist if h[0] > ip.t_release + 0.3)


def test_teach_once_names_what_it_cannot_do(cell):
    from nodes.demonstration.teaching import teach_once

    with pytest.raises(ValueError, match="unknown subject 'nobody'"):
        teach_once(cell, "kinesthetic", "nobody")
    with pytest.raises(ValueError, match="unknown method 'telepathy'"):
        teach_once({"seed": 0, "overrides": {}}, "telepathy", 7)  # a cell section is built; subjects cycle
