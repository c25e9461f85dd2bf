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
    _, _, _, T_ts, frames = held_scene[:5]
    tr = tracker_parts()
    tr.reset(T_ts @ make_T(rot_x(math.radians(20.0)), (0.008, 0.0, 0.0)))
    r = tr.update(frames[0].points, OPENING)
    assert r.reinitialised and r.ok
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
