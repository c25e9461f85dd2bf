"""Pacing of the task pipelines: a paced node is due only the stamps of the clock streams it reads (the camera
reads the 60 Hz scene state, the teacher the 250 Hz joint_states), and the task pipelines say what they read."""

from __future__ import annotations

from pbd.pacing import PaceConfig, PaceGate
from pbd.pipeline import load


def test_a_paced_node_is_due_only_what_it_reads():
    cfg = PaceConfig(clock="sim", nodes={"cam": ("sim",), "teacher": ("sim",)},
                     streams=("joint_states", "state"), lag_s=0.0,
                     reads={"cam": ("state",), "teacher": ("joint_states",)})
    g = PaceGate(PaceConfig.from_json(cfg.to_json()), now=0.0)
    for n in g.nodes:
        g.on_alive(n, True, 0.0)
    g.published(4, "joint_states")
    g.published(4, "state")
    g.published(8, "joint_states")  # no scene state at 8
    assert sorted(g.waiting_for(8, 0.0)) == ["cam", "teacher"]
    g.on_ack("teacher", 8, 8, 0.0)
    g.on_ack("cam", 4, 4, 0.0)  # the camera handled the newest state it got: not due the joint_states at 8
    assert g.ready(8, 0.0)
    # without the reads, the camera would be due every stamp of the clock's paced streams
    g2 = PaceGate(PaceConfig(clock="sim", nodes={"cam": ("sim",)}, streams=("joint_states", "state"), lag_s=0.0),
                  now=0.0)
    g2.on_alive("cam", True, 0.0)
    g2.published(4, "state")
    g2.published(8, "joint_states")
    g2.on_ack("cam", 4, 4, 0.0)
    assert not g2.ready(8, 0.0)


def test_the_task_pipelines_pace_camera_perception_and_teacher_on_what_they_read():
    for path in ("pipelines/kinesthetic.yaml", "pipelines/pendant.yaml"):
        p = load(path)
        c = p.pacing
        assert c is not None and c.clock == "sim_robot"
        assert set(c.nodes) == {"depth_camera", "hole_estimator", "tracker", "teacher"}
        assert c.reads["depth_camera"] == ("state",) and c.reads["teacher"] == ("joint_states",)
        assert c.nodes["hole_estimator"] == ("depth_camera", "sim_robot")  # frames, and the gripper's state
        assert "master" not in c.nodes  # it is read by the paced nodes (enable): it cannot be paced with them
