"""Replay regression of the perception nodes: the recorded fixture tests/fixtures/perception.mcap (made by
tests/fixtures/make_perception_fixture.py) fed through a fresh hole_estimator and tracker (`pbd replay --through`)
reproduces their recorded outputs; a changed node does not."""

import subprocess
import sys

import numpy as np

import schemas
from pbd.mcap_io import read_messages, read_metadata
from pbd.replay import run_through
from sim.cell import cell_from_section
from tests.e2e import ROOT

FIXTURE = ROOT / "tests" / "fixtures" / "perception.mcap"


def _recorded(stream):
    return [schemas.decode(m.payload) for m in read_messages(str(FIXTURE)) if m.key.endswith(stream)]


def test_fixture_is_small_and_holds_real_perception_outputs():
    assert FIXTURE.stat().st_size < 1_000_000
    assert "hole_estimator" in read_metadata(str(FIXTURE))["pbd"]["pipeline_yaml"]
    holes = _recorded("hole_estimator/hole")
    assert [h.views for h in holes] == [1, 2, 3] and all(h.found and h.fused for h in holes)
    true = cell_from_section({"name": "pfix", "seed": 3}).hole_poses()[2]  # the approach's hole
    assert np.linalg.norm(holes[-1].pose.position - true[:3, 3]) < 1.5e-3
    poses = _recorded("tracker/object_pose")
    assert [p.mode for p in poses] == ["global", "icp", "icp"] and all(p.tracking for p in poses)


def test_replay_through_hole_estimator_and_tracker_reproduces_the_recording():
    for node in ("hole_estimator", "tracker"):
        rep = run_through(str(FIXTURE), node)
        assert rep.ok, rep.text()
        assert rep.compared == 3
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "replay", str(FIXTURE), "--through", "hole_estimator"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "hole_estimator: fed 11 inputs, compared 3 outputs: match" in r.stdout, r.stderr


def test_replay_through_a_changed_node_reports_the_differences():
    rep = run_through(str(FIXTURE), "hole_estimator", params={"crop_side": 0.06})
    assert not rep.ok and rep.compared == 3 and any("pose.position" in d for d in rep.diffs)
    rep = run_through(str(FIXTURE), "tracker", params={"model_spacing": 0.0015})
    assert not rep.ok and rep.compared == 3 and any("pose.position" in d for d in rep.diffs)
