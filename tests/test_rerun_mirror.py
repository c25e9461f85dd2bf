"""Tests of the stream -> rerun mapping (pbd/rerun_mirror.py): every message type maps, entity
paths mirror the keys, times land on the sim_time / log_time timelines, the offline converter and
the node write .rrd files, and serve mode listens on loopback only."""

from __future__ import annotations

import socket
import time
from collections import defaultdict

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

import schemas
from pbd import bus
from pbd import rerun_mirror as rm
from pbd.mcap_io import McapRunWriter
from pbd.contract import RawSample
from schemas import (
    Bytes, CameraInfo, Contacts, DepthImage, Diagnostics, EndEffectorTarget, FreeDrive, GloveImu, GripperCommand,
    GripperState, HandJoints, Header, HoleEstimate, Jog, JointServo, JointState, JointTrajectory, Log, ObjectPose,
    Path, PointCloud, Pose, PoseArray, PoseStamped, Scalar, SceneState, StreamStats, TaskState, TrackerFrame,
)
from schemas.geometry import quat_to_mat

T0 = 1_700_000_000_000_000_000
Q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # 0.6 rad about z, (w, x, y, z)
H = lambda: Header(stamp_ns=1_500_000_000, seq=1, frame_id="world")  # noqa: E731


def _quats(k):
    return np.tile(Q, (k, 1))


