"""Tests of what a user sees in rerun: the blueprint sent with every recording (live and offline), the mirror's
decimation (first and last sample of each stream kept, no task-state change dropped) and every registered
mapping, exercised on a recorded fixture (tests/fixtures/views.mcap, made in code by views_fixture.py)."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings, strategies as st
from rerun.chunk import RrdReader

import schemas
from pbd import rerun_blueprint as rb
from pbd import rerun_mirror as rm
from pbd.mcap_io import read_messages
from pbd.contract import RawSample
from pbd.rerun_decimate import Decimator

FIXTURES = Path(__file__).parent / "fixtures"
FIXTURE = FIXTURES / "views.mcap"
sys.path.insert(0, str(FIXTURES))
import views_fixture  # noqa: E402

CELL_VIEWS = {rb.VIEW_3D, rb.VIEW_TASK, rb.VIEW_JOINTS, rb.VIEW_GRIPPER, rb.VIEW_LATENCY, rb.VIEW_LEVEL,
              rb.VIEW_DIAG_LOG}
TABS = {rb.CELL_TAB, rb.SIGNALS_TAB, rb.DIAGNOSTICS_TAB}


def rrd_rows(path):
    """entity -> list of (sim_time or None, record batch row dict of non-control columns)."""
    comps, batches = defaultdict(set), defaultdict(list)
    for ch in RrdReader(str(path)).stream():
        b = ch.to_record_batch()
        comps[str(ch.entity_path)].update(b.schema.names)
        batches[str(ch.entity_path)].append(b)
    return comps, batches


def times(batches, timeline="sim_time", having=None):
    """The stamps of the rows of an entity (those with component ``having``, if given)."""
    out = []
    for b in batches:
        if timeline in b.schema.names and (having is None or having in b.schema.names):
            out += b.column(b.schema.get_field_index(timeline)).cast(pa.int64()).to_pylist()
    return sorted(out)


def texts(batches):
    return [t for b in batches if "TextLog:text" in b.schema.names
            for row in b.column(b.schema.get_field_index("TextLog:text")).to_pylist() for t in row]


def stored_queries(path) -> list[str]:
    """Every view contents query of the blueprint stored in an .rrd."""
    r = RrdReader(str(path))
    out = []
    for store in r.blueprints():
        for ch in r.stream(store=store):
            b = ch.to_record_batch()
            if "ViewContents:query" in b.schema.names:
                for row in b.column(b.schema.get_field_index("ViewContents:query")).to_pylist():
                    out += row or []
    return out


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    out = tmp_path_factory.mktemp("views") / "views.rrd"
    res = rm.mcap_to_rrd(FIXTURE, out)
    return out, res


# ---------------------------------------------------------------- the fixture itself

def test_fixture_is_current_and_covers_every_mapping():
    recorded = [(m.key, m.schema_name) for m in read_messages(FIXTURE)]
    made = [(k, schemas.type_name(msg)) for k, msg in views_fixture.samples()]
    assert recorded == made  # regenerate with tests/fixtures/make_fixtures.py when views_fixture.py changes
    types = {t for _, t in recorded}
    missing = [c.__name__ for c in rm.MAPPERS if schemas.type_name(c) not in types]
    assert not missing, f"add a stream of {missing} to tests/fixtures/views_fixture.py"
    assert FIXTURE.stat().st_size < 1_000_000


# ---------------------------------------------------------------- blueprint, offline and live

def test_offline_rrd_holds_a_blueprint_with_the_named_views(offline):
    path, res = offline
    assert res["errors"] == 0 and res["undecodable"] == 0
    names = rb.stored_names(path)
    assert CELL_VIEWS <= set(names["views"]), names
    assert TABS <= set(names["containers"]), names
    depth = [v for v in names["views"] if v.startswith("Depth depth_camera/depth")]
    assert depth and "0.15-1.5 m" in depth[0]  # the range is stated where the image is
    assert any(v.startswith("Depth legend") for v in names["views"])
    q = stored_queries(path)
    # views name real entities: the joints plot, the gripper plot, the task log and the signals
    assert "+ /cell/sim_robot/joint_states/position/**" in q
    assert "+ /cell/master/servo/position/**" in q
    assert "+ /cell/sim_robot/gripper_state/opening/**" in q
    assert "+ /cell/master/task_state/**" in q and "+ /cell/sim_robot/truth/contacts/events/**" in q
    assert "+ /cell/sim_robot/diagnostics/latency_p99_s" in q
    assert "+ /cell/tracker/object_pose/fitness/**" in q
    assert "+ /cell/hole_estimator/hole/inliers/**" in q
    assert "- $origin/scene/world/floor" in q  # the floor does not dominate: the view draws a grid instead


def test_blueprint_lists_the_views_it_builds():
    streams = [(k, schemas.type_name(m)) for k, m in views_fixture.samples()]
    bp = rb.build_blueprint("cell", streams)
    names = set(rb.view_names(bp))
    assert CELL_VIEWS | TABS <= names
    assert "fusion_ik/hand_joints/position" in names  # the hand's joints: a signal of their own
    empty = rb.build_blueprint("cell", [])  # nothing known yet: still a layout with the 3D view first
    assert {rb.CELL_TAB, rb.VIEW_3D, rb.VIEW_TASK, rb.DIAGNOSTICS_TAB} <= set(rb.view_names(empty))


def test_cli_writes_the_blueprint(tmp_path, capsys):
    from pbd.cli import main

    out = tmp_path / "cell.rbl"
    with pytest.raises(SystemExit) as e:
        main(["rerun", str(FIXTURE), "--blueprint", str(out)])
    assert e.value.code == 0 and out.exists()
    names = rb.stored_names(out)
    assert CELL_VIEWS <= set(names["views"])
    assert not RrdReader(str(out)).recordings()  # a layout only, no data
    assert not (FIXTURE.parent / "run.offline.rrd").exists()  # --blueprint alone converts nothing


def test_live_save_rrd_holds_the_blueprint_of_the_pipeline(tmp_path):
    from pbd.rerun_mirror import NODE

    text = (Path(__file__).parents[1] / "pipelines" / "cell.yaml").read_text()
    logic = NODE.make_logic({"mode": "save", "run_dir": str(tmp_path), "pipeline_yaml": text})
    js = schemas.JointState(header=schemas.Header(stamp_ns=5, seq=1), name=["a"], position=np.zeros(1),
                            velocity=np.zeros(1), effort=np.zeros(1))
    logic.on_message("streams", RawSample("pbd/cell/sim_robot/joint_states", schemas.encode(js),
                                          "pbd.JointState/1", 1, 5, 0))
    logic.close()
    names = rb.stored_names(tmp_path / "run.rrd")
    assert CELL_VIEWS <= set(names["views"])
    # the camera's views come from the pipeline's streams: no depth image was mirrored
    assert any(v.startswith("Depth depth_camera/depth") for v in names["views"])
    assert "+ /cell/sim_robot/joint_states/position/**" in stored_queries(tmp_path / "run.rrd")


# ---------------------------------------------------------------- decimation

def test_offline_mirror_thins_images_and_keeps_first_last_and_every_event(offline):
    path, res = offline
    comps, batches = rrd_rows(path)
    recorded = defaultdict(list)
    for m in read_messages(FIXTURE):
        recorded[m.key].append(m.publish_time_ns)
    depth = times(batches["/cell/depth_camera/depth"], having="DepthImage:buffer")
    cam = recorded["pbd/cell/depth_camera/depth"]
    assert depth[0] == cam[0] and depth[-1] == cam[-1]  # first and last frame
    assert len(depth) < len(cam) / 4  # 30 Hz -> 5 Hz (+ the last)
    assert np.all(np.diff(depth[:-1]) >= 200_000_000 - 1)
    pts = times(batches["/cell/depth_camera/points"])
    assert pts[0] == recorded["pbd/cell/depth_camera/points"][0] and pts[-1] == recorded["pbd/cell/depth_camera/points"][-1]
    assert len(pts) <= 6  # 2 Hz over 2 s, + the last
    # every task state change, every log line, every status change
    assert texts(batches["/cell/master/task_state"]) == [s for _, s in views_fixture.TASK]
    assert len(texts(batches["/cell/master/log"])) == len(views_fixture.TASK)
    assert times(batches["/cell/sim_robot/joint_states/position/elbow_joint"]) == \
        recorded["pbd/cell/sim_robot/joint_states"]  # plots keep their rate
    assert res["mirrored"] < res["messages"]


def test_full_rate_keeps_every_sample(tmp_path):
    out = tmp_path / "full.rrd"
    res = rm.mcap_to_rrd(FIXTURE, out, full_rate=True)
    assert res["mirrored"] == res["messages"]
    _, batches = rrd_rows(out)
    n = sum(1 for m in read_messages(FIXTURE) if m.key == "pbd/cell/depth_camera/depth")
    assert len(times(batches["/cell/depth_camera/depth"], having="DepthImage:buffer")) == n


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["pbd/c/cam/depth", "pbd/c/cam/points", "pbd/c/m/task_state",
                                           "pbd/c/r/joint_states"]),
                          st.integers(0, 50_000_000)), min_size=1, max_size=120),
       st.floats(0.5, 50.0))
def test_decimator_keeps_first_last_and_every_task_state(steps, cap_hz):
    types = {"pbd/c/cam/depth": "pbd.DepthImage/1", "pbd/c/cam/points": "pbd.PointCloud/1",
             "pbd/c/m/task_state": "pbd.TaskState/1", "pbd/c/r/joint_states": "pbd.JointState/1"}
    dec = Decimator(rm.rate_function(max_hz=cap_hz))
    stamps: dict[str, int] = defaultdict(lambda: 1)  # stamped from 1 ns (0 means "no stamp": always kept)
    sent, kept = defaultdict(list), defaultdict(list)
    for i, (key, dt) in enumerate(steps):
        stamps[key] += dt  # time never goes back on a stream; dt 0 = same stamp
        item = (key, stamps[key], i)
        sent[key].append(item)
        if dec.offer(key, types[key], stamps[key], item):
            kept[key].append(item)
    for key, item in dec.finish():
        kept[key].append(item)
    for key in sent:
        assert kept[key][0] == sent[key][0]  # the first
        assert kept[key][-1] == sent[key][-1]  # the last
        assert sorted(kept[key], key=lambda it: it[2]) == kept[key]  # in order, no duplicates
        assert len(set(kept[key])) == len(kept[key])
    assert kept["pbd/c/m/task_state"] == sent["pbd/c/m/task_state"]  # a task state is never dropped
    for key in ("pbd/c/cam/depth", "pbd/c/r/joint_states"):  # thinned to the rate, last sample apart
        hz = rm.rate_function(max_hz=cap_hz)(types[key])
        gaps = np.diff([s for _, s, _ in kept[key][:-1]])
        assert np.all(gaps >= int(round(1e9 / hz)))


def test_rates_are_checked_and_overridable():
    with pytest.raises(ValueError, match="unknown message type"):
        rm.rate_function(rates={"pbd.NoSuchThing": 1.0})
    with pytest.raises(ValueError, match=">= 0"):
        rm.rate_function(rates={"pbd.DepthImage": -1})
    f = rm.rate_function(rates={"pbd.DepthImage/1": 10})
    assert f("pbd.DepthImage/1") == 10.0 and f("pbd.PointCloud/1") == rm.RATES_HZ[schemas.PointCloud]
    assert f("pbd.TaskState/1") == 0.0 and f("pbd.Log/1") == 0.0 and f(None) == 0.0
    assert rm.rate_function(full_rate=True)("pbd.DepthImage/1") == 0.0


# ---------------------------------------------------------------- every registered mapping, on the fixture

def test_every_registered_mapping_draws_its_stream(offline):
    path, _ = offline
    comps, batches = rrd_rows(path)
    streams = defaultdict(set)
    for k, msg in views_fixture.samples():
        streams[type(msg)].add(k)
    under = lambda e: any(x == e or x.startswith(e + "/") for x in comps)  # noqa: E731
    for cls in rm.MAPPERS:
        ents = [rm.stream_entity(k, schemas.type_name(cls)) for k in sorted(streams[cls])]
        for ent in ents:
            assert under(ent), f"{cls.__name__}: nothing at {ent}"
        for role, suffixes in rb.views_of(schemas.type_name(cls)).items():
            for s in suffixes:  # what the blueprint puts in a view exists (on some stream of the type)
                assert any(under(e + ("/" + s if s else "")) for e in ents), f"{cls.__name__}: {role} view has no {s}"


def test_declutter_axes_labels_contacts_and_events(offline):
    path, _ = offline
    comps, batches = rrd_rows(path)
    axes = sorted(e for e, c in comps.items() if "TransformAxes3D:axis_length" in c)
    # base (the cell's root), the robot's TCP and flange, the camera, and the task's own frames
    assert axes == ["/cell", "/cell/depth_camera", "/cell/fusion_ik/ee_target", "/cell/hole_estimator/hole/pose",
                    "/cell/master/home", "/cell/sim_robot/ee_pose", "/cell/sim_robot/flange_pose",
                    "/cell/tracker/object_pose"], axes
    assert not any(e.startswith("/cell/scene/") for e in axes)  # scene bodies: posed, no axes
    holes = batches["/cell/sim_robot/truth/holes"][0]
    assert holes.column(holes.schema.get_field_index("Points3D:show_labels")).to_pylist()[0] == [False]  # hover
    glove = batches["/cell/glove/liberty"][0]
    assert glove.column(glove.schema.get_field_index("Points3D:show_labels")).to_pylist()[0] == [True]  # 3: shown
    c = batches["/cell/sim_robot/truth/contacts"][0]
    assert c.column(c.schema.get_field_index("Points3D:show_labels")).to_pylist()[0] == [False]
    # contact pairs: a line per change of the set, not floating text
    assert texts(batches["/cell/sim_robot/truth/contacts/events"]) == [
        "+sample_0|tray", "+sample_0|pad_left", "-sample_0|pad_left"]
    assert texts(batches["/cell/sim_robot/gripper_state/events"]) == ["released", "grasped sample_0"]
    status = texts(batches["/cell/sim_robot/status"])
    assert len(status) == 2 and "stopped=True" in status[1]  # a line per change, not per sample (10 Hz)
    assert "DepthImage:colormap" in comps["/cell/depth_camera/depth"]
    legend = rb.legend_entity("/cell/depth_camera/depth")
    assert "DepthImage:buffer" in comps[legend] and "Points2D:labels" in comps[legend + "/ticks"]
