"""Gripper filter and in-hand tracker against the simulator's truth, on D435 frames of the depth camera's renderer
(424x240, every pixel: the only mode whose Min-Z, 105 mm, lets the camera see a held sample at all)."""

import math

import numpy as np
import pytest

from nodes.perception.gripper_filter import Box, FilterParams, GripperFilter, gripper_primitives
from nodes.perception.hole import transform_points
from nodes.perception.scenes import SimViews, gripper_body_ids, held_pose, optical_pose_looking_at, point_bodies, \
    tool_down_R
from nodes.perception.tracker import InHandTracker, TrackerParams, cylinder_model, pose_errors
from sim.cell import build_cell
from sim.kinematics import make_T, rot_x

OPENING = 0.0341


@pytest.fixture(scope="module")
def held_scene():
    cell = build_cell(seed=2)
    sv = SimViews(cell, mode="424x240", stride=1)
    k = int(np.argmax(cell.sample_heights))
    name, h = cell.sample_body_names[k], float(cell.sample_heights[k])
    rng = np.random.default_rng(3)
    T_ts = held_pose(rng, z_range=(0.030 - h / 2, 0.032 - h / 2))
    q = sv.ik_optical(optical_pose_looking_at(cell, np.array([0.3, 0.15, 0.0]), 0.4, tool_down_R(0.4)))
    assert q is not None
    frames = [sv.render(sv.scene_qpos(q, OPENING, held=(name, T_ts)), rng) for _ in range(3)]
    labels = point_bodies(sv, frames[0])
    grip_ids = gripper_body_ids(sv, name)
    sample_id = sv.model.body(name).id
    sv.close()
    return cell, name, h, T_ts, frames, labels, grip_ids, sample_id


def test_gripper_filter_removes_the_held_sample_and_nothing_else(held_scene):
    cell, _, h, T_ts, frames, labels, grip_ids, sample_id = held_scene
    f = frames[0]
    on_gripper = np.isin(labels, grip_ids)
    assert (labels == sample_id).sum() > 50  # the held sample is in view
    gf = GripperFilter(cell)
    for removed in (gf.removed(f.points, OPENING), gf.removed(f.points, OPENING, T_tcp_object=T_ts, object_height=h)):
        assert np.all(removed[on_gripper])
        assert not np.any(removed[~on_gripper])
    kept = gf(f.points, OPENING)
    assert len(kept) == np.count_nonzero(~on_gripper)


def test_gripper_filter_follows_the_opening(held_scene):
    cell = held_scene[0]
    gf = GripperFilter(cell, FilterParams(held=False))
    for opening in (0.03, 0.08):
        plates = [p for p in gripper_primitives(cell, opening, params=gf.params)
                  if isinstance(p, Box) and abs(p.half[1] - cell.params.gripper.finger_thickness / 2) < 1e-12]
        assert len(plates) == 2
        u = np.random.default_rng(0).uniform(-1, 1, (50, 3))
        u[:, 2] = np.abs(u[:, 2])  # the plates' lower halves (their tops touch the housing, which never moves)
        P_f = np.vstack([p.center + u * p.half for p in plates])
        P_o = transform_points(np.linalg.inv(cell.T_flange_optical), P_f)
        assert gf.removed(P_o, opening).all()
        other = 0.08 if opening == 0.03 else 0.03
        assert not gf.removed(P_o, other).any()  # the fingers are elsewhere at the other opening
    with pytest.raises(ValueError):
        gf.removed(np.zeros((3, 2)), 0.03)


@pytest.fixture(scope="module")
def tracker_parts(held_scene):
    cell, _, h, *_ = held_scene
    mp, mn = cylinder_model(cell.params.tray.sample_diameter / 2, h, 0.001)
    return lambda seed=0: InHandTracker(cell, mp, mn, TrackerParams(object_height=h, seed=seed))


def test_tracker_global_then_icp_matches_truth(held_scene, tracker_parts):
    cell, name, h, T_ts, frames = held_scene[:5]
    tr = tracker_parts()
    modes = []
    for f in frames:
        r = tr.update(f.points, OPENING)
        assert r.ok, r
        e, a = pose_errors(r.T_tcp_object, T_ts)
        assert e < 1.0e-3 and a < math.radians(2.0)
        assert r.fitness >= 0.6 and r.rmse < 1.5e-3
        modes.append(r.mode)
    assert modes[0] == "global" and modes[1:] == ["icp", "icp"]


def test_tracker_recovers_from_a_wrong_initial_pose(held_scene, tracker_parts):
    """8 mm and 20 degrees off: ICP's basin (its model KD-tree reused, the turn about the axis left out) takes it
    back; 25 mm off and tilted 45 degrees, out of its reach: the global registration does."""
    _, _, _, T_ts, frames = held_scene[:5]
    for wrong, global_ in ((make_T(rot_x(math.radians(20.0)), (0.008, 0.0, 0.0)), None),
                           (make_T(rot_x(math.radians(45.0)), (0.025, 0.0, 0.0)), True)):
        tr = tracker_parts()
        tr.reset(T_ts @ wrong)
        r = tr.update(frames[0].points, OPENING)
        assert r.ok and (global_ is None or r.reinitialised == global_)
        e, a = pose_errors(r.T_tcp_object, T_ts)
        assert e < 1.0e-3 and a < math.radians(2.0)