# One small, valid instance per type, and the (entity suffix, component) it must produce.
# Types added to schemas later without an entry here still get checked (default instance, any entity).
CASES = {
    Header: (Header(stamp_ns=5), [("", "TextLog:text")]),
    Pose: (Pose(position=np.array([1.0, 2, 3]), orientation=Q), [("", "Transform3D:translation")]),
    PoseStamped: (PoseStamped(header=H(), child_frame_id="tcp", pose=Pose(position=np.ones(3), orientation=Q)),
                  [("", "Transform3D:quaternion"), ("", "TransformAxes3D:axis_length")]),
    PoseArray: (PoseArray(header=H(), names=["a", "b"], positions=np.eye(3)[:2], orientations=_quats(2)),
                [("", "Points3D:positions"), ("/axes", "Arrows3D:vectors")]),
    JointState: (JointState(header=H(), name=["shoulder", "elbow"], position=np.array([0.1, -0.2]),
                            velocity=np.zeros(2), effort=np.zeros(2)),
                 [("/position/shoulder", "Scalars:scalars"), ("/position/elbow", "Scalars:scalars")]),
    JointTrajectory: (JointTrajectory(header=H(), joint_names=["a", "b"], times=np.array([0.0, 1.0]),
                                      positions=np.zeros((2, 2))), [("", "TextLog:text")]),
    JointServo: (JointServo(header=H(), joint_names=["a"], position=np.array([0.3])), [("/position/a", "Scalars:scalars")]),
    Jog: (Jog(header=H(), frame="tool", twist=np.ones(6) * 0.01, duration_s=0.1), [("", "TextLog:text")]),
    FreeDrive: (FreeDrive(header=H(), enabled=True, wrench=np.ones(6)), [("", "TextLog:text")]),
    GripperCommand: (GripperCommand(header=H(), action="close", force=10.0), [("", "TextLog:text")]),
    GripperState: (GripperState(header=H(), opening=0.04, force=5.0, grasped=True, object="peg"),
                   [("/opening", "Scalars:scalars"), ("/force", "Scalars:scalars"), ("/grasped", "Scalars:scalars")]),
    EndEffectorTarget: (EndEffectorTarget(header=H(), pose=Pose(position=np.ones(3), orientation=Q), gripper_opening=0.02),
                        [("", "Transform3D:translation"), ("/gripper_opening", "Scalars:scalars")]),
    DepthImage: (DepthImage(header=H(), depth_unit=0.001, data=np.full((4, 6), 900, np.uint16)), [("", "DepthImage:buffer")]),
    CameraInfo: (CameraInfo(header=H(), width=6, height=4, fx=5.0, fy=5.0, cx=2.5, cy=1.5),
                 [("", "Pinhole:image_from_camera")]),
    PointCloud: (PointCloud(header=H(), points=np.random.default_rng(0).random((50, 3)).astype(np.float32)),
                 [("", "Points3D:positions")]),
    GloveImu: (GloveImu(header=H(), sensor_names=["index"], orientations=_quats(1)), [("", "TextLog:text")]),
    TrackerFrame: (TrackerFrame(header=H(), sensor_names=["wrist", "thumb"], positions=np.eye(3)[:2],
                                orientations=_quats(2)), [("", "Points3D:positions"), ("/axes", "Arrows3D:vectors")]),
    HandJoints: (HandJoints(header=H(), name=["thumb_cmc"], position=np.array([0.4])), [("/position/thumb_cmc", "Scalars:scalars")]),
    Path: (Path(header=H(), joint_names=["x", "y", "z"], waypoints=np.array([[0.0, 0, 0], [0.1, 0, 0.2]]), length=0.22),
           [("", "LineStrips3D:strips"), ("/length", "Scalars:scalars")]),
    HoleEstimate: (HoleEstimate(header=H(), found=True, pose=Pose(position=np.ones(3), orientation=Q),
                                candidates=np.eye(3), area_ratios=np.array([1.0, 0.5, 0.2]), inliers=40),
                   [("/pose", "Transform3D:translation"), ("/candidates", "Points3D:positions"), ("/inliers", "Scalars:scalars")]),
    ObjectPose: (ObjectPose(header=H(), object="peg", pose=Pose(position=np.ones(3), orientation=Q), fitness=0.9, rmse=0.001),
                 [("", "Transform3D:translation"), ("/fitness", "Scalars:scalars"), ("/rmse", "Scalars:scalars")]),
    TaskState: (TaskState(header=H(), state="approach", detail="to hole", progress=0.5),
                [("", "TextLog:text"), ("/progress", "Scalars:scalars")]),
    Scalar: (Scalar(header=H(), value=1.25, unit="rad"), [("", "Scalars:scalars")]),
    SceneState: (SceneState(header=H(), qpos=np.zeros(3), body_names=["peg", "box"], positions=np.eye(3)[:2],
                            orientations=_quats(2)), [("@/cell/scene/peg", "Transform3D:translation"),
                                                      ("@/cell/scene/box", "Transform3D:quaternion")]),
    Contacts: (Contacts(header=H(), pairs=["peg|box"], forces=np.array([2.0]), positions=np.ones((1, 3))),
               [("", "Points3D:positions")]),
    StreamStats: (StreamStats(name="pose", key="pbd/c/a/pose", received=3), [("", "TextLog:text")]),
    Diagnostics: (Diagnostics(header=H(), node="n", level=1, message="slow", streams=[StreamStats(name="x")],
                              latency_p50_s=0.001, latency_p99_s=0.002, latency_max_s=0.003),
                  [("/latency_p50_s", "Scalars:scalars"), ("/latency_max_s", "Scalars:scalars"), ("/message", "TextLog:text")]),
    Log: (Log(header=H(), node="n", level=30, text="careful"), [("", "TextLog:text")]),
    Bytes: (Bytes(header=H(), data=b"\x00" * 8), [("", "TextLog:text")]),
}


def all_types():
    return sorted(schemas.registry().values(), key=lambda c: c.__msg_name__)


def instance(cls):
    return CASES[cls][0] if cls in CASES else cls()


def key_of(cls):
    return f"pbd/cell/n_{cls.__msg_name__.split('.')[-1].lower()}/stream"


def rrd_contents(path):
    """entity path -> set of component columns, and entity -> list of record batches."""
    comps, batches = defaultdict(set), defaultdict(list)
    for ch in RrdReader(str(path)).stream():
        rb = ch.to_record_batch()
        comps[str(ch.entity_path)].update(rb.schema.names)
        batches[str(ch.entity_path)].append(rb)
    return comps, batches


def column(batches, name):
    vals = []
    for rb in batches:
        c = rb.column(rb.schema.get_field_index(name))
        vals += c.cast(pa.int64()).to_pylist()
    return vals


