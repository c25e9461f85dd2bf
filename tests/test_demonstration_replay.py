"""The glove fixture (tests/fixtures/glove.mcap, made by make_fixtures.py glove: a teleoperation run's glove,
fusion_ik and joint_states streams) replayed through fusion_ik reproduces every recorded output, the stale-stream
stop included, and a changed fusion is caught."""

from __future__ import annotations

import subprocess
import sys

from pbd.mcap_io import read_messages
from pbd.replay import run_through
from tests.e2e import ROOT

FIXTURE = ROOT / "tests" / "fixtures" / "glove.mcap"


def test_glove_fixture_is_small_and_holds_both_devices_and_the_stop():
    assert FIXTURE.stat().st_size < 1_000_000
    keys = {m.key for m in read_messages(str(FIXTURE))}
    assert {"pbd/teleop/glove/imu", "pbd/teleop/glove/liberty", "pbd/teleop/fusion_ik/stop"} <= keys


def test_replay_through_fusion_ik_reproduces_the_recorded_outputs():
    rep = run_through(str(FIXTURE), "fusion_ik")
    assert rep.ok, rep.text()
    assert rep.compared > 1500  # hand joints, fingertips, targets, servo, gripper and the stop
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "replay", str(FIXTURE), "--through", "fusion_ik"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "match" in r.stdout, r.stdout + r.stderr


def test_replay_through_fusion_ik_catches_a_changed_fusion():
    rep = run_through(str(FIXTURE), "fusion_ik", params={"w_x": 0.5, "w_r": 0.25, "w_s": 0.25})
    assert not rep.ok
    assert any(d.startswith("hand_joints") for d in rep.diffs)
