"""pipelines/kinesthetic.yaml end to end: separate processes over a real Zenoh router on loopback. Taught in the
pipeline (TaskCommand teach kinesthetic, auto: the master enables the teacher, the synthetic operator free-drives
the arm, demo_recorder publishes the pbd.Demonstration, the global planner optimises it), then executed for two
cycles with the carrier disk at a new angle each (the hole observed from the observation pose, the local replanner
splicing the tail, the Z, the released sample verified in the hole), the run read back from its MCAP and judged
against the sim's truth. Then the skill it saved is run again with a node killed or the camera frozen mid-execution:
the master stops the robot in place and says why. Slow (minutes of wall time)."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

import schemas
from pbd import bus
from pbd.mcap_io import read_messages
from schemas import Header, TaskCommand
from tests.e2e import Launch, client, wait_until

CELL = "kinesthetic"
NODES = ["sim_robot", "teacher", "demo_recorder", "depth_camera", "hole_estimator", "tracker", "global_planner",
         "local_replanner", "master"]
PIPE = "pipelines/kinesthetic.yaml"


class Watch:
    """The master's task_state and enable streams, as they arrive, and the sim's time (joint_states' stamps)."""

    def __init__(self, la: Launch):
        self.s = client(la.endpoint)
        self.states, self.enables, self.frames = [], [], []
        self.sim_ns = 0
        self.subs = [self.s.declare_subscriber(f"pbd/{CELL}/sim_robot/joint_states", self._clock),
                     self.s.declare_subscriber(f"pbd/{CELL}/master/task_state", self._state),
                     self.s.declare_subscriber(f"pbd/{CELL}/master/enable",
                                               lambda smp: self.enables.append(schemas.decode(smp.payload.to_bytes()))),
                     self.s.declare_subscriber(f"pbd/{CELL}/depth_camera/camera_info",
                                               lambda smp: self.frames.append(1))]

    def _clock(self, smp):
        a = bus.unpack_attachment(smp.attachment.to_bytes() if smp.attachment is not None else None)
        if a is not None:
            self.sim_ns = max(self.sim_ns, a[2])

    def _state(self, smp):
        m = schemas.decode(smp.payload.to_bytes())
        self.states.append(m)
        print(f"sim {m.header.stamp_ns * 1e-9:7.2f} {m.previous:>12} -> {m.state:<12} {m.reason}", flush=True)

    def command(self, **kw):
        self.s.put(f"pbd/{CELL}/e2e/command", schemas.encode(TaskCommand(header=Header(), id="e2e", **kw)),
                   attachment=bus.pack_attachment("pbd.TaskCommand/1", 1, 0))

    def finished(self, cycles: int = 1) -> bool:
        return any(m.state == "failed" for m in self.states) or \
            sum(m.state == "done" for m in self.states) >= cycles

    def close(self):
        for sub in self.subs:
            sub.undeclare()
        self.s.close()


def _messages(run_dir) -> dict:
    msgs = {}
    for m in read_messages(run_dir / "run.mcap"):
        msgs.setdefault(m.key.split("/", 2)[2], []).append(schemas.decode(m.payload))
    return msgs


@pytest.fixture(scope="module")
def taught(tmp_path_factory):
    """Teach + optimise + execute 2 cycles; returns (states, messages, skill file, wall s)."""
    tmp = tmp_path_factory.mktemp("e2e_kinesthetic")
    skill = tmp / "peg.skill.json"
    t0 = time.monotonic()
    with Launch(PIPE, "--record", tmp / "run", "--rerun", "none", "--set", f"master.skill_file={skill}",
                "--set", "sim_robot.seed=1") as la:  # seed 1: the cycles' disk angles differ from the cell's
        la.wait_alive(NODES, timeout=240)
        w = Watch(la)
        time.sleep(1.0)
        w.command(command="teach", method="kinesthetic", auto=True, cycles=2)
        wait_until(lambda: w.finished(2), timeout=900, poll=0.2)
        time.sleep(1.5)  # the last messages reach the recorder
        w.close()
    return w.states, _messages(tmp / "run"), skill, time.monotonic() - t0


def _sample_in_hole(msgs, name, at_ns) -> tuple[float, float]:
    """(lateral m, depth of the sample's bottom below the disk top m) of sample ``name`` from the truth nearest
    after ``at_ns``, against the nearest true hole (the sample's height from the cell description)."""
    from sim.cell import cell_from_section

    cell = cell_from_section({"name": CELL, "seed": 0, "overrides": {}})
    h = float(cell.sample_heights[cell.sample_body_names.index(name)])
    samples = [m for m in msgs["sim_robot/truth/samples"] if m.header.stamp_ns >= at_ns][0]
    holes = [m for m in msgs["sim_robot/truth/holes"] if m.header.stamp_ns >= at_ns][0]
    p = samples.positions[samples.names.index(name)]
    d = np.linalg.norm(holes.positions[:, :2] - p[:2], axis=1)
    j = int(np.argmin(d))
    return float(d[j]), float(holes.positions[j, 2] - (p[2] - h / 2))


@pytest.mark.slow
def test_taught_in_the_pipeline_then_inserted_in_the_turned_disk_every_cycle(taught):
    states, msgs, skill, wall = taught
    seq = [m.state for m in states if m.detail != "progress"]
    assert seq[:3] == ["teach", "optimise", "ready"], seq
    assert [m.state for m in states if m.state in ("done", "failed")] == ["done", "done"], states[-1].reason
    # the master enabled the teacher with the method, and switched it off when the demonstration came
    en = [e for e in msgs["master/enable"] if e.node == "teacher"]
    assert [(e.enabled, e.mode) for e in en][:2] == [(True, "kinesthetic"), (False, "")]
    [demo] = msgs["demo_recorder/demonstration"]
    assert demo.method == "kinesthetic" and demo.header.stamp_ns >= en[0].header.stamp_ns
    assert os.path.exists(skill)
    # two cycles, each with a new disk angle, the hole observed and a tail spliced to it
    angles = [round(m.value, 6) for m in msgs["sim_robot/truth/disk_angle"]]
    assert len(set(angles)) >= 3  # the taught angle and one per cycle
    done = [m for m in states if m.state == "done"]
    assert len([m for m in states if m.state == "replan"]) >= 2
    # the released sample is in a hole of the turned disk (truth, read only here), after each cycle
    name = msgs["master/plan"][0].held_object
    for d in done:
        lat, depth = _sample_in_hole(msgs, name, d.header.stamp_ns)
        assert lat < 0.0007 and depth > 0.01, (lat, depth)  # sunk into the hole, centred within the clearance
    # the estimate the master used (the last found before the Z) against the true hole
    holes = msgs["sim_robot/truth/holes"][-1].positions
    found = [h for h in msgs["hole_estimator/hole"] if h.found]
    err = min(np.linalg.norm(holes - found[-1].pose.position, axis=1))
    assert err < 0.0015, err
    # camera and perception only in the phases that need them: nothing rendered while teaching and optimising
    ready = next(m for m in states if m.state == "ready").header.stamp_ns
    assert min(p.header.stamp_ns for p in msgs["depth_camera/points"]) > ready
    print(f"wall {wall:.0f} s, sim {states[-1].header.stamp_ns * 1e-9:.1f} s, hole error {err * 1e3:.2f} mm, "
          f"teach {demo.teach_time_s:.2f} s")


def _run_skill_and(tmp, skill, act, *extra):
    """Launch with the saved skill, execute it, call ``act(launch, watch)`` once the camera switched on has sent
    a few frames, wait for the end; returns (states, messages)."""
    with Launch(PIPE, "--record", tmp / "run", "--rerun", "none", "--set", f"master.skill_file={skill}",
                "--set", "sim_robot.seed=2", *extra) as la:
        la.wait_alive(NODES, timeout=240)
        w = Watch(la)
        time.sleep(1.0)
        w.command(command="execute", cycles=1)
        # the camera switched on and rendering (the robot on its way to the observation pose)
        assert wait_until(lambda: len(w.frames) >= 3 or w.finished(), timeout=400, poll=0.02)
        assert not w.finished(), [(m.state, m.reason) for m in w.states]
        undo = act(la, w)
        wait_until(w.finished, timeout=300, poll=0.2)
        if undo:
            undo()
        # the robot at rest after the stop: a second of sim time after the end (a frozen paced camera holds the
        # sim until it resumes or is dropped), then the recorder's share of it
        end_ns = max((m.header.stamp_ns for m in w.states), default=0)
        wait_until(lambda: w.sim_ns > end_ns + 1_000_000_000, timeout=120, poll=0.1)
        time.sleep(2.0)
        w.close()
        return w.states, _messages(tmp / "run")


def _stopped_safely(states, msgs, why: str):
    end = [m for m in states if m.state in ("done", "failed")]
    assert end and end[0].state == "failed" and why in end[0].reason, [(m.state, m.reason) for m in states]
    stops = msgs["master/stop"]
    assert stops and end[0].reason.split(" (in ")[0] in stops[-1].reason
    # stopped in place: at rest soon after the stop, and no motion sent after it
    t = stops[-1].header.stamp_ns
    after = [j for j in msgs["sim_robot/joint_states"] if j.header.stamp_ns > t + 500_000_000]
    assert after and max(np.abs(j.velocity).max() for j in after) < 0.01
    assert not [tr for tr in msgs.get("master/trajectory", []) if tr.header.stamp_ns > t]
    assert not any(m.state == "align" for m in states)  # never went for a guessed hole


@pytest.mark.slow
def test_a_killed_camera_mid_execution_stops_the_robot_with_the_reason(taught, tmp_path):
    def kill(la, w):
        os.kill(la.pids()["depth_camera"], signal.SIGKILL)

    states, msgs = _run_skill_and(tmp_path, taught[2], kill)  # restarted by the launcher, but switched off
    _stopped_safely(states, msgs, "camera stale")


@pytest.mark.slow
def test_a_frozen_camera_blocks_the_hole_step_rather_than_guessing(taught, tmp_path):
    def freeze(la, w):  # alive (its liveliness stays) but silent: a stale sensor; resumed once the master ended
        pid = la.pids()["depth_camera"]
        os.kill(pid, signal.SIGSTOP)
        return lambda: os.kill(pid, signal.SIGCONT)

    states, msgs = _run_skill_and(tmp_path, taught[2], freeze)
    _stopped_safely(states, msgs, "stale")
    assert not msgs.get("local_replanner/trajectory")  # no tail to a hole nobody saw