def test_every_message_type_maps_and_entities_mirror_keys(tmp_path):
    p = tmp_path / "all.rrd"
    rec = rm.new_recording("pbd_test", "all")
    rec.save(p)
    m = rm.Mirror(rec)
    for cls in all_types():
        msg = instance(cls)
        assert m.log_raw(key_of(cls), schemas.encode(msg), schemas.type_name(cls), 1_500_000_000, T0), cls
    rec.flush()
    rec.disconnect()
    assert m.errors == 0
    comps, _ = rrd_contents(p)
    for cls in all_types():
        ent = rm.entity_path(key_of(cls))
        assert ent == "/" + key_of(cls)[len("pbd/"):]
        expected = CASES.get(cls, (None, []))[1]
        if not expected:  # a type added after these tests: it must still land under its key
            assert any(e == ent or e.startswith(ent + "/") for e in comps), cls
        for suffix, comp in expected:
            e = suffix[1:] if suffix.startswith("@") else ent + suffix
            assert e in comps, f"{cls.__name__}: no entity {e}"
            assert comp in comps[e], f"{cls.__name__}: {e} has {sorted(comps[e])}, not {comp}"
    assert "ViewCoordinates:xyz" in comps["/cell"]  # the cell is declared z-up once


def test_times_and_values_land_where_they_should(tmp_path):
    p = tmp_path / "t.rrd"
    rec = rm.new_recording("pbd_test", "times")
    rec.save(p)
    stamps = [1_000_000_001, 1_000_500_000, 2_000_000_000]
    for i, s in enumerate(stamps):
        js = JointState(header=Header(stamp_ns=s, seq=i + 1), name=["a"], position=np.array([0.5 * i]),
                        velocity=np.zeros(1), effort=np.zeros(1))
        rm.log_sample(rec, "pbd/cell/robot/joint_states", js, log_time_ns=T0 + i)  # stamp from the header
    rm.log_sample(rec, "pbd/cell/robot/ee_pose", PoseStamped(header=Header(stamp_ns=7)))  # no log time given
    rm.log_sample(rec, "pbd/cell/camera/pose", PoseStamped(header=Header(stamp_ns=8)))  # a node's own frame
    rec.flush()
    rec.disconnect()
    comps, batches = rrd_contents(p)
    b = batches["/cell/robot/joint_states/position/a"]
    assert column(b, "sim_time") == stamps  # exact ns, not float seconds
    assert column(b, "log_time") == [T0, T0 + 1, T0 + 2]
    vals = [v for rb in b for v in rb.column(rb.schema.get_field_index("Scalars:scalars")).to_pylist()]
    assert np.allclose(np.ravel(vals), [0.0, 0.5, 1.0])
    pose = batches["/cell/robot/ee_pose"]
    assert column(pose, "sim_time") == [7]
    assert column(batches["/cell/camera"], "sim_time") == [8]  # stream `pose` places the node's entity
    assert "/cell/camera/pose" not in batches
    assert "log_time" not in pose[0].schema.names  # the previous sample's log time did not stick
    assert not any("log_tick" in c for cs in comps.values() for c in cs)  # rerun's own tick is off


