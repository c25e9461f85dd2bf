"""The "Z" alignment motion stays in the hole plane and within its bounds; the insertion check."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.master.zmotion import ZMotionSpec, approach_pose, check_insertion, z_bottom_path, z_motion
from schemas.geometry import quat_to_mat


def _tilted_hole():
    T = np.eye(4)
    q = np.array([np.cos(0.15), np.sin(0.15) * 0.6, np.sin(0.15) * 0.8, 0.0])  # ~17 deg tilt
    T[:3, :3] = quat_to_mat(q / np.linalg.norm(q))
    T[:3, 3] = [0.5, -0.2, 0.12]
    return T


def _held():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # object axis against the tool axis
    T[:3, 3] = [0.001, -0.0005, 0.045]
    return T


def test_z_stays_in_hole_plane_and_bounds():
    spec = ZMotionSpec(amplitude=0.003, approach_height=0.01, press_depth=0.004)
    T_hole, T_tcp_obj = _tilted_hole(), _held()
    zm = z_motion(spec, T_hole, np.eye(3), T_tcp_obj, sample_height=0.03)
    # the bottom centre recomputed from the TCP poses, in the hole frame
    T_base_obj = zm.T_base_tcp @ T_tcp_obj
    b_base = T_base_obj[:, :3, 3] - T_base_obj[:, :3, 2] * 0.015
    b = (b_base - T_hole[:3, 3]) @ T_hole[:3, :3]
    assert np.allclose(b, zm.bottom, atol=1e-12)
    assert np.all(np.abs(b[:, :2]) <= spec.amplitude + 1e-12)
    assert b[:, 2].max() == pytest.approx(spec.approach_height) and b[:, 2].min() == pytest.approx(-spec.press_depth)
    # after the descent the search is flat, in the plane offset by the press depth
    search = zm.times > spec.descent_s + 1e-9
    assert np.allclose(b[search, 2], -spec.press_depth, atol=1e-12)
    # the lateral motion during the descent is nil; the Z visits its four corners and ends at the centre
    assert np.allclose(b[~search, :2], 0.0)
    for cx, cy in [(-1, 1), (1, 1), (-1, -1), (1, -1)]:
        assert np.min(np.linalg.norm(b[:, :2] - np.array([cx, cy]) * spec.amplitude, axis=1)) < 1e-12
    assert np.allclose(b[-1], [0.0, 0.0, -spec.press_depth])
    # object axis along the hole axis all along; times increasing, at most 1 / rate_hz apart
    assert np.allclose(T_base_obj[:, :3, 2] @ T_hole[:3, 2], 1.0)
    dt = np.diff(zm.times)
    assert np.all(dt > 0) and dt.max() <= 1.0 / spec.rate_hz + 1e-12
    assert zm.times[-1] == pytest.approx(spec.descent_s + spec.pattern_s)


def test_z_speed_bound_and_bad_spec():
    spec = ZMotionSpec(amplitude=0.003, pattern_s=4.0)
    t, b = z_bottom_path(spec)
    v = np.linalg.norm(np.diff(b, axis=0), axis=1) / np.diff(t)
    assert v.max() <= spec.max_speed
    with pytest.raises(ValueError, match="exceeds max_speed"):
        z_bottom_path(ZMotionSpec(amplitude=0.05, pattern_s=0.5, max_speed=0.05))
    with pytest.raises(ValueError, match="amplitude"):
        ZMotionSpec(amplitude=-0.001)
    with pytest.raises(ValueError, match="press_depth"):
        ZMotionSpec(press_depth=float("nan"))


def test_approach_pose_is_the_z_start():
    spec = ZMotionSpec()
    T_hole, T_tcp_obj = _tilted_hole(), _held()
    zm = z_motion(spec, T_hole, np.eye(3), T_tcp_obj, 0.03)
    assert np.allclose(approach_pose(spec, T_hole, np.eye(3), T_tcp_obj, 0.03), zm.T_base_tcp[0], atol=1e-12)


def test_check_insertion_edges():
    T_hole = _tilted_hole()

    def obj_at(x, y, depth):
        T = T_hole.copy()
        T[:3, 3] = T_hole[:3, :3] @ np.array([x, y, -depth + 0.015]) + T_hole[:3, 3]
        return T

    hr, sr = 0.0151, 0.01475
    tol = hr - sr + 0.0005
    assert check_insertion(obj_at(0.0002, 0.0001, 0.004), T_hole, hr, sr, 0.03).inside
    c = check_insertion(obj_at(tol * 1.01, 0.0, 0.004), T_hole, hr, sr, 0.03)
    assert not c.inside and "off the hole axis" in c.text and c.lateral == pytest.approx(tol * 1.01)
    c = check_insertion(obj_at(0.0, 0.0, 0.001), T_hole, hr, sr, 0.03)
    assert not c.inside and "below the hole plane" in c.text and c.depth == pytest.approx(0.001)
    assert not check_insertion(obj_at(0.0, 0.0, -0.005), T_hole, hr, sr, 0.03).inside  # above the disk


def test_z_motion_on_the_ur5_reaches_every_pose():
    """Against the simulator's cell: a hole of the carrier disk (truth, test only), the UR5's kinematics."""
    from nodes.master.machine import kinematics_ik
    from sim.cell import build_cell
    from sim.kinematics import Kinematics
    from sim.robot import SimRobot

    cell = build_cell()
    kin = Kinematics(cell)
    tr = SimRobot(cell).truth()
    p = tr.hole_poses[0]
    T_hole = np.eye(4)
    T_hole[:3, :3], T_hole[:3, 3] = quat_to_mat(p[3:]), p[:3]
    T_tcp_obj = np.eye(4)
    T_tcp_obj[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_tcp_obj[:3, 3] = [0.0, 0.0, 0.02]
    spec = ZMotionSpec()
    zm = z_motion(spec, T_hole, np.eye(3), T_tcp_obj, 0.03)
    start = kin.ik(zm.T_base_tcp[0], np.asarray(cell.params.robot.home_q), max_iterations=2000)
    assert start.success
    q = kinematics_ik(kin)(zm.T_base_tcp, start.q)
    T_fk = np.array([kin.T_base_tcp(qi) for qi in q])
    assert np.abs(T_fk[:, :3, 3] - zm.T_base_tcp[:, :3, 3]).max() < 2e-4
    assert np.abs(np.diff(q, axis=0)).max() < 0.05  # no branch flips along the Z


def test_straight_line_approach_rests_at_both_ends_within_its_speeds():
    from nodes.master.zmotion import straight_line
    from scipy.spatial.transform import Rotation

    T0, T1 = np.eye(4), np.eye(4)
    T0[:3, 3], T1[:3, 3] = [0.4, 0.1, 0.2], [0.43, 0.06, 0.17]
    T1[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix()
    t, T = straight_line(T0, T1, speed=0.02, rate_hz=25.0, angular_speed=0.5)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0) and np.array_equal(T[0], T0) and np.array_equal(T[-1], T1)
    p = T[:, :3, 3]
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)
    assert v.max() <= 0.02 * 1.01 and v[0] < 0.1 * v.max() and v[-1] < 0.1 * v.max()
    # straight: every knot on the segment from start to end
    d = (p - p[0]) @ (p[-1] - p[0]) / np.sum((p[-1] - p[0]) ** 2)
    assert np.allclose(p, p[0] + d[:, None] * (p[-1] - p[0]), atol=1e-12)
    assert t[-1] == pytest.approx(1.875 * np.linalg.norm(p[-1] - p[0]) / 0.02)


def test_an_object_frame_pointing_down_its_axis_puts_the_bottom_at_the_lower_end():
    # the demonstrated object frame is TCP-aligned: its z points along the tool, down into the hole. The bottom
    # is still the lower end: the Z keeps it above the plane until the descent, and the check measures it
    from sim.kinematics import rot_x

    spec = ZMotionSpec(amplitude=0.003, approach_height=0.01, press_depth=0.0006)
    T_hole = np.eye(4)
    T_hole[:3, 3] = [0.5, -0.2, 0.197]
    h = 0.038
    for R in (np.eye(3), rot_x(np.pi)):  # axis up / axis down: the same cylinder
        zm = z_motion(spec, T_hole, R, np.eye(4), sample_height=h)
        assert np.allclose(zm.T_hole_obj[0, :3, 3], [0.0, 0.0, 0.01 + h / 2])  # centre h/2 above the bottom
        T_obj = T_hole.copy()
        T_obj[:3, :3] = R
        T_obj[:3, 3] += [0.0, 0.0, h / 2 - 0.005]  # bottom 5 mm deep in the hole
        c = check_insertion(T_obj, T_hole, 0.0151, 0.01475, h, min_depth=0.003)
        assert c.inside and abs(c.depth - 0.005) < 1e-9, c.text


def _scene(top_z: float, offset_xy=(0.0, 0.0), r_s: float = 0.01475, r_h: float = 0.0151):
    """Points (hole frame = base here) of the disk top around a hole and of a sample's top face at ``top_z``."""
    g = np.mgrid[-0.04:0.04:0.001, -0.04:0.04:0.001].reshape(2, -1).T
    disk = g[np.hypot(*g.T) > r_h]
    face = g[np.hypot(g[:, 0] - offset_xy[0], g[:, 1] - offset_xy[1]) < r_s]
    return np.vstack([np.c_[disk, np.zeros(len(disk))], np.c_[face, np.full(len(face), top_z)]])


def test_a_released_sample_is_in_the_hole_when_its_top_face_stands_lower_than_on_the_disk():
    from nodes.master.zmotion import released_in_hole

    h = 0.038
    T = np.eye(4)
    inside = released_in_hole(_scene(h - 0.016), T, 0.0151, 0.01475, h)  # sunk 16 mm into the hole
    assert inside.inside and abs(inside.depth - 0.016) < 1e-3, inside.text
    on_top = released_in_hole(_scene(h, (0.008, 0.0)), T, 0.0151, 0.01475, h)  # stands on the disk beside it
    assert not on_top.inside and "on the disk" in on_top.text
    askew = released_in_hole(_scene(h - 0.016, (0.006, 0.0)), T, 0.0151, 0.01475, h)  # beyond the face margin
    assert not askew.inside and "off the hole axis" in askew.text
    empty = released_in_hole(_scene(-1.0), T, 0.0151, 0.01475, h)  # nothing above the plane
    assert not empty.inside and "nothing seen" in empty.text
