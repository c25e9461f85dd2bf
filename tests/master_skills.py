"""A skill taught on the cell without the bus: a kinesthetic demonstration by a synthetic subject
(`nodes.demonstration.teaching.run_demonstration`, offline on the sim) handed to the master shell as the
pbd.Demonstration message it is, optimised by the real global planner, saved as the master saves a taught skill."""

from __future__ import annotations

import numpy as np

import schemas
from pbd.contract import header
from schemas import JointState, TaskCommand

# the default cell: every hole is reachable with the tool vertical (tests/test_sim_reach.py)
TEACH_OVERRIDES: dict = {}


def taught_skill(section: dict, path, subject: int = 0, seed: int = 0):
    """Teach (kinesthetic, subject ``subject`` of SUBJECTS), optimise and save a skill for the cell ``section``
    to ``path``; returns (skill, the demonstration message)."""
    from nodes.demonstration.operator import SUBJECTS
    from nodes.demonstration.teaching import run_demonstration
    from nodes.global_planner import NODE as GLOBAL
    from nodes.master import NODE
    from sim.cell import cell_from_section

    cell = cell_from_section(section)
    r = run_demonstration(cell, SUBJECTS[subject], "kinesthetic", seed=seed)
    if not (r.completed and r.in_hole):
        raise RuntimeError(f"the synthetic demonstration failed: {r.reason or 'sample not in the hole'}")
    msg = schemas.decode(schemas.encode(r.demo))
    master = NODE.make_logic({"skill_file": str(path)}, cell=cell)
    master.handle("joint_states", JointState(header=header(1_000_000, "base"), name=list(cell.arm_joint_names),
                                             position=msg.positions[0], velocity=np.zeros(6), effort=np.zeros(6)))
    master.handle("command", TaskCommand(header=header(2_000_000), command="teach", method="kinesthetic"))
    out = dict(master.handle("demonstration", msg))
    if "plan_request" not in out:
        raise RuntimeError(f"the master refused the demonstration: {master.m.reason}")
    [(_, res)] = GLOBAL.make_logic({}, cell=cell).handle("request", schemas.decode(schemas.encode(out["plan_request"])))
    if not res.success:
        raise RuntimeError(f"the global planner refused the demonstration: {res.reason}")
    master.handle("plan_result", schemas.decode(schemas.encode(res)))
    if master.m.state != "ready":
        raise RuntimeError(f"no skill: {master.m.reason}")
    return master.m.skill, msg
