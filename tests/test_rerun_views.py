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
    assert rb.VIEW_JOINTS not in rb.view_names(empty)  # no empty plots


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
    logic = NODE.make_logic({"mode": "save"}, run={"run_dir": str(tmp_path), "pipeline_yaml": text})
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
    # and thinned in space: half the pixels per side, the pinhole scaled to match; a quarter of the points
    fmt = column_rows(batches["/cell/depth_camera/depth"], "DepthImage:format")[-1][0]
    assert (fmt["width"], fmt["height"]) == (16, 12)
    assert column_rows(batches["/cell/depth_camera/depth"], "Pinhole:resolution")[-1] == [[16.0, 12.0]]
    assert np.allclose(column_rows(batches["/cell/depth_camera/depth"], "Pinhole:image_from_camera")[-1][0],
                       [15.0, 0, 0, 0, 15.0, 0, 7.75, 5.75, 1.0])  # fx 30 -> 15, cx 15.5 -> 7.75 (column major)
    assert len(column_rows(batches["/cell/depth_camera/points"], "Points3D:positions")[-1]) == 50


def test_full_rate_keeps_every_sample(tmp_path):
    out = tmp_path / "full.rrd"
    res = rm.mcap_to_rrd(FIXTURE, out, full_rate=True)
    assert res["mirrored"] == res["messages"]
    _, batches = rrd_rows(out)
    n = sum(1 for m in read_messages(FIXTURE) if m.key == "pbd/cell/depth_camera/depth")
    assert len(times(batches["/cell/depth_camera/depth"], having="DepthImage:buffer")) == n
    fmt = column_rows(batches["/cell/depth_camera/depth"], "DepthImage:format")[-1][0]
    assert (fmt["width"], fmt["height"]) == (32, 24)  # full resolution
    assert len(column_rows(batches["/cell/depth_camera/points"], "Points3D:positions")[-1]) == 200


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
    # the frames that matter are named, once each
    for ent, name in (("/cell/sim_robot/ee_pose", "tcp"), ("/cell/sim_robot/flange_pose", "flange"),
                      ("/cell/depth_camera", "d435_optical")):
        assert column_rows(batches[ent + "/frame"], "Points3D:labels") == [[name]]
    holes = batches["/cell/sim_robot/truth/holes"][0]
    assert holes.column(holes.schema.get_field_index("Points3D:show_labels")).to_pylist()[0] == [False]  # hover
    glove = batches["/cell/glove/liberty"][0]
    assert glove.column(glove.schema.get_field_index("Points3D:show_labels")).to_pylist()[0] == [True]  # 3: shown
    c = batches["/cell/sim_robot/truth/contacts"][0]
    assert c.column(c.schema.get_field_index("Points3D:show_labels")).to_pylist()[0] == [False]
    # contact pairs: a line per change of the set, not floating text
    assert texts(batches["/cell/sim_robot/truth/contacts/events"]) == [
        "+sample_0|tray", "+sample_0|pad_left", "-sample_0|pad_left"]
    assert texts(batches["/cell/sim_robot/gripper_state/events"]) == ["grasped sample_0"]  # open at start: no line
    status = texts(batches["/cell/sim_robot/status"])
    assert len(status) == 2 and "stopped=True" in status[1]  # a line per change, not per sample (10 Hz)
    assert "DepthImage:colormap" in comps["/cell/depth_camera/depth"]
    legend = rb.legend_entity("/cell/depth_camera/depth")
    assert "DepthImage:buffer" in comps[legend] and "Points2D:labels" in comps[legend + "/ticks"]


# ---------------------------------------------------------------- the task, as the paper draws it

def column_rows(batches, name):
    """Every row of component ``name`` at an entity (rows of the batches that have it), in time order."""
    rows = []
    for b in batches:
        if name in b.schema.names:
            t = b.column(b.schema.get_field_index("sim_time")).cast(pa.int64()).to_pylist()
            rows += zip(t, b.column(b.schema.get_field_index(name)).to_pylist())
    return [r for _, r in sorted(rows, key=lambda x: x[0])]


