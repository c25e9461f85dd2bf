"""The teacher waits for the master's enable (the task pipelines), teaches by the mode it names, stops on off."""

from __future__ import annotations

import numpy as np

from pbd.contract import header
from schemas import Enable, JointState


def _js(cell, ns):
    return JointState(header=header(ns, "base"), name=list(cell.arm_joint_names),
                      position=np.array(cell.params.robot.home_q, float), velocity=np.zeros(6), effort=np.zeros(6))


def test_the_teacher_teaches_only_between_the_masters_enable_and_disable():
    from nodes.teacher import NODE
    from sim.cell import build_cell

    cell = build_cell(seed=0)
    t = NODE.make_logic({"method": "kinesthetic", "start_s": 0.0}, cell=cell)
    assert t.handle("joint_states", _js(cell, 4_000_000)) == []  # off: the operator waits
    assert t.handle("enable", Enable(header=header(5_000_000), node="glove", enabled=True)) == []  # not for it
    assert t.handle("joint_states", _js(cell, 8_000_000)) == []
    t.handle("enable", Enable(header=header(9_000_000), node="teacher", enabled=True, mode="kinesthetic"))
    out = []
    for k in range(3, 12):
        out += t.handle("joint_states", _js(cell, k * 4_000_000 + 8_000_000))
    assert [n for n, _ in out].count("freedrive") >= 2 and all(m.enabled for n, m in out if n == "freedrive")
    off = t.handle("enable", Enable(header=header(60_000_000), node="teacher", enabled=False, reason="done"))
    assert [(n, m.enabled) for n, m in off] == [("freedrive", False)]  # the robot holds where the hand left it
    assert t.handle("joint_states", _js(cell, 64_000_000)) == []
    # enabled again with the other method: a fresh pendant session
    t.handle("enable", Enable(header=header(70_000_000), node="teacher", enabled=True, mode="pendant"))
    assert t.method == "pendant"
