"""Is the peg-in-hole task feasible in the default cell? (`sim.reach`: vertical insertion clearance to the head.)

The requirement on the default cell (`sim.cell.MachineParams` defaults): for every hole at any disk angle (one
hole pitch swept, the disk being 6-fold symmetric) a vertical insertion of a held sample clears the machine head
by >= 10 mm at some tool yaw, in the arm configuration the IK picks from home, with no other counted contact; and
the hole is seen by both imagers of the eye-in-hand D435 (ray check against the MuJoCo geometry, as the
perception benchmark's truth) along a vertical approach above it, at the yaw of the insertion's neighbourhood.
"""

import numpy as np
import pytest

from schemas.geometry import make_T, rot_z

from sim.cell import CellParams, MachineParams, build_cell
from sim.reach import InsertionChecker, R_DOWN

MARGIN = 0.010  # [m] required distance from the machine head
ANGLES = np.linspace(0.0, 2 * np.pi / 6, 4, endpoint=False)  # one hole pitch covers every disk angle (6 holes)
DISTANCES = (0.35, 0.25)  # [m] along the line of sight to the hole, far to near. From 0.45 m (the perception
# bench's farthest view) the UR5 cannot put the camera over the far-side holes with the tool vertical (IK fails at
# every yaw, whatever the head), so that distance is not part of the cell's requirement.


@pytest.fixture(scope="module")
def default_sweep():
    cell = build_cell(seed=0)
    return InsertionChecker(cell, n_yaws=24).sweep(ANGLES)


def test_head_distance_agrees_with_the_collision_model():
    # two independent measures of the same pose: mj_geomDistance to the head geoms and CollisionModel's contacts.
    # The old low head (spindle down to the disk) is penetrated at every hole.
    cell = build_cell(CellParams(machine=MachineParams(head_clearance=0.135, spindle_length=0.1345,
                                                       column_size=(0.06, 0.08, 0.42))), seed=0)
    res = InsertionChecker(cell, n_yaws=12).sweep([0.0])
    assert all(r.q is not None and r.clearance < -2e-3 for r in res)
    assert not any(r.collision_free for r in res)


def test_far_head_makes_the_near_holes_clear():
    # sanity of the measure: a head far away (raised, thin) leaves the holes on the robot's side of the disk clear
    cell = build_cell(CellParams(machine=MachineParams(head_clearance=0.45, spindle_radius=0.005)), seed=0)
    ch = InsertionChecker(cell, n_yaws=12)
    c = np.array(cell.params.machine.center_xy)
    res = ch.sweep([0.0])
    near = [r for r in res
            if np.dot(cell.hole_poses(0.0)[r.hole][:2, 3] - c, -c) > 0]  # holes facing the robot base
    assert near and all(r.clearance > MARGIN and r.collision_free for r in near)


def test_vertical_insertion_is_feasible_for_every_hole_and_disk_angle(default_sweep):
    bad = [(r.hole, round(r.disk_angle, 3), round(1e3 * r.clearance, 1)) for r in default_sweep
           if not (r.clearance >= MARGIN and r.collision_free)]
    assert not bad, f"(hole, disk angle rad, clearance mm) below {MARGIN * 1e3} mm: {bad}"


def test_every_hole_is_visible_from_a_vertical_approach_above_it(default_sweep):
    from nodes.perception.scenes import SimViews, hole_visible

    cell = build_cell(seed=0)
    sv = SimViews(cell)
    ch = InsertionChecker(cell, n_yaws=24)
    fx, fy, ccx, ccy, w, h = sv.intrinsics
    ray = np.array([0.0, (0.27 * h - ccy) / fy, 1.0])  # the hole in the upper middle (the fingers fill the rest)
    r_hole = cell.params.machine.hole_diameter / 2
    opening = ch.opening
    try:
        blind = []
        for r in default_sweep:
            H = cell.hole_poses(r.disk_angle)[r.hole]
            ok = False
            for yaw in np.concatenate([[r.yaw], ch.yaws]):  # the insertion's yaw first, then any other
                R_bo = _R_base_optical(cell, yaw)
                views = []
                for d in DISTANCES:  # distances [m] along the line of sight, far to near
                    p = H[:3, 3] - d * (R_bo @ ray) / np.linalg.norm(ray)
                    q = sv.ik_optical(make_T(R_bo, p), views[-1] if views else None)
                    if q is None:
                        break
                    qpos = sv.scene_qpos(q, opening, disk_angle=r.disk_angle, held=(ch.sample, ch.T_tcp_sample))
                    right = p + R_bo[:, 0] * sv.cam.baseline_m
                    if not (hole_visible(sv, qpos, p, H, r_hole) and hole_visible(sv, qpos, right, H, r_hole)):
                        break
                    views.append(q)
                if len(views) == len(DISTANCES):
                    ok = True
                    break
            if not ok:
                blind.append((r.hole, round(r.disk_angle, 3)))
        assert not blind, f"(hole, disk angle) with no vertical approach seeing the hole: {blind}"
    finally:
        sv.close()


def _R_base_optical(cell, yaw: float) -> np.ndarray:
    """R_base_optical with the tool vertical (pointing down) at ``yaw`` [rad] about base z."""
    R_base_tcp = R_DOWN @ rot_z(yaw)
    return R_base_tcp @ (np.linalg.inv(cell.T_flange_tcp) @ cell.T_flange_optical)[:3, :3]
