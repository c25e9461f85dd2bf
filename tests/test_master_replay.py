"""The master's run replayed from its MCAP (issue 14): a kinesthetic skill executed for one cycle in process
(`nodes.evaluation.run_skill`, recorded), then `pbd replay --through` each deciding node on that recording. The
master, the local replanner, the hole estimator and the tracker, fed what they heard, give the same outputs: every state
transition with its reason, every trajectory and tail, every hole estimate and in-hand pose. Slow: one teaching and one cycle of
the cell (about a minute here)."""

from __future__ import annotations

import pytest

from pbd.replay import run_through


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from nodes.evaluation import _pipeline_for, run_skill, teach_skill

    tmp = tmp_path_factory.mktemp("master_replay")
    skill = tmp / "peg.skill.json"
    _, _, sk, why, _ = teach_skill(_pipeline_for("kinesthetic"), "kinesthetic", 0, 0, str(skill))
    assert sk is not None, why
    fig = run_skill(str(skill), 1, seed=2, record=str(tmp / "run"))
    assert fig["success"], fig["final_reason"]
    return tmp / "run" / "run.mcap"


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("node,least", [("master", 10), ("local_replanner", 1), ("hole_estimator", 20), ("tracker", 20)])
def test_replayed_through_the_deciding_nodes_the_run_decides_the_same(recorded, node, least):
    rep = run_through(str(recorded), node)
    assert not rep.problems, rep.problems
    assert rep.compared >= least, rep  # the node did decide something in the run
    assert rep.diffs == [], rep.diffs[:10]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_changed_master_is_caught_by_the_replay(recorded):
    # the Z searched with a wider stroke: the recorded trajectories of the alignment no longer come out
    rep = run_through(str(recorded), "master", params={"z_amplitude": 0.004})
    assert rep.diffs, "a changed master parameter must change its recorded outputs"
