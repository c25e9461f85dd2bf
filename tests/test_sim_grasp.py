"""Adaptive gripper vs the sim's ground truth: the same tray sample grasped from slightly different approach poses.

The cell's issue asks for "pre-shaped compliant fingers that conform to the cylinder (the grasp pose of the sample
in the fingers varies a little from grasp to grasp, as with the real adaptive gripper)". Each grasp here starts from
a fresh `SimRobot` of the same cell (same seed), places the TCP off the sample's axis by a few mm across the closing
direction (TCP x, the pads' V centres there) and/or along it (TCP y, the coupled fingers centre there), optionally
with a small yaw, descends in a straight line, closes, lifts 5 cm and reads the in-hand pose
``T_tcp_sample = inv(T_base_tcp) @ T_base_sample`` from `SimRobot.ee_pose` and `SimRobot.truth`.

What the cell does (seed 0, sample 4, the six approaches below): every grasp holds and lifts the sample; the V
pads centre it across the closing axis and the coupled fingers along it (a constant ~0.2 mm residual: the soft
finger coupling leaves one finger slightly more open under the grip force); the in-hand pose varies by ~0.1 mm
from grasp to grasp with the approach, and a held sample does not creep through the pads. Both of the last depend
on MuJoCo's no-slip solver (`ContactParams.noslip_iterations`): without it the sample slides into one
equilibrium (spread < 1 um) and then creeps down at ~0.3 mm/s.

Deterministic (fixed seeds, no wall clock), about 2-3 s on 2 cores: the six grasps run once per module.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pytest

from sim.cell import build_cell
from sim.kinematics import T_from_pose, inv_T, make_T, rot_z
from sim.robot import SimRobot

CELL_SEED = 0
SAMPLE = 4  # middle sample of the back row
R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool pointing down; TCP y (closing axis) along base -y at zero yaw
LIFT = 0.05  # [m]
GRIP_FORCE = 25.0  # [N]
# (dx across the closing axis, dy along it) [m] of the TCP from the sample's axis, in TCP axes, and a yaw [rad]
APPROACHES = (
    (0.0, 0.0, 0.0),
    (0.002, 0.0, 0.0),
    (-0.002, 0.0, 0.0),
    (0.0, 0.002, 0.0),
    (0.0, -0.002, 0.0),
    (0.001, -0.001, np.radians(5.0)),
)
HOLD_STEPS = 1000  # 2 s of holding the lifted sample (creep check, first grasp only)


@dataclass(frozen=True)
class Grasp:
    """One scripted grasp. Positions/poses in the TCP frame [m]: p_before is the sample's position just before
    closing (about minus the approach offset), T_tcp_sample its pose 0.5 s after the lift ends, T_tcp_sample_held
    2 s later (first grasp only, else None). grasped_* / stopped: the held sample's name / the stop reason, or ""."""

    approach: tuple[float, float, float]
    stopped_before_close: bool
    grasped_before_close: bool
    grasped_after_close: str
    opening: float
    grasped_after_lift: str
    stopped: str
    sample_rise: float
    tcp_rise: float
    p_before: np.ndarray
    T_tcp_sample: np.ndarray
    T_tcp_sample_held: np.ndarray | None
    warnings: dict


def _T_tcp_sample(robot: SimRobot) -> np.ndarray:
    return inv_T(robot.ee_pose().tcp.matrix()) @ T_from_pose(robot.truth().sample_poses[SAMPLE])


def _tilt_deg(T_tcp_sample: np.ndarray) -> float:
    """Angle between the sample's (symmetric) cylinder axis and the tool axis [deg]."""
    return float(np.degrees(np.arccos(np.clip(abs(T_tcp_sample[2, 2]), -1.0, 1.0))))


def _run(robot: SimRobot, ts: np.ndarray, P: np.ndarray) -> None:
    robot.set_trajectory(ts, P)  # validated against the position/velocity/acceleration limits (else raises)
    while robot.status().mode == "trajectory":
        robot.step()
    robot.step(50)


def _move_joint(robot: SimRobot, T_goal: np.ndarray, duration: float, n: int = 21) -> None:
    """Free-space move: IK for the goal, quintic joint-space profile."""
    q0 = robot.reference()[0]
    res = robot.kinematics.ik(T_goal, q0)
    assert res.success, res
    s = np.linspace(0.0, 1.0, n)
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    _run(robot, s * duration, q0 + np.outer(b, res.q - q0))


def _move_linear(robot: SimRobot, T_goal: np.ndarray, duration: float, n: int = 21) -> None:
    """Straight-line TCP move at the goal's orientation (descend / lift): IK at each knot of a quintic profile,
    seeded with the previous knot."""
    kin = robot.kinematics
    q = robot.reference()[0]
    p0, p1 = kin.T_base_tcp(q)[:3, 3], T_goal[:3, 3]
    s = np.linspace(0.0, 1.0, n)
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    P = [q]
    for bk in b[1:]:
        res = kin.ik(make_T(T_goal[:3, :3], p0 + bk * (p1 - p0)), P[-1])
        assert res.success, res
        P.append(res.q)
    _run(robot, s * duration, np.array(P))


