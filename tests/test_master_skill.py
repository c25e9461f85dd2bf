"""Skill files: a taught skill round-trips; a damaged, truncated, edited or foreign file is refused clearly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nodes.master import skill as sk
from nodes.master.machine import MasterParams, TaskMachine
from tests.master_world import World, point_ik


@pytest.fixture(scope="module")
def taught_skill():
    w = World(TaskMachine(MasterParams(), ik=point_ik))
    w.step()
    w.command("teach", method="kinesthetic")
    w.deliver_demo()
    assert w.run_until(lambda: w.m.state == "ready", 5.0)
    return w.skills[0]


def test_round_trip(taught_skill, tmp_path):
    path = tmp_path / "peg.skill.json"
    sk.save(taught_skill, path)
    back = sk.load(path)
    a, b = taught_skill, back
    assert (b.name, b.method, b.joint_names, b.segments, b.events) == (a.name, a.method, a.joint_names, a.segments,
                                                                        a.events)
    assert np.array_equal(b.times, a.times) and np.array_equal(b.positions, a.positions)
    for f in ("T_base_grasp", "T_base_target"):
        assert np.allclose(getattr(b, f), getattr(a, f), atol=1e-12)
    assert np.allclose(b.T_base_hole_taught, a.T_base_hole_taught, atol=1e-12)
    assert np.allclose(b.demonstration.T_base_hole, a.T_base_hole_taught, atol=1e-12)
    # the plan handed to the local replanner at each cycle is the same from the file as from the teaching
    from nodes.master.interfaces import skill_plan

    pa, pb = skill_plan(a, 7), skill_plan(b, 7)
    assert pa.segment_kinds == pb.segment_kinds and "transport" in pa.segment_kinds
    assert all(np.array_equal(x.positions, y.positions) and np.allclose(x.times, y.times)
               for x, y in zip(pa.trajectories, pb.trajectories))
    assert np.allclose(pa.object_in_tcp.matrix(), pb.object_in_tcp.matrix(), atol=1e-12)
    assert (b.teach_time_s, b.demo_tcp_length, b.tcp_length) == (a.teach_time_s, a.demo_tcp_length, a.tcp_length)
    assert b.params == json.loads(json.dumps(a.params))
    d, e = a.demonstration, b.demonstration
    assert np.array_equal(d.positions, e.positions) and d.gripper_events == e.gripper_events
    assert np.allclose(d.T_base_release, e.T_base_release, atol=1e-12)
    # a loaded skill runs: the machine starts ready
    assert TaskMachine(MasterParams(), skill=back).state == "ready"
    assert sk.to_dict(back) == sk.to_dict(a)  # saving the loaded skill writes the same file


def _write(tmp_path, text):
    p = tmp_path / "bad.skill.json"
    p.write_text(text)
    return p


def test_damaged_files_are_refused(taught_skill, tmp_path):
    good = json.dumps(sk.to_dict(taught_skill))
    with pytest.raises(sk.SkillError, match="JSON error"):
        sk.load(_write(tmp_path, good[: len(good) // 2]))  # truncated
    doc = json.loads(good)
    doc["skill"]["trajectory"]["positions"][3][2] += 1e-3  # one number changed
    with pytest.raises(sk.SkillError, match="sha256"):
        sk.load(_write(tmp_path, json.dumps(doc)))
    doc = json.loads(good)
    doc["version"] = 99
    with pytest.raises(sk.SkillError, match="version 99 is not supported"):
        sk.load(_write(tmp_path, json.dumps(doc)))
    with pytest.raises(sk.SkillError, match="not a skill file"):
        sk.load(_write(tmp_path, json.dumps({"format": "something.else"})))
    with pytest.raises(sk.SkillError, match="cannot read"):
        sk.load(tmp_path / "missing.json")


def _resigned(doc):
    doc["sha256"] = sk._digest(doc["skill"])
    return json.dumps(doc)


def test_invalid_content_names_the_key(taught_skill, tmp_path):
    good = sk.to_dict(taught_skill)
    doc = json.loads(json.dumps(good))
    del doc["skill"]["frames"]
    with pytest.raises(sk.SkillError, match=r"frames: missing"):
        sk.load(_write(tmp_path, _resigned(doc)))
    doc = json.loads(json.dumps(good))
    doc["skill"]["frames"]["T_base_grasp"][3] = 2.0  # not a unit quaternion
    with pytest.raises(sk.SkillError, match=r"frames.T_base_grasp: quaternion"):
        sk.load(_write(tmp_path, _resigned(doc)))
    doc = json.loads(json.dumps(good))
    doc["skill"]["events"] = [e for e in doc["skill"]["events"] if e["action"] != "open"]
    with pytest.raises(sk.SkillError, match=r"events: need a close \(grasp\) then an open"):
        sk.load(_write(tmp_path, _resigned(doc)))
    doc = json.loads(json.dumps(good))
    doc["skill"]["trajectory"]["times"][2] = doc["skill"]["trajectory"]["times"][1]
    with pytest.raises(sk.SkillError, match="increase strictly"):
        sk.load(_write(tmp_path, _resigned(doc)))
    doc = json.loads(json.dumps(good))
    doc["skill"]["figures"]["tcp_length_m"] = "long"
    with pytest.raises(sk.SkillError, match=r"figures.tcp_length_m: expected float"):
        sk.load(_write(tmp_path, _resigned(doc)))
