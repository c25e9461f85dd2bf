"""Obstacle map (nodes.perception.occupancy) from rendered, gripper-filtered D435 views, and the messages the
perception results become."""

import numpy as np
import pytest

from nodes.perception.convert import hole_estimate_msg, object_pose_msg, occupancy_msg
from nodes.perception.gripper_filter import GripperFilter
from nodes.perception.hole import NO_PLANE, HoleResult, transform_points
from nodes.perception.occupancy import OccupancyMap, OccupancyParams
from nodes.perception.scenes import SimViews, optical_pose_looking_at, tool_down_R
from nodes.perception.tracker import TrackResult
from schemas import decode, encode
from sim.cell import build_cell


@pytest.fixture(scope="module")
def views():
    cell = build_cell(seed=4)
    sv = SimViews(cell, mode="424x240", stride=2)
    rng = np.random.default_rng(0)
    gf = GripperFilter(cell)
    out = []
    centre = np.array([0.3, 0.1, 0.0])
    for yaw in (0.3, 0.5):
        q = sv.ik_optical(optical_pose_looking_at(cell, centre, 0.5, tool_down_R(yaw)))
        assert q is not None
        f = sv.render(sv.scene_qpos(q, 0.0341), rng)
        keep = gf.mask(f.points, 0.0341)
        P = transform_points(f.T_base_optical, f.points[keep])
        out.append((P, f.T_base_optical[:3, 3]))
    sv.close()
    return cell, out


def test_map_merges_views_and_marks_only_seen_surfaces(views):
    _, vs = views
    m = OccupancyMap(OccupancyParams(voxel_size=0.01, min_hits=2))
    m.integrate(vs[0][0], vs[0][1])
    assert len(m.centers()) == 0  # one view is not enough with min_hits = 2
    m.integrate(vs[1][0], vs[1][1])
    C = m.centers().astype(float)
    assert len(C) > 100 and m.views == 2
    # every occupied voxel holds a measured point of both views
    for P, _ in vs:
        idx = np.floor((P - m.lo) / m.params.voxel_size).astype(np.int64)
        seen = {tuple(i) for i in idx}
        cidx = np.floor((C - m.lo) / m.params.voxel_size).astype(np.int64)
        assert all(tuple(i) in seen for i in cidx)
    assert m.occupied(C).all()
    assert not m.occupied(C + np.array([0.0, 0.0, 0.3])).all()
    assert not m.occupied(np.array([[5.0, 5.0, 5.0]])).any()  # outside the bounds
    m.clear()
    assert len(m.centers()) == 0 and not m.occupied(C).any()


def test_messages_round_trip(views):
    _, vs = views
    m = OccupancyMap(OccupancyParams(min_hits=1))
    m.integrate(vs[0][0])
    msg = decode(encode(occupancy_msg(m, 5)))
    assert msg.centers.shape == (len(m.centers()), 3) and msg.views == 1 and msg.header.frame_id == "base"
    r = HoleResult(found=False, T_base_hole=np.eye(4), reason=NO_PLANE)
    h = decode(encode(hole_estimate_msg(r, 7)))
    assert (h.found, h.reason, h.views, h.fused) == (False, NO_PLANE, 0, False)
    t = decode(encode(object_pose_msg(TrackResult(False, None, 0.0, float("nan"), "lost", 12), 9, "sample_1")))
    assert (t.tracking, t.mode, t.points, t.object) == (False, "lost", 12, "sample_1")
    with pytest.raises(ValueError):
        m.integrate(np.zeros((4, 2)))