def _grasp(cell, approach, hold: bool) -> Grasp:
    dx, dy, yaw = approach
    robot = SimRobot(cell, seed=0)
    robot.step(25)  # let the samples settle on the tray
    h = cell.sample_heights[SAMPLE]
    c = robot.truth().sample_poses[SAMPLE][:3]
    z = cell.params.tray.plate_size[2] + h - min(0.012, h - 0.0165)  # pads' centre 12 mm below the top (or lower)
    R = R_DOWN @ rot_z(yaw)
    p = np.array([c[0], c[1], z]) + R @ np.array([dx, dy, 0.0])
    robot.gripper(0.05)
    _move_joint(robot, make_T(R, p + [0.0, 0.0, 0.08]), 2.0)
    _move_linear(robot, make_T(R, p), 1.0)
    stopped_before = robot.status().stopped
    grasped_before = robot.gripper_state().grasped
    p_before = _T_tcp_sample(robot)[:3, 3]
    robot.gripper("close", force=GRIP_FORCE)
    robot.step(500)
    gs = robot.gripper_state()
    z_sample, z_tcp = robot.truth().sample_poses[SAMPLE][2], robot.ee_pose().tcp.position[2]
    _move_linear(robot, make_T(R, p + [0.0, 0.0, LIFT]), 1.0)
    robot.step(200)
    T_ts = _T_tcp_sample(robot)
    gs_lift = robot.gripper_state()
    sample_rise = robot.truth().sample_poses[SAMPLE][2] - z_sample
    tcp_rise = robot.ee_pose().tcp.position[2] - z_tcp
    T_held = None
    if hold:
        robot.step(HOLD_STEPS)
        T_held = _T_tcp_sample(robot)
    return Grasp(approach, stopped_before, grasped_before, gs.object if gs.grasped else "", gs.opening,
                 gs_lift.object if gs_lift.grasped else "", robot.status().reason if robot.status().stopped
                 else "", float(sample_rise), float(tcp_rise), p_before, T_ts, T_held, robot.warnings())


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=CELL_SEED)


@pytest.fixture(scope="module")
def grasps(cell) -> list[Grasp]:
    return [_grasp(cell, a, hold=(i == 0)) for i, a in enumerate(APPROACHES)]


def _describe(gr: list[Grasp]) -> str:
    return "\n".join(f"approach {np.round(np.array(g.approach[:2]) * 1e3, 1)} mm yaw {np.degrees(g.approach[2]):.0f} "
                     f"deg: p_tcp_sample {np.round(g.T_tcp_sample[:3, 3] * 1e3, 4)} mm, "
                     f"tilt {_tilt_deg(g.T_tcp_sample):.3f} deg" for g in gr)


def test_every_grasp_holds_the_sample_and_lifts_it(grasps, cell):
    name = cell.sample_body_names[SAMPLE]
    for g in grasps:
        assert not g.stopped_before_close and not g.grasped_before_close, g
        assert g.grasped_after_close == name, g
        assert 0.030 < g.opening < 0.035, g  # on the sample, not at the fingers' closed stop
        assert g.grasped_after_lift == name and g.stopped == "", g
        assert g.tcp_rise == pytest.approx(LIFT, abs=1e-3), g
        assert abs(g.sample_rise - g.tcp_rise) < 1e-3, g  # lifted with the gripper (see the creep test)
        assert g.warnings == {}, g


def test_the_fingers_centre_the_sample(grasps):
    """The V pads centre the cylinder across the closing axis (TCP x), the coupled fingers along it (TCP y): the
    residual offset is well below the offset the sample had just before closing."""
    checked = 0
    for g in grasps:
        for axis in (0, 1):
            before, after = abs(g.p_before[axis]), abs(g.T_tcp_sample[axis, 3])
            if before > 0.9e-3:
                assert after < 0.4 * before, (axis, g.approach, g.p_before, g.T_tcp_sample[:3, 3])
                checked += 1
            else:
                assert after < 0.5e-3, (axis, g.approach, g.T_tcp_sample[:3, 3])
    assert checked == 6  # the off-centre approaches really were off-centre (4 single-axis, 1 on both axes)


def test_the_in_hand_pose_stays_close_from_grasp_to_grasp(grasps):
    P = np.array([g.T_tcp_sample[:3, 3] for g in grasps])
    spread = max(np.linalg.norm(a - b) for a, b in combinations(P, 2))
    assert spread < 3e-3, _describe(grasps)
    assert max(_tilt_deg(g.T_tcp_sample) for g in grasps) < 3.0, _describe(grasps)


def test_the_in_hand_pose_varies_from_grasp_to_grasp(grasps):
    P = np.array([g.T_tcp_sample[:3, 3] for g in grasps])
    spread = max(np.linalg.norm(a - b) for a, b in combinations(P, 2))
    assert spread > 0.05e-3, f"spread {spread * 1e3:.5f} mm\n{_describe(grasps)}"


def test_a_held_sample_does_not_slip_in_the_fingers(grasps):
    g = grasps[0]
    slip = np.linalg.norm(g.T_tcp_sample_held[:3, 3] - g.T_tcp_sample[:3, 3])
    assert slip < 0.05e-3, f"slipped {slip * 1e3:.3f} mm in {HOLD_STEPS} steps"