def test_quaternion_conventions():
    rng = np.random.default_rng(3)
    q = rng.standard_normal((5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_mat(q)
    for i in range(5):
        assert np.allclose(R[i], quat_to_mat(q[i]))
    assert np.allclose(rm.xyzw(q[0]), [q[0, 1], q[0, 2], q[0, 3], q[0, 0]])
    arrows = rm.axes_arrows(np.zeros((1, 3)), Q[None], length=1.0)
    vec = np.asarray(arrows.vectors.as_arrow_array().to_pylist())
    assert np.allclose(vec, quat_to_mat(Q).T, atol=1e-6)  # rows: the x, y, z axes of the pose


def test_unknown_and_garbage_never_raise(tmp_path):
    p = tmp_path / "g.rrd"
    rec = rm.new_recording("pbd_test", "garbage")
    rec.save(p)
    m = rm.Mirror(rec)
    assert not m.log_raw("pbd/cell/x/junk", b"\xc1\xff not msgpack", "pbd.Junk/1", 5, T0)
    assert not m.log_raw("pbd/cell/x/future", b"\x81\xa2_t\xafpbd.Future/9", "pbd.Future/9", 6, None)
    m.log_sample("pbd/cell/x/obj", {"not": "a message"}, stamp_ns=7)

    class Broken:  # a mapping that raises must be contained
        pass

    rm.MAPPERS[Broken] = lambda mirror, ent, msg: 1 / 0
    try:
        m.log_sample("pbd/cell/x/broken", Broken(), stamp_ns=8)
    finally:
        del rm.MAPPERS[Broken]
    assert m.errors == 1
    rec.flush()
    rec.disconnect()
    comps, batches = rrd_contents(p)
    for e in ("/cell/x/junk", "/cell/x/future", "/cell/x/obj", "/cell/x/broken"):
        assert "TextLog:text" in comps[e], e
    texts = [t for rb in batches["/cell/x/future"] for t in rb.column(rb.schema.get_field_index("TextLog:text")).to_pylist()]
    assert "pbd.Future/9" in str(texts)


def test_summary_line_names_type_and_fields():
    line = rm.summary_line(GripperCommand(action="close", force=12.5))
    assert line.startswith("pbd.GripperCommand/1") and "action='close'" in line and "force=12.5" in line
    assert len(rm.summary_line(Log(text="x" * 1000))) == 200


def test_entity_path_escapes_odd_chunks():
    assert rm.entity_path("pbd/cell/depth_camera/depth") == "/cell/depth_camera/depth"
    e = rm.entity_path("pbd/cell/my node/a b")
    assert e == "/cell/" + rr.escape_entity_path_part("my node") + "/" + rr.escape_entity_path_part("a b")


def test_mcap_to_rrd_converts_a_recording(tmp_path):
    mp = tmp_path / "run.mcap"
    with McapRunWriter(mp, {"pipeline": "t", "run_id": "run-42"}) as w:
        for i in range(1, 101):
            js = JointState(header=Header(stamp_ns=i * 10_000_000, seq=i), name=["a", "b"],
                            position=np.array([i, -i]) * 0.01, velocity=np.zeros(2), effort=np.zeros(2))
            w.write("pbd/cell/robot/joint_states", "pbd.JointState/1", schemas.encode(js), i, js.header.stamp_ns, T0 + i * 10_000_000)
            if i % 10 == 0:
                d = DepthImage(header=Header(stamp_ns=i * 10_000_000, seq=i // 10), data=np.full((8, 8), 700, np.uint16))
                w.write("pbd/cell/cam/depth", "pbd.DepthImage/1", schemas.encode(d), i // 10, d.header.stamp_ns, T0 + i * 10_000_000 + 1)
        w.write("pbd/cell/ext/raw", None, b"\x00\x01", None, None, T0 + 2_000_000_000)
    rrd = tmp_path / "out" / "run.rrd"
    r = rm.mcap_to_rrd(mp, rrd)
    assert r["messages"] == 111 and r["undecodable"] == 1 and r["errors"] == 0
    assert rrd.stat().st_size > 1000
    assert RrdReader(str(rrd)).recordings()[0].recording_id == "run-42"
    comps, batches = rrd_contents(rrd)
    assert "DepthImage:buffer" in comps["/cell/cam/depth"]
    b = batches["/cell/robot/joint_states/position/b"]  # batched into columns, same times as live
    assert column(b, "sim_time") == [i * 10_000_000 for i in range(1, 101)]
    assert column(b, "log_time") == [T0 + i * 10_000_000 for i in range(1, 101)]
    assert len(b) < 10  # sent as columns, not 100 single rows
    assert "TextLog:text" in comps["/cell/ext/raw"]


def raw(key, msg, recv):
    return RawSample(key, schemas.encode(msg), schemas.type_name(msg), msg.header.seq, msg.header.stamp_ns, recv)


def test_node_save_mode_writes_run_rrd_with_filters_and_rate_cap(tmp_path):
    from pbd.rerun_mirror import NODE

    logic = NODE.make_logic({"mode": "save", "run_dir": str(tmp_path), "exclude": ["sim_robot/truth/**"], "max_hz": 100.0})
    for i in range(100):  # 1 kHz of sim time for 0.1 s: a 100 Hz cap keeps every 10th
        s = Scalar(header=Header(stamp_ns=(i + 1) * 1_000_000, seq=i + 1), value=float(i))
        logic.on_message("streams", raw("pbd/cell/a/x", s, T0 + i))
    logic.on_message("streams", raw("pbd/cell/sim_robot/truth/holes", PoseStamped(header=Header(seq=1)), T0))
    logic.close()
    comps, batches = rrd_contents(tmp_path / "run.rrd")
    assert column(batches["/cell/a/x"], "sim_time") == [(i + 1) * 1_000_000 for i in range(0, 100, 10)]
    assert not any(e.startswith("/cell/sim_robot") for e in comps)
    assert RrdReader(str(tmp_path / "run.rrd")).recordings()[0].recording_id == tmp_path.name


def texts(batches):
    """The TextLog lines logged at an entity, in order."""
    return [t for rb in batches for row in rb.column(rb.schema.get_field_index("TextLog:text")).to_pylist()
            for t in row]


def test_rate_cap_never_drops_text_or_unstamped_samples(tmp_path):
    from pbd.rerun_mirror import NODE

    logic = NODE.make_logic({"mode": "save", "run_dir": str(tmp_path), "max_hz": 100.0})
    stamp = 5_000_000
    for i in range(3):  # a node's log lines share the stamp of its last output
        logic.on_message("streams", raw("pbd/cell/a/log", Log(header=Header(stamp_ns=stamp, seq=i + 1), level=20,
                                                                  text=f"line {i}"), T0 + i))
        logic.on_message("streams", raw("pbd/cell/m/task_state", TaskState(header=Header(stamp_ns=stamp, seq=i + 1),
                                                                           state=f"s{i}"), T0 + i))
        logic.on_message("streams", raw("pbd/cell/a/diagnostics", Diagnostics(
            header=Header(stamp_ns=stamp + i, seq=i + 1), node="a", level=1, message=f"d{i}"), T0 + i))
        logic.on_message("streams", raw("pbd/cell/m/gripper", GripperCommand(header=Header(stamp_ns=stamp, seq=i + 1),
                                                                             action="close"), T0 + i))
    for i in range(5):  # a stream without sim time (stamp 0): every sample, nothing to thin by
        logic.on_message("streams", raw("pbd/cell/b/x", Scalar(header=Header(stamp_ns=0, seq=i + 1), value=float(i)), T0 + i))
    for i in range(5):  # a stamped continuous stream at 1 kHz is still thinned to 100 Hz
        logic.on_message("streams", raw("pbd/cell/c/x", Scalar(header=Header(stamp_ns=stamp + i * 1_000_000, seq=i + 1),
                                                               value=float(i)), T0 + i))
    logic.close()
    comps, batches = rrd_contents(tmp_path / "run.rrd")
    assert texts(batches["/cell/a/log"]) == ["line 0", "line 1", "line 2"]
    assert texts(batches["/cell/m/task_state"]) == ["s0", "s1", "s2"]
    assert texts(batches["/cell/a/diagnostics/message"]) == ["d0", "d1", "d2"]
    assert len(texts(batches["/cell/m/gripper"])) == 3  # a command drawn as text: never thinned either
    assert len(column(batches["/cell/b/x"], "log_time")) == 5
    assert column(batches["/cell/c/x"], "sim_time") == [stamp]


def test_restarted_mirror_never_overwrites_run_rrd(tmp_path):
    from pbd.rerun_mirror import NODE

    def run(values):
        logic = NODE.make_logic({"mode": "save", "run_dir": str(tmp_path)})
        for i, v in enumerate(values):
            logic.on_message("streams", raw("pbd/cell/a/x", Scalar(header=Header(stamp_ns=v, seq=i + 1), value=v), T0 + v))
        logic.close()
        return logic.target

    assert run([1, 2, 3]) == str(tmp_path / "run.rrd")
    first = (tmp_path / "run.rrd").read_bytes()
    assert run([4, 5]) == str(tmp_path / "run_001.rrd")  # the launcher restarted it on the same run_dir
    assert run([6]) == str(tmp_path / "run_002.rrd")
    assert (tmp_path / "run.rrd").read_bytes() == first
    for name, stamps in (("run.rrd", [1, 2, 3]), ("run_001.rrd", [4, 5]), ("run_002.rrd", [6])):
        _, batches = rrd_contents(tmp_path / name)
        assert column(batches["/cell/a/x"], "sim_time") == stamps
        assert RrdReader(str(tmp_path / name)).recordings()[0].recording_id == tmp_path.name  # one recording
    explicit = tmp_path / "mine.rrd"
    explicit.write_bytes(b"keep")
    logic = NODE.make_logic({"mode": "save", "path": str(explicit)})
    logic.close()
    assert explicit.read_bytes() == b"keep" and logic.target == str(tmp_path / "mine_001.rrd")


class _FlushSpy:
    """A recording stream that notes the timeout of every flush (and can fail like rerun's does
    when the timeout is reached)."""

    def __init__(self, rec, fail=False):
        self.rec, self.fail, self.timeouts, self.disconnected = rec, fail, [], False

    def flush(self, **kw):
        self.timeouts.append(kw.get("timeout_sec", float("inf")))
        if self.fail:
            raise RuntimeError("flush timed out")
        self.rec.flush(**kw)

    def disconnect(self):
        self.disconnected = True
        self.rec.disconnect()

    def __getattr__(self, name):
        return getattr(self.rec, name)


@pytest.mark.parametrize("fail", [False, True], ids=["flushed", "timed-out"])
def test_close_waits_at_most_one_second_for_rerun(tmp_path, fail):
    from pbd.rerun_mirror import NODE

    logic = NODE.make_logic({"mode": "save", "run_dir": str(tmp_path)})
    logic.on_message("streams", raw("pbd/cell/a/x", Scalar(header=Header(stamp_ns=1, seq=1), value=1.0), T0))
    spy = logic.rec = _FlushSpy(logic.rec, fail)
    logic.close()  # a timed-out flush is a warning, and the file is still closed
    assert spy.timeouts and all(t <= 1.0 for t in spy.timeouts) and spy.disconnected


def test_depth_camera_image_sits_under_its_pinhole_in_the_camera_frame(tmp_path):
    """The depth camera of the shipped cell pipeline: ``pose`` places the node's entity,
    ``camera_info``'s Pinhole goes on the ``depth`` entity with the depth image, and the cloud
    (optical frame) is a sibling under the node: the image is projected in 3D, the cloud in place."""
    from pbd.pipeline import load

    REPO = __import__("pathlib").Path(__file__).resolve().parents[1]
    outs = load(str(REPO / "pipelines" / "cell.yaml")).graph()["nodes"]["depth_camera"]["outputs"]
    msgs = {
        "pose": PoseStamped(header=H(), child_frame_id="camera_optical", pose=Pose(position=np.ones(3), orientation=Q)),
        "camera_info": CameraInfo(header=H(), width=6, height=4, fx=5.0, fy=5.0, cx=2.5, cy=1.5),
        "depth": DepthImage(header=H(), depth_unit=0.001, data=np.full((4, 6), 900, np.uint16)),
        "points": PointCloud(header=H(), points=np.random.default_rng(0).random((10, 3)).astype(np.float32)),
    }
    p = tmp_path / "cam.rrd"
    rec = rm.new_recording("pbd_test", "cam")
    rec.save(p)
    m = rm.Mirror(rec)
    for stream, msg in msgs.items():
        assert outs[stream]["schema"] == schemas.type_name(msg)
        assert m.log_raw(outs[stream]["key"], schemas.encode(msg), schemas.type_name(msg), 1, T0)
    rec.flush()
    rec.disconnect()
    comps, _ = rrd_contents(p)
    node = rm.entity_path(outs["pose"]["key"]).rsplit("/", 1)[0]
    assert node == "/cell/depth_camera"
    assert "Transform3D:translation" in comps[node]
    assert {"Pinhole:image_from_camera", "DepthImage:buffer"} <= comps[node + "/depth"]
    assert "Points3D:positions" in comps[node + "/points"]
    assert node + "/camera_info" not in comps and node + "/pose" not in comps


def test_mcap_to_rrd_follows_the_parts_of_a_run(tmp_path):
    mp = tmp_path / "run.mcap"
    with McapRunWriter(mp, {"pipeline": "t", "run_id": "split"}, split_s=1.0) as w:
        for i in range(1, 31):  # 3 s at 10 Hz: three parts
            s = Scalar(header=Header(stamp_ns=i, seq=i), value=float(i))
            w.write("pbd/cell/a/x", "pbd.Scalar/1", schemas.encode(s), i, i, T0 + i * 100_000_000)
    assert len(w.files) == 3
    r = rm.mcap_to_rrd(mp, tmp_path / "out.rrd")
    assert r["messages"] == 30 and r["parts"] == ["run.mcap", "run_001.mcap", "run_002.mcap"]
    _, batches = rrd_contents(tmp_path / "out.rrd")
    assert column(batches["/cell/a/x"], "sim_time") == list(range(1, 31))
    assert rm.mcap_to_rrd(tmp_path / "run_002.mcap", tmp_path / "part.rrd")["messages"] == 10


def test_node_params():
    from pbd.rerun_mirror import NODE

    assert NODE.param_fields["mode"].choices == ("save", "serve", "none")
    assert all(p.doc for p in NODE.param_fields.values())
    assert NODE.inputs["streams"].schema is None and NODE.inputs["streams"].source == "**"
    with pytest.raises(ValueError, match="memory_limit"):
        NODE.make_logic({"mode": "serve", "memory_limit": "lots"})
    off = NODE.make_logic({"mode": "none"})
    assert off.on_message("streams", raw("pbd/c/a/x", Scalar(), 0)) is None and off.rec is None
    off.close()


def _listening(port):
    """Local addresses listening on ``port`` (from /proc/net/tcp{,6})."""
    out = set()
    for f, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            lines = open(f).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            loc, st = ln.split()[1], ln.split()[3]
            addr, p = loc.split(":")
            if st == "0A" and int(p, 16) == port:
                out.add(addr)
    return out


def test_node_serve_mode_listens_on_loopback_only():
    from pbd.rerun_mirror import NODE

    grpc_port, web_port = bus.free_port(), bus.free_port()
    logic = NODE.make_logic({"mode": "serve", "grpc_port": grpc_port, "web_port": web_port, "memory_limit": "64MB"})
    try:
        t = time.monotonic()
        while not _listening(web_port) and time.monotonic() - t < 8.0:
            time.sleep(0.05)
        logic.on_message("streams", raw("pbd/cell/a/x", Scalar(header=Header(stamp_ns=1, seq=1), value=1.0), T0))
        assert _listening(grpc_port) == {"0100007F"}  # 127.0.0.1, not 0.0.0.0
        assert _listening(web_port) == {"0100007F"}
        with socket.create_connection(("127.0.0.1", web_port), timeout=2):
            pass
        assert logic.target.startswith(f"http://127.0.0.1:{web_port}/")
    finally:
        web = logic._web
        logic.close()
    assert web.poll() is not None  # the viewer process it started is gone


def test_the_scene_comes_from_the_pipelines_cell_live_and_offline(tmp_path):
    """The mirror draws the static scene of the cell the pipeline describes (its cell: section), live once at the
    first sample and offline from the recorded pipeline; a pipeline with only a cell name has no scene."""
    from pbd.rerun_mirror import NODE

    logic = NODE.make_logic({"mode": "save", "path": str(tmp_path / "live.rrd")}, cell={"name": "cell", "seed": 2},
                            cell_name="cell")
    assert logic.cell is not None and logic.cell.seed == 2
    s = Scalar(header=Header(stamp_ns=1, seq=1), value=1.0)
    logic.handle("streams", RawSample("pbd/cell/a/x", schemas.encode(s), "pbd.Scalar/1", 1, 1, T0))
    logic.close()
    comps, _ = rrd_contents(tmp_path / "live.rrd")
    live = {e for e in comps if e.startswith("/cell/scene/")}
    assert len(live) > 10 and any("Mesh3D" in c or "Boxes3D" in c or "Asset3D" in c for e in live for c in comps[e])
    assert NODE.make_logic({"mode": "none"}, cell="smoke").cell is None  # a name only: nothing to draw

    mp = tmp_path / "run.mcap"
    with McapRunWriter(mp, {"pipeline": "t", "run_id": "scene",
                            "pipeline_yaml": "name: t\ncell: {name: cell, seed: 2}\nnodes: {}\n"}) as w:
        w.write("pbd/cell/a/x", "pbd.Scalar/1", schemas.encode(s), 1, 1, T0)
    rm.mcap_to_rrd(mp, tmp_path / "off.rrd")
    comps, _ = rrd_contents(tmp_path / "off.rrd")
    assert {e for e in comps if e.startswith("/cell/scene/")} == live