def test_tracker_is_deterministic_and_says_when_it_sees_nothing(held_scene, tracker_parts):
    frames = held_scene[4]
    a = tracker_parts(seed=5).update(frames[0].points, OPENING)
    b = tracker_parts(seed=5).update(frames[0].points, OPENING)
    assert np.array_equal(a.T_tcp_object, b.T_tcp_object)
    r = tracker_parts().update(np.zeros((0, 3), np.float32), OPENING)
    assert (r.ok, r.mode, r.T_tcp_object) == (False, "no_points", None)


def test_gripper_filter_constants_are_cached_per_opening_and_not_shared():
    """`GripperFilter` keeps its per-opening primitives and occluders: the same arrays again, new ones for
    another opening, and a caller's edit of what it got does not change the next frame's."""
    cell = build_cell(seed=0)
    gf = GripperFilter(cell)
    a, b = gf.occluders(0.03), gf.occluders(0.03)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    a[0][:] = 0.0
    assert not np.array_equal(gf.occluders(0.03)[0], a[0])
    assert not all(np.array_equal(x, y) for x, y in zip(b, gf.occluders(0.02)))
    P = np.random.default_rng(0).uniform(-0.1, 0.1, (2000, 3)).astype(np.float32) + [0, 0, 0.15]
    assert np.array_equal(gf.removed(P, 0.03), GripperFilter(cell).removed(P, 0.03))


def test_point_to_plane_icp_recovers_a_known_motion_and_leaves_the_turn_about_the_axis():
    """`PointToPlaneICP` on the model's own points moved by a known small motion: back to it within a micrometre,
    up to the cylinder's unobservable turn about its axis; axisymmetric, that turn is not solved for at all: points
    only turned about the axis are left where they are."""
    from nodes.perception.tracker import PointToPlaneICP
    from sim.kinematics import rot_y, rot_z
    P, N = cylinder_model(0.01475, 0.04, 0.001)
    side = P[(P[:, 0] > 0) & (np.abs(P[:, 2]) < 0.019)]  # a camera's view: one side, and the bottom rim
    src_model = np.vstack([side, P[(P[:, 2] < -0.0199) & (P[:, 0] > 0)]])
    T_true = make_T(rot_x(0.02) @ rot_y(-0.015), (0.0008, -0.0005, 0.0003))  # model <- source
    src = (src_model - T_true[:3, 3]) @ T_true[:3, :3]  # source points: the model points seen through T_true
    for axisym in (False, True):
        icp = PointToPlaneICP(P, N, axisymmetric=axisym)
        r = icp.align(src, np.eye(4), 0.003, 50, 1e-9, 1e-9)
        assert r.fitness == 1.0 and r.inlier_rmse < 1e-5
        E = r.transformation @ np.linalg.inv(T_true)  # at most a turn about the model's axis (unobservable)
        assert np.linalg.norm(E[:3, 3]) < 1e-6 and E[2, 2] > np.cos(1e-6)
    icp = PointToPlaneICP(P, N, axisymmetric=True)
    na = int(round(2 * math.pi * 0.01475 / 0.001))  # the model's side points around its axis
    turned = side @ rot_z(2 * math.pi * 5 / na)[:3, :3].T  # turned about the axis onto model points: nothing to do
    r = icp.align(turned, np.eye(4), 0.003, 50)
    np.testing.assert_allclose(r.transformation, np.eye(4), atol=1e-9)
    assert r.iterations == 1


def test_tracker_keeps_the_pose_while_the_sample_nears_the_disk():
    """The held sample lowered over a hole of the carrier disk, its bottom 40 mm down to 4 mm above the disk's
    face: the tracker keeps the pose within 1 mm and 2 degrees on every frame (the disk's points beside and
    below the sample pull neither ICP nor the axial fix; before, it gave poses about 20 mm off here)."""
    from nodes.perception.scenes import tool_vertical_q
    cell = build_cell(seed=101)
    sv = SimViews(cell, mode="424x240", stride=1)
    try:
        rng = np.random.default_rng(1)
        k = int(np.argmax(cell.sample_heights))
        name, h = cell.sample_body_names[k], float(cell.sample_heights[k])
        r_s = cell.params.tray.sample_diameter / 2
        opening = 2 * r_s / math.sin(cell.params.gripper.pad_half_angle)
        T_ts = held_pose(rng, z_range=(0.027 - h / 2, 0.035 - h / 2))
        holes = cell.hole_poses()
        hole = holes[rng.integers(len(holes))]
        yaw = rng.uniform(-np.pi, np.pi)
        mp, mn = cylinder_model(r_s, h, 0.001)
        tr = InHandTracker(cell, mp, mn, TrackerParams(object_height=h, focal_px=sv.intrinsics[0], seed=1))
        for gap in (0.04, 0.015, 0.008, 0.004):
            q = tool_vertical_q(sv, hole, gap + T_ts[2, 3] + h / 2, 0.0, yaw)[0]
            for _ in range(2):
                r = tr.update(sv.render(sv.scene_qpos(q, opening, held=(name, T_ts)), rng).points, opening)
                assert r.ok, (gap, r)
                e, a = pose_errors(r.T_tcp_object, T_ts)
                assert e < 1.0e-3 and a < math.radians(2.0), (gap, e, a)
    finally:
        sv.close()
