"""Teleoperation mapping (IV.A): relative translation, absolute rotation, monotonic aperture, workspace guard,
UR5 limits, and the stop on a stale glove stream. Pure logic against the cell's pinocchio kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nodes.demonstration.teleop import TeleopMapping, TeleopParams, aperture_to_opening
from schemas import EndEffectorTarget, GripperCommand, JointServo, Stop
from schemas.geometry import make_T
from sim.cell import build_cell

MS = 1_000_000


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


def _mapping(cell, **kw):
    m = TeleopMapping(cell, TeleopParams(**kw))
    m.on_joint_states(np.array(cell.params.robot.home_q), 0)
    return m


def _hand(p, R=None):
    return make_T(np.eye(3) if R is None else R, p)


def _by_name(out):
    d = {}
    for name, msg in out:
        d[name] = msg
    return d


def test_aperture_mapping_is_monotonic_and_clipped():
    d = np.sort(np.random.default_rng(0).uniform(-0.05, 0.3, 500))
    o = aperture_to_opening(d, 0.025, 0.095, 0.02, 0.09)
    assert np.all(np.diff(o) >= 0)
    assert o.min() == pytest.approx(0.02) and o.max() == pytest.approx(0.09)
    assert aperture_to_opening(0.06, 0.025, 0.095, 0.02, 0.09) == pytest.approx(0.055)
    with pytest.raises(ValueError):
        aperture_to_opening(0.05, 0.1, 0.05, 0.02, 0.09)


def test_gripper_opening_follows_the_thumb_index_distance(cell):
    m = _mapping(cell)
    openings = []
    for k, dist in enumerate(np.linspace(0.12, 0.01, 30)):
        out = _by_name(m.on_hand(k * 4 * MS, _hand([0.0, -0.3, 0.1]), [0, 0, 0], [dist, 0, 0]))
        openings.append(out["ee_target"].gripper_opening)
        if "gripper" in out:
            assert isinstance(out["gripper"], GripperCommand) and out["gripper"].action == "position"
    assert np.all(np.diff(openings) <= 0)  # closing the pinch closes the gripper
    assert openings[0] == pytest.approx(0.09) and openings[-1] == pytest.approx(0.02)


def test_translation_is_relative_and_rotation_absolute(cell):
    m = _mapping(cell, smoothing_hz=0.0)
    p_tcp0 = m.kin.T_base_tcp(np.array(cell.params.robot.home_q))[:3, 3]
    T_btx = TeleopParams().T_base_tx
    R_hand = Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix()
    out0 = _by_name(m.on_hand(0, _hand([0.1, -0.2, 0.05], R_hand), [0, 0, 0], [0.1, 0, 0]))
    np.testing.assert_allclose(out0["ee_target"].pose.position, p_tcp0, atol=1e-9)  # the anchor
    d = np.array([0.05, -0.03, 0.02])
    out = _by_name(m.on_hand(4 * MS, _hand(np.array([0.1, -0.2, 0.05]) + d, R_hand), [0, 0, 0], [0.1, 0, 0]))
    np.testing.assert_allclose(out["ee_target"].pose.position, p_tcp0 + T_btx[:3, :3] @ d, atol=1e-9)
    R_expect = T_btx[:3, :3] @ R_hand @ TeleopParams().R_hand_tcp
    np.testing.assert_allclose(out["ee_target"].pose.matrix()[:3, :3], R_expect, atol=1e-9)
    # the servo target puts the TCP there, within the UR5's limits
    q = out["servo"].position
    assert isinstance(out["servo"], JointServo)
    assert np.all(q >= cell.joint_position_lower) and np.all(q <= cell.joint_position_upper)
    np.testing.assert_allclose(m.kin.T_base_tcp(q), out["ee_target"].pose.matrix(), atol=2e-4)


def test_workspace_guard_clamps_far_targets(cell):
    m = _mapping(cell, smoothing_hz=0.0)
    m.on_hand(0, _hand([0.0, 0.0, 0.0]), [0, 0, 0], [0.1, 0, 0])
    for k, p in enumerate(([0.0, 0.0, -2.0], [3.0, 0.0, 0.0], [0.0, -3.0, 1.0])):
        out = _by_name(m.on_hand((k + 1) * 4 * MS, _hand(p), [0, 0, 0], [0.1, 0, 0]))
        x = out["ee_target"].pose.position
        assert np.all(x >= np.array(m.p.workspace_min) - 1e-9) and np.all(x <= np.array(m.p.workspace_max) + 1e-9)
        assert np.linalg.norm(x - [0, 0, 0.089]) <= m.p.reach_max + 1e-9
    assert m.clamped == 3
    # a servo target is only ever within the joint limits; an unreachable jump is refused, not sent
    for name, msg in m.on_hand(20 * MS, _hand([0.0, 0.0, -2.0]), [0, 0, 0], [0.1, 0, 0]):
        if name == "servo":
            assert np.all(msg.position >= m.kin.q_lower) and np.all(msg.position <= m.kin.q_upper)


def test_stale_glove_stream_stops_the_robot_and_resumes_without_a_jump(cell):
    m = _mapping(cell, smoothing_hz=0.0)
    for k in range(10):
        m.on_hand(k * 4 * MS, _hand([0.01 * k, 0.0, 0.0]), [0, 0, 0], [0.1, 0, 0])
    last = 9 * 4 * MS
    assert m.on_clock(last + 50 * MS) == []  # 50 ms: not stale yet
    out = m.on_clock(last + 150 * MS)
    assert len(out) == 1 and out[0][0] == "stop" and isinstance(out[0][1], Stop)
    assert "stale" in out[0][1].reason
    assert m.on_clock(last + 300 * MS) == []  # one stop, not a stream of them
    # the operator moved 20 cm while the stream was out; on resume the mapping re-anchors: no jump
    q_now = m.q_target.copy()
    m.on_joint_states(q_now, last + 300 * MS)
    out = _by_name(m.on_hand(last + 320 * MS, _hand([0.29, 0.0, 0.0]), [0, 0, 0], [0.1, 0, 0]))
    np.testing.assert_allclose(out["ee_target"].pose.position, m.kin.T_base_tcp(q_now)[:3, 3], atol=1e-9)
    assert isinstance(out["ee_target"], EndEffectorTarget)
    assert np.max(np.abs(out["servo"].position - q_now)) < 1e-3


def test_frames_already_stale_on_arrival_do_not_drive_the_robot(cell):
    m = _mapping(cell, smoothing_hz=0.0)
    m.on_joint_states(np.array(cell.params.robot.home_q), 10_000 * MS)  # the robot's clock is at 10 s
    assert m.on_hand(2_000 * MS, _hand([0.0, 0.0, 0.0]), [0, 0, 0], [0.1, 0, 0]) == []  # 8 s late
    assert m.late_frames == 1 and not m.engaged
    out = _by_name(m.on_hand(9_990 * MS, _hand([0.0, 0.0, 0.0]), [0, 0, 0], [0.1, 0, 0]))  # fresh
    assert "servo" in out and m.engaged
