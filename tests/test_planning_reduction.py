"""Where the optimisation's reduction comes from: the segmentation keeps only the approach along the grasp and
insertion axis as demonstrated (an operator's hover and off-axis corrections over the hole are re-planned), and the
TCP-space string pull straightens what the planner bent."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.planning.scene import PlanningScene
from nodes.planning.segment import Demonstration, SegmentParams, approach_region, segment_demonstration
from nodes.planning.tcp_shortcut import TcpShortcutParams, string_pull, tcp_shortcut
from sim.cell import build_cell

#: the approach cylinders (5 mm off the vertical axis, 50 mm over the grasp, 25 mm over the target)
CYL = SegmentParams(grasp_radius=0.005, grasp_height=0.05, target_radius=0.005, target_height=0.025)
G = np.array([0.10, 0.45, 0.03])   # grasp TCP [m]
T = np.array([0.42, -0.20, 0.21])  # target (release) TCP [m]


def _line(a, b, n):
    return a + np.linspace(0, 1, n)[1:, None] * (np.asarray(b) - a)


def _hand_path():
    """A TCP path as an operator makes it: down onto the grasp, lift, transport, a hover 35 mm over the hole with
    two corrections 8 mm off its axis, back on the axis, descent into the hole, release, retreat; returns
    (positions (n, 3), close index, open index, index of the last off-axis sample)."""
    up = np.array([0, 0, 1.0])
    P = [G + 0.1 * up + [0.05, 0, 0]]
    for b, n in ((G + 0.04 * up, 20), (G, 20)):
        P += list(_line(P[-1], b, n))
    i_close = len(P) - 1
    P += [G] * 10
    hover = T + 0.035 * up
    for b, n in ((G + 0.06 * up, 20), (G + 0.2 * up, 20), (hover + [0.008, 0.0, 0.0], 60),
                 (hover + [0.0, -0.008, 0.002], 10)):
        P += list(_line(P[-1], b, n))
    i_off = len(P) - 1
    for b, n in ((hover, 10), (hover, 10), (T, 30)):
        P += list(_line(P[-1], b, n))
    i_open = len(P) - 1
    P += [T] * 10
    P += list(_line(P[-1], T + 0.06 * up, 20))
    return np.array(P), i_close, i_open, i_off


def _demo(P, i_close, i_open):
    n = len(P)
    t = np.arange(n) * 0.05
    return Demonstration(times=t, q=np.zeros((n, 6)), t_close=float(t[i_close]), t_open=float(t[i_open]),
                         T_base_grasp=np.block([[np.eye(3), G[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]),
                         T_base_target=np.block([[np.eye(3), T[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))


def test_approach_region_is_a_cylinder_along_the_axis():
    axis = np.array([0, 0, 1.0])
    P = np.array([[0, 0, 0], [0.004, 0, 0.02], [0.006, 0, 0.02], [0, 0, 0.051], [0, 0, -0.009], [0, 0, -0.011],
                  [0.003, 0.003, 0.049]])
    inside, lat, h = approach_region(P, np.zeros(3), axis, 0.005, 0.05, 0.01)
    assert inside.tolist() == [True, True, False, False, True, False, True]
    sphere = approach_region(P, np.zeros(3), axis, 0.03, 0.0, 0.01)[0]
    np.testing.assert_array_equal(sphere, np.linalg.norm(P, axis=1) <= 0.03)
    np.testing.assert_allclose(lat, np.linalg.norm(P[:, :2], axis=1))
    np.testing.assert_allclose(h, P[:, 2])


def test_hover_and_off_axis_corrections_over_the_hole_are_not_functional():
    P, i_close, i_open, i_off = _hand_path()
    segs = {s.kind: s for s in segment_demonstration(_demo(P, i_close, i_open), P, CYL)}
    p = CYL
    ai = segs["alignment_insertion"]
    assert ai.end == i_open and ai.functional
    # the insertion starts on the axis, 25 mm (target_height) above the target at most: the hover at 35 mm and the
    # corrections 8 mm off the axis belong to the transport, which the planner replaces
    assert ai.start > i_off and P[ai.start, 2] - T[2] <= p.target_height
    assert np.linalg.norm(P[ai.start - 1, :2] - T[:2]) > p.target_radius or P[ai.start - 1, 2] - T[2] > p.target_height
    tr = segs["transport"]
    assert not tr.functional and tr.start < i_off < tr.end == ai.start
    # the grasp's retreat is the lift along the grasp axis up to grasp_height
    gr = segs["grasp_retreat"]
    assert gr.start == i_close and np.all(np.linalg.norm(P[gr.start:gr.end + 1, :2] - G[:2], axis=1) <= 1e-12)
    assert P[gr.end, 2] - G[2] <= p.grasp_height < P[gr.end + 1, 2] - G[2]
    # the default 60 mm spheres keep the hover and the corrections as demonstrated
    old = segment_demonstration(_demo(P, i_close, i_open), P)
    assert [s for s in old if s.kind == "alignment_insertion"][0].start < i_off


def test_an_event_outside_its_region_is_refused_with_the_distances():
    P, i_close, i_open, _ = _hand_path()
    Q = P.copy()
    Q[i_close] += [0.01, 0, 0]
    with pytest.raises(ValueError, match="close event is outside the grasp's approach region"):
        segment_demonstration(_demo(Q, i_close, i_open), Q, CYL)
    with pytest.raises(ValueError, match="must be > 0"):
        SegmentParams(target_radius=0.0)


@pytest.fixture(scope="module")
def scene():
    return PlanningScene(build_cell(seed=0))


def test_string_pull_straightens_a_bent_free_path_keeping_its_end_points(scene):
    home = np.array(scene.cell.params.robot.home_q, dtype=float)
    path = np.array([home, home + [0.35, -0.15, 0.25, 0.0, 0.0, 0.0], home + [0.7, 0.0, 0.0, 0.0, 0.0, 0.0]])
    assert scene.check_path(path)[0]
    Q = scene.densify(path, 0.01)
    X = scene.tcp_positions(Q)
    chord = float(np.linalg.norm(X[-1] - X[0]))
    before = float(np.sum(np.linalg.norm(np.diff(X, axis=0), axis=1)))
    Qp, Xp, lines = string_pull(scene, Q, X)
    after = float(np.sum(np.linalg.norm(np.diff(Xp, axis=0), axis=1)))
    assert lines >= 1 and after < before - 0.02 and after <= chord * 1.01
    assert np.array_equal(Qp[0], Q[0]) and np.array_equal(Qp[-1], Q[-1])
    assert scene.check_path(Qp)[0]
    np.testing.assert_allclose(Xp, scene.tcp_positions(Qp), atol=1e-12)
    # continuous: no joint jump between consecutive states
    assert np.max(np.abs(np.diff(Qp, axis=0))) <= TcpShortcutParams().max_joint_step
    out, info = tcp_shortcut(scene, path, np.random.default_rng(0))
    assert info["pulled"] >= 1 and scene.tcp_length(out) <= chord * 1.01
    assert np.array_equal(out[0], path[0]) and np.array_equal(out[-1], path[-1])
