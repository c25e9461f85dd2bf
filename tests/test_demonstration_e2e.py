"""End to end over the real Zenoh router: the teaching-only pipelines (pipelines/teach_kinesthetic.yaml: sim at
rtf 0, teacher, demo_recorder, recorder; pipelines/teach_teleop.yaml: glove and fusion_ik paced, sim at rtf 1 at
most) each end with one Demonstration in the MCAP, and the sim's recorded ground truth has the sample in the hole."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

import schemas
from pbd.mcap_io import read_messages
from tests.e2e import ROOT, Launch, client


def _teach_over_processes(tmp_path, pipeline: str, wait_s: float):
    """Launch ``pipelines/<pipeline>`` until its demo_recorder publishes; returns (demo, cell, the sample's and
    the holes' last recorded truth after the demonstration's end)."""
    from pbd.contract import build_cell
    from pbd.pipeline import load

    p = load(str(ROOT / "pipelines" / pipeline))
    cell = build_cell(p.cell_section)
    prefix = f"pbd/{p.cell}"
    run = tmp_path / "run"
    got = []
    with Launch(ROOT / "pipelines" / pipeline, "--record", run, "--rerun", "none") as la:
        s = client(la.endpoint)
        sub = s.declare_subscriber(f"{prefix}/demo_recorder/demonstration", lambda smp: got.append(smp))
        deadline = time.monotonic() + wait_s
        while not got and time.monotonic() < deadline and la.proc.poll() is None:
            time.sleep(0.1)
        time.sleep(1.0)  # the truth streams after the release reach the recorder
        sub.undeclare()
        s.close()
        assert got, f"no Demonstration within {wait_s} s:\n" + la.text()[-3000:]
        la.signal(signal.SIGINT)
        assert la.wait(30) == 0, la.text()[-3000:]
    demos, samples, holes = [], [], []
    for m in read_messages(str(run / "run.mcap")):
        if m.key == f"{prefix}/demo_recorder/demonstration":
            demos.append(schemas.decode(m.payload))
        elif m.key == f"{prefix}/sim_robot/truth/samples":
            samples.append(schemas.decode(m.payload))
        elif m.key == f"{prefix}/sim_robot/truth/holes":
            holes.append(schemas.decode(m.payload))
    assert len(demos) == 1
    d = demos[0]
    t_end = d.header.stamp_ns + int(d.times[-1] * 1e9)
    last_s = max((m for m in samples if m.header.stamp_ns >= t_end), key=lambda m: m.header.stamp_ns)
    last_h = max((m for m in holes if m.header.stamp_ns >= t_end), key=lambda m: m.header.stamp_ns)
    return d, cell, last_s, last_h


def _assert_in_hole(d, cell, last_s, last_h):
    from nodes.demonstration.teaching import in_hole

    i = cell.sample_body_names.index(d.object)
    ps = last_s.positions[last_s.names.index(d.object)]
    ph = last_h.positions[last_h.names.index(d.target)]
    assert in_hole(cell, ps, ph, i), (ps, ph)
    assert np.linalg.norm(d.target_pose.position[:2] - ph[:2]) < 3e-3  # the record's target is the hole


def test_teach_kinesthetic_pipeline_records_one_demonstration_with_the_sample_in_the_hole(tmp_path):
    d, cell, last_s, last_h = _teach_over_processes(tmp_path, "teach_kinesthetic.yaml", 150)
    assert d.method == "kinesthetic" and [e.action for e in d.gripper_events] == ["close", "open"]
    assert 5.0 < d.teach_time_s < 40.0 and d.object_path_length > 0.3
    _assert_in_hole(d, cell, last_s, last_h)


@pytest.mark.slow
@pytest.mark.timeout(1000)
def test_teach_teleop_pipeline_records_one_demonstration_with_the_sample_in_the_hole(tmp_path):
    """The glove's operator (seeing the scene) teleoperates, paced, at rtf 1 at most: about 70 s of sim time, which
    a loaded machine runs slower (rtf 0.3 with the 2 cores shared by five other runs), never differently: the
    wait for the demonstration is a generous bound, not a speed figure."""
    d, cell, last_s, last_h = _teach_over_processes(tmp_path, "teach_teleop.yaml", 720)
    assert d.method == "teleoperation" and [e.action for e in d.gripper_events] == ["close", "open"]
    assert 10.0 < d.teach_time_s < 150.0 and d.object_path_length > 0.3
    _assert_in_hole(d, cell, last_s, last_h)