def test_hole_estimate_candidates_ring_and_kept_target(offline):
    path, _ = offline
    comps, batches = rrd_rows(path)
    pose = "/cell/hole_estimator/hole/pose"
    assert "LineStrips3D:strips" in comps[pose] and "TransformAxes3D:axis_length" in comps[pose]
    ring = np.asarray(column_rows(batches[pose], "LineStrips3D:strips")[-1][0])
    from nodes.perception.viz import HOLE_RADIUS_M

    assert np.allclose(np.linalg.norm(ring[:, :2], axis=1), HOLE_RADIUS_M, atol=1e-6)  # the hole's diameter
    labels = column_rows(batches[pose], "Points3D:labels")
    assert labels[0] == ["hole (demonstrated)"] and labels[-1] == ["hole"]  # found after 0.3 s
    colors = column_rows(batches["/cell/hole_estimator/hole/candidates"], "Points3D:colors")[-1]
    rgba = [((c >> 24) & 255, (c >> 16) & 255) for c in colors]  # (red, green) per candidate
    assert rgba[0][1] > rgba[0][0] and rgba[1][0] > rgba[1][1]  # ratio 0.97 green, 0.4 reddish
    assert texts(batches["/cell/hole_estimator/hole/message"]) == ["no hole in view: demonstrated target kept"]
    # the found estimate's uncertainty: its 3-sigma ellipsoid (sigmas 0.2, 0.1, 0.05 mm), none for the kept target
    unc = "/cell/hole_estimator/hole/uncertainty"
    half = np.sort(np.asarray(column_rows(batches[unc], "Ellipsoids3D:half_sizes")[-1][0]))
    assert np.allclose(half, [0.15e-3, 0.3e-3, 0.6e-3], rtol=1e-5)
    centre = np.asarray(column_rows(batches[unc], "Ellipsoids3D:centers")[-1][0])
    assert np.allclose(centre, [0.58, -0.22, 0.19], atol=1e-6)
    first_found = min(times(batches[unc], having="Ellipsoids3D:half_sizes"))
    assert first_found >= 300_000_000  # found after 0.3 s: nothing drawn for the demonstrated target before


def test_object_pose_is_drawn_against_the_gripper(offline):
    path, _ = offline
    comps, batches = rrd_rows(path)
    ent = "/cell/tracker/object_pose"
    tr = column_rows(batches[ent], "Transform3D:translation")
    # in the TCP frame (0, 0, 0.01); the TCP moves (0.4 + 0.05 s, 0.1, 0.3 - 0.05 s) with identity orientation
    stamps = [t for t in times(batches[ent], having="Transform3D:translation")]
    assert len(stamps) == len(tr) > 10
    for t, p in zip(stamps, tr):
        if t == 0:  # at 0 also the sample in the camera frame, before the camera's pose was known
            continue
        s = t / 1e9
        assert np.allclose(p, [[0.4 + 0.05 * s, 0.1, 0.3 - 0.05 * s + 0.01]], atol=1e-6), (t, p)
    link = np.asarray(column_rows(batches[ent + "/link"], "LineStrips3D:strips")[-1][0])
    assert np.allclose(link[1], [0.0, 0.0, -0.01])  # back to the gripper frame's origin
    assert texts(batches[ent + "/message"]) == ["frame 'd435_optical' unknown to the mirror: drawn as if in base"]
    assert texts(batches[ent + "/events"]) == ["lost sample_0", "tracking sample_0"]


