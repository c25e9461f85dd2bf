"""A skill taught without a teacher node: a synthetic UR5 demonstration of the cell (nodes.planning.demos, the
planning branch's generator: a joint path that grasps a tray sample and puts it in a hole) handed to the master
logic as a demonstration, optimised by the real global planner, saved as the master saves a taught skill."""

from __future__ import annotations

import numpy as np

from pbd.contract import header
from schemas import JointState, TaskCommand


def synthetic_skill(section: dict, path: str, seed: int = 0):
    """Teach, optimise and save a skill for the cell ``section`` to ``path``; returns (skill, the generator's
    demonstration, cell)."""
    from nodes.global_planner import NODE as GLOBAL
    from nodes.master import NODE
    from nodes.master.interfaces import DemoView, GripperEventView
    from nodes.planning.demos import DemoGenerator
    from nodes.planning.scene import PlanningScene
    from sim.cell import cell_from_section

    cell = cell_from_section(section)
    scene = PlanningScene(cell)
    d = DemoGenerator(scene).generate(np.random.default_rng(seed))
    T_obj = d.T_base_target @ d.held.T_tcp_object  # planning's T_base_target is the TCP at the target
    tcp = np.array([scene.kin.T_base_tcp(q)[:3, 3] for q in d.q])
    demo = DemoView(method="kinesthetic", joint_names=list(cell.arm_joint_names), times=d.times, positions=d.q,
                    tcp_positions=tcp, gripper_events=[GripperEventView(d.t_close, "close", d.opening_grasp),
                                                       GripperEventView(d.t_open, "open", d.opening_free)],
                    T_base_grasp=d.T_base_grasp, T_base_release=d.T_base_target, T_base_target=T_obj,
                    teach_time_s=float(d.times[-1]), object=d.held.name, stamp_ns=3_000_000)
    master = NODE.make_logic({"skill_file": str(path)}, cell=cell)
    demo.T_base_hole = master.taught_hole(T_obj)
    master.handle("joint_states", JointState(header=header(1_000_000, "base"), name=list(cell.arm_joint_names),
                                             position=d.q[0], velocity=np.zeros(6), effort=np.zeros(6)))
    master.handle("command", TaskCommand(header=header(2_000_000), command="teach", method="kinesthetic"))
    out = dict(master._publish(master.m.on_demonstration(demo)))
    [(_, res)] = GLOBAL.make_logic({}, cell=cell).handle("request", out["plan_request"])
    if not res.success:
        raise RuntimeError(f"the global planner refused the synthetic demonstration: {res.reason}")
    master.handle("plan_result", res)
    if master.m.state != "ready":
        raise RuntimeError(f"no skill: {master.m.reason}")
    return master.m.skill, d, cell
