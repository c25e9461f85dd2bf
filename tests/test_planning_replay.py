"""Replay regression of both planners: the recorded fixture tests/fixtures/planning.mcap (made by
tests/fixtures/make_planning_fixture.py: a plan request, the plan, the transport the robot runs and four hole
estimates) fed through a fresh global_planner and local_replanner (`pbd replay --through`) reproduces their
recorded outputs (wall-clock figures aside); a changed planner does not."""

import subprocess
import sys

import numpy as np

import schemas
from pbd.mcap_io import read_messages, read_metadata
from pbd.replay import run_through
from tests.e2e import ROOT

FIXTURE = ROOT / "tests" / "fixtures" / "planning.mcap"


def _recorded(stream):
    return [schemas.decode(m.payload) for m in read_messages(str(FIXTURE)) if m.key.endswith(stream)]


def test_fixture_is_small_and_holds_both_planners_outputs():
    assert FIXTURE.stat().st_size < 1_000_000
    assert "local_replanner" in read_metadata(str(FIXTURE))["pbd"]["pipeline_yaml"]
    [plan] = _recorded("global_planner/result")
    assert plan.success and plan.request_id == "fixture-1" and "transport" in plan.segment_kinds
    assert plan.path.tcp_length < plan.demo_tcp_length
    holes = _recorded("hole_estimator/hole")
    assert [h.found for h in holes] == [False, True, True, True]
    results = _recorded("local_replanner/result")
    tails = _recorded("local_replanner/trajectory")
    # the estimate that found nothing and the one under the replan threshold produce nothing; two tails
    assert [r.request_id for r in results] == [str(holes[1].header.stamp_ns), str(holes[3].header.stamp_ns)]
    assert all(r.success for r in results) and [t.start_ns for t in tails] == [r.start_ns for r in results]
    for r, t in zip(results, tails):  # each tail starts at its x_start_loc, ends at its goal at rest
        np.testing.assert_array_equal(t.positions[0], r.q_start)
        np.testing.assert_allclose(t.positions[-1], r.q_goal)
        assert np.all(t.velocities[-1] == 0)


def test_replay_through_both_planners_reproduces_the_recording():
    rep = run_through(str(FIXTURE), "global_planner")
    assert rep.ok, rep.text()
    assert rep.inputs_fed == 1 and rep.compared == 1
    rep = run_through(str(FIXTURE), "local_replanner")
    assert rep.ok, rep.text()
    assert rep.inputs_fed == 8 and rep.compared == 4  # two tails and their results
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "replay", str(FIXTURE), "--through", "local_replanner"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "local_replanner: fed 8 inputs, compared 4 outputs: match" in r.stdout, \
        r.stdout + r.stderr


def test_replay_through_a_changed_planner_reports_the_differences():
    rep = run_through(str(FIXTURE), "local_replanner", params={"lookahead_s": 0.15})
    assert not rep.ok and any("start_ns" in d for d in rep.diffs)
    rep = run_through(str(FIXTURE), "global_planner", params={"tcp_shortcut": False})
    assert not rep.ok and rep.compared == 1 and any("trajectories" in d or "path" in d for d in rep.diffs)