def test_paths_as_the_paper_draws_them(offline):
    path, _ = offline
    comps, batches = rrd_rows(path)
    from nodes.planning.viz import DEMO_RGB, GLOBAL_RGB, LOCAL_RGB

    def rgb(ent):
        c = column_rows(batches[ent], "LineStrips3D:colors")[-1][0]
        return ((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255)

    assert rgb("/cell/master/demonstration") == DEMO_RGB
    assert rgb("/cell/global_planner/path") == GLOBAL_RGB
    assert rgb("/cell/local_replanner/path") == LOCAL_RGB
    assert column_rows(batches["/cell/master/demonstration/points"], "Points3D:labels")[-1] == ["A", "C"]
    assert column_rows(batches["/cell/local_replanner/path/points"],
                       "Points3D:labels")[-1] == ["B", "C"]
    ball = "/cell/local_replanner/path/ball"
    b, c = np.array([0.45, -0.1, 0.3]), np.array([0.58, -0.22, 0.25])  # the fixture's replanned tail
    assert np.allclose(column_rows(batches[ball], "Ellipsoids3D:centers")[-1][0], (b + c) / 2, atol=1e-6)  # O
    assert np.allclose(column_rows(batches[ball], "Ellipsoids3D:half_sizes")[-1][0],
                       [np.linalg.norm(b - c)] * 3, atol=1e-6)  # r = |x_start_loc - x_goal_final|
    assert "Ellipsoids3D:centers" not in comps.get("/cell/global_planner/path/ball", set())
    # joint space without the cell's kinematics (the fixture carries no cell): scalars, and a line saying so
    assert "LineStrips3D:strips" not in comps["/cell/global_planner/joint_path"]
    assert "not drawn in 3D" in texts(batches["/cell/global_planner/joint_path/message"])[0]
    assert "Scalars:scalars" in comps["/cell/global_planner/joint_path/length"]


def test_joint_space_path_through_the_cells_kinematics(tmp_path):
    from pbd.contract import build_cell
    from sim.kinematics import Kinematics

    cell = build_cell({"name": "cell"})
    q = np.array([[0.0, -1.2, 1.5, -1.8, -1.57, 0.0], [0.3, -1.1, 1.4, -1.8, -1.57, 0.0]])
    names = list(cell.arm_joint_names)
    order = [3, 0, 1, 2, 5, 4]  # the message's own joint order, not the arm's
    msg = schemas.Path(header=schemas.Header(stamp_ns=5, seq=1), joint_names=[names[i] for i in order],
                       waypoints=q[:, order], planner="rrtstar")
    p = tmp_path / "k.rrd"
    rec = rm.new_recording("pbd_test", "kin")
    rec.save(p)
    m = rm.Mirror(rec)
    m.cell = cell
    m.log_sample("pbd/cell/global_planner/path", msg)
    traj = schemas.JointTrajectory(header=schemas.Header(stamp_ns=6, seq=1), joint_names=names,
                                   times=np.array([0.0, 1.0]), positions=q)
    m.log_sample("pbd/cell/master/trajectory", traj)
    rec.flush()
    rec.disconnect()
    assert m.errors == 0
    _, batches = rrd_rows(p)
    strip = np.asarray(column_rows(batches["/cell/global_planner/path"], "LineStrips3D:strips")[-1][0])
    kin = Kinematics(cell)
    assert np.allclose(strip, [kin.T_base_tcp(row)[:3, 3] for row in q], atol=1e-5)
    tstrip = np.asarray(column_rows(batches["/cell/master/trajectory/tcp"], "LineStrips3D:strips")[-1][0])
    assert np.allclose(tstrip, strip, atol=1e-5)
    assert "points=2" in texts(batches["/cell/master/trajectory"])[0]  # a command: a line in the task log


def test_glove_hand_with_fingertips(offline):
    path, _ = offline
    comps, batches = rrd_rows(path)
    hand = column_rows(batches["/cell/fusion_ik/fingertips/hand"], "LineStrips3D:strips")[-1]
    assert len(hand) == 3 and all(np.allclose(s[0], [0.3, 0.0, 0.3]) for s in hand)  # wrist -> each fingertip
    assert len(column_rows(batches["/cell/glove/liberty/hand"], "LineStrips3D:strips")[-1]) == 2
    assert "/cell/sim_robot/truth/holes/hand" not in comps  # holes are no hand
    angles = batches["/cell/glove/imu/angle/thumb_1"]
    assert np.isclose(column_rows(angles, "Scalars:scalars")[-1][0], 0.5)
    assert "Scalars:scalars" in comps["/cell/fusion_ik/hand_joints/position/thumb_cmc"]


def test_task_states_come_on_a_never_drop_input_of_their_own(tmp_path):
    from pbd.rerun_mirror import NODE

    assert NODE.inputs["events"].policy == "all" and NODE.inputs["streams"].policy == "latest"
    logic = NODE.make_logic({"mode": "save"}, run={"run_dir": str(tmp_path)})
    for i, state in enumerate(["idle", "approach", "insert"]):
        ts = schemas.TaskState(header=schemas.Header(stamp_ns=10 + i, seq=i + 1), state=state)
        s = RawSample("pbd/cell/master/task_state", schemas.encode(ts), "pbd.TaskState/1", i + 1, 10 + i, 0)
        logic.handle("events", s)
        logic.handle("streams", s)  # the wildcard input gets it too: not logged twice
    logic.close()
    _, batches = rrd_rows(tmp_path / "run.rrd")
    assert texts(batches["/cell/master/task_state"]) == ["idle", "approach", "insert"]


def test_bad_rates_are_refused_at_check_time():
    from pbd.contract import ParamError
    from pbd.rerun_mirror import NODE

    with pytest.raises((ParamError, ValueError), match="unknown message type"):
        NODE.make_params({"rates": {"pbd.Nope": 1.0}})
