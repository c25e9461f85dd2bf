"""The master's Z motion and release in MuJoCo, judged by the simulator's ground truth (test only).

A tray sample is grasped (the scripted grasp of tests/test_sim_grasp.py), brought above a carrier-disk hole whose
estimate is off by 0.5 mm, the Z runs in the estimated hole plane with the master's default parameters, the gripper
opens, and the sample must lie in the hole. The machine's head is raised in this cell (``head_clearance``) so the
scripted approach needs no planner; the Z, the contact rule and the release are the cell's own.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nodes.master.machine import MasterParams, kinematics_ik
from nodes.master.zmotion import approach_pose, check_insertion, z_motion
from sim.cell import CellParams, build_cell
from sim.kinematics import T_from_pose, make_T, rot_z
from sim.robot import SimRobot
from tests.test_sim_grasp import R_DOWN, SAMPLE, _move_joint, _move_linear, _T_tcp_sample

HOLE = 3  # a hole of seed 0 reachable from above with the tool yawed radially


@pytest.mark.slow
def test_z_then_release_inserts_the_sample_despite_a_small_estimate_error():
    p = MasterParams()
    cp = CellParams()
    cell = build_cell(dataclasses.replace(cp, machine=dataclasses.replace(cp.machine, head_clearance=0.45)), seed=0)
    robot = SimRobot(cell, seed=0)
    robot.step(25)
    h = cell.sample_heights[SAMPLE]
    c = robot.truth().sample_poses[SAMPLE][:3]
    g = np.array([c[0], c[1], cell.params.tray.plate_size[2] + h - min(0.012, h - 0.0165)])
    robot.gripper(0.05)
    _move_joint(robot, make_T(R_DOWN, g + [0, 0, 0.08]), 2.0)
    _move_linear(robot, make_T(R_DOWN, g), 1.0)
    robot.gripper("close", force=25.0)
    robot.step(500)
    _move_linear(robot, make_T(R_DOWN, g + [0, 0, 0.25]), 2.0)
    assert robot.gripper_state().grasped
    T_tcp_obj = _T_tcp_sample(robot)  # what the tracker would report
    T_hole_true = T_from_pose(robot.truth().hole_poses[HOLE])
    T_hole = T_hole_true.copy()
    T_hole[:3, 3] += T_hole_true[:3, :3] @ np.array([0.0005, 0.0, 0.0])  # the estimate, 0.5 mm off
    radial = T_hole_true[:2, 3] - np.asarray(cell.params.machine.center_xy)
    R_tool = R_DOWN @ rot_z(float(np.arctan2(radial[1], radial[0])) - np.pi / 2)
    R_hole_obj = T_hole[:3, :3].T @ R_tool @ T_tcp_obj[:3, :3]
    goal = approach_pose(p.zspec, T_hole, R_hole_obj, T_tcp_obj, h)
    _move_joint(robot, make_T(goal[:3, :3], goal[:3, 3] + [0, 0, 0.03]), 3.0)
    _move_linear(robot, goal, 1.5)
    assert not robot.status().stopped, robot.status().reason
    zm = z_motion(p.zspec, T_hole, R_hole_obj, T_tcp_obj, h)
    q0 = robot.reference()[0]
    q = kinematics_ik(robot.kinematics)(zm.T_base_tcp, q0)
    robot.set_trajectory(np.r_[0.0, zm.times + 1.0 / p.z_rate_hz], np.vstack([q0, q]))
    while robot.status().mode == "trajectory":
        robot.step(10)
    assert not robot.status().stopped, robot.status().reason  # the light press trips no contact stop
    robot.gripper("open")
    robot.step(500)
    T_obj = T_from_pose(robot.truth().sample_poses[SAMPLE])
    truth = check_insertion(T_obj, T_hole_true, p.hole_radius, p.sample_radius, h, p.lateral_margin, 0.010)
    assert truth.inside, truth.text  # at least 10 mm deep in the true hole
    est = check_insertion(T_obj, T_hole, p.hole_radius, p.sample_radius, h, p.lateral_margin,
                          p.released_min_depth, search_radius=p.z_amplitude * np.sqrt(2.0))
    assert est.inside, est.text  # and the master's check (against the estimate) agrees
