"""The perception node shells (hole_estimator, tracker, obstacle_map) fed the depth camera node's own messages,
encoded and decoded as on the bus, of scenes posed in the simulator; outputs compared with the sim's truth."""

import math

import numpy as np
import pytest

import schemas
from nodes.depth_camera import NODE as CAMERA
from nodes.hole_estimator import NODE as HOLE
from nodes.obstacle_map import NODE as OBSTACLE_MAP
from nodes.perception.scenes import SimViews, draw_approach, held_pose, optical_pose_looking_at, tool_down_R
from nodes.perception.tracker import pose_errors
from nodes.tracker import NODE as TRACKER
from schemas import GripperState, Header, Pose, PoseStamped, SceneState
from sim.cell import cell_from_section

SECTION = {"seed": 3}
OPENING = 0.0341


def _wire(m):
    return schemas.decode(schemas.encode(m))


def _camera_frames(cell, qposes, mode):
    """The depth camera node's outputs for each scene qpos (one frame per 0.1 s of sim time), via the codec."""
    cam = CAMERA.make_logic({"mode": mode, "points_stride": 2 if mode == "848x480" else 1}, cell=cell)
    out = []
    for i, qpos in enumerate(qposes):
        st = SceneState(header=Header(stamp_ns=(i + 1) * 100_000_000), cell=cell.id, qpos=qpos)
        out.append([(n, _wire(m)) for n, m in cam.handle("state", _wire(st))])
    cam.close()
    return out


@pytest.fixture(scope="module")
def cell():
    return cell_from_section(SECTION)


def test_hole_estimator_node_publishes_the_fused_hole(cell):
    sv = SimViews(cell)
    rng = np.random.default_rng(11)
    name = cell.sample_body_names[0]
    T_ts = held_pose(rng)
    ap = draw_approach(sv, rng, hole=4, n_views=3, held=(name, T_ts))
    qposes = [sv.scene_qpos(q, OPENING, held=(name, T_ts)) for _, q in ap.views]
    sv.close()
    frames = _camera_frames(cell, qposes, "848x480")
    node = HOLE.make_logic({}, cell=cell)
    assert node.handle("target", _wire(PoseStamped(header=Header(frame_id="base"),
                                                   pose=Pose.from_matrix(ap.T_base_target)))) == []
    node.handle("gripper", _wire(GripperState(opening=OPENING, grasped=True, object=name)))
    holes = []
    for fr in frames:
        for stream, msg in fr:  # depth, camera_info, points, pose: in publish order
            if stream in ("points", "pose"):
                holes += node.handle(stream, msg)
    assert [n for n, _ in holes] == ["hole"] * 3
    last = _wire(holes[-1][1])
    assert last.found and last.fused and last.views == 3 and last.reason == ""
    assert last.header.stamp_ns == frames[-1][0][1].header.stamp_ns and last.header.frame_id == "base"
    assert np.linalg.norm(last.pose.position - ap.T_base_hole_true[:3, 3]) < 1.0e-3
    z = last.pose.matrix()[:3, 2]
    assert math.degrees(math.acos(abs(z @ ap.T_base_hole_true[:3, 2]))) < 1.0
    assert np.all(np.diff([np.trace(m.covariance) for _, m in holes]) < 0)
    # a target in the air: the demonstrated target stands, and says why
    far = ap.T_base_target.copy()
    far[2, 3] += 0.2
    node.handle("target", PoseStamped(header=Header(frame_id="base"), pose=Pose.from_matrix(far)))
    out = node.handle("points", frames[0][2][1]) + node.handle("pose", frames[0][3][1])
    m = out[-1][1]
    assert (m.found, m.reason, m.views) == (False, "empty_crop", 0)
    assert np.allclose(m.pose.position, far[:3, 3])


def test_tracker_node_tracks_the_held_sample(cell):
    sv = SimViews(cell, mode="424x240", stride=1)
    rng = np.random.default_rng(5)
    k = int(np.argmax(cell.sample_heights))
    name, h = cell.sample_body_names[k], float(cell.sample_heights[k])
    T_ts = held_pose(rng, z_range=(0.030 - h / 2, 0.032 - h / 2))
    q = sv.ik_optical(optical_pose_looking_at(cell, np.array([0.3, 0.15, 0.0]), 0.4, tool_down_R(0.4)))
    qposes = [sv.scene_qpos(q, OPENING, held=(name, T_ts))] * 2
    sv.close()
    frames = _camera_frames(cell, qposes, "424x240")
    node = TRACKER.make_logic({}, cell=cell)
    assert node.handle("points", frames[0][2][1]) == []  # nothing held yet: nothing to track
    node.handle("camera_info", frames[0][1][1])
    node.handle("gripper", GripperState(opening=OPENING, grasped=True, object=name))
    poses = [m for fr in frames for _, m in node.handle("points", fr[2][1])]
    assert [p.mode for p in poses] == ["global", "icp"]
    for p in poses:
        p = _wire(p)
        assert p.tracking and p.object == name and p.header.frame_id == "tcp" and p.fitness > 0.6
        e, a = pose_errors(p.pose.matrix(), T_ts)
        assert e < 1.0e-3 and a < math.radians(2.0)
    node.handle("gripper", GripperState(opening=0.09, grasped=False))
    assert node.handle("points", frames[0][2][1]) == []


def test_obstacle_map_node_publishes_occupancy(cell):
    sv = SimViews(cell, mode="424x240", stride=2)
    qposes = []
    for yaw in (0.3, 0.5):
        q = sv.ik_optical(optical_pose_looking_at(cell, np.array([0.3, 0.1, 0.0]), 0.5, tool_down_R(yaw)))
        qposes.append(sv.scene_qpos(q, OPENING))
    sv.close()
    frames = _camera_frames(cell, qposes, "424x240")
    node = OBSTACLE_MAP.make_logic({"min_hits": 1, "publish_hz": 10.0}, cell=cell)
    out = []
    for fr in frames:
        for stream, msg in fr:
            if stream in ("points", "pose"):
                out += node.handle(stream, msg)
    assert [n for n, _ in out] == ["occupancy"] * 2  # 10 Hz in sim time, frames 0.1 s apart
    grid = _wire(out[-1][1])
    assert grid.views == 2 and len(grid.centers) > 100 and grid.header.frame_id == "base"
    assert np.all(grid.centers[:, 2] > -0.05)


def test_perception_pipeline_reads_no_truth(tmp_path):
    """The graph check (pbd check): no perception node's input reaches the sim's truth or privileged state; a
    tracker rewired to the truth is refused."""
    from pathlib import Path

    from pbd.pipeline import PipelineError, load

    path = Path(__file__).resolve().parents[1] / "pipelines" / "perception.yaml"
    pl = load(str(path))
    assert {"hole_estimator", "tracker", "obstacle_map"} <= set(pl.nodes)
    bad = tmp_path / "bad.yaml"
    bad.write_text(path.read_text().replace("inputs: {points: depth_camera/points, camera_info",
                                            "inputs: {points: 'sim_robot/truth/*', camera_info"))
    with pytest.raises(PipelineError, match="node 'tracker': key 'inputs.points'.*reaches ground truth"):
        load(str(bad))


def test_the_master_switches_camera_and_perception_by_instance_name(cell):
    """pbd.Enable (nodes.switch): a node works only while enabled for its own instance name; others' are ignored."""
    from schemas import Enable

    sv = SimViews(cell, mode="424x240", stride=1)
    name = cell.sample_body_names[0]
    T_ts = held_pose(np.random.default_rng(5))
    q = sv.ik_optical(optical_pose_looking_at(cell, np.array([0.3, 0.15, 0.0]), 0.4, tool_down_R(0.4)))
    qpos = sv.scene_qpos(q, OPENING, held=(name, T_ts))
    sv.close()
    cam = CAMERA.make_logic({"mode": "424x240", "points_stride": 1, "start_enabled": False}, cell=cell,
                            node_name="cam")
    st = [SceneState(header=Header(stamp_ns=(i + 1) * 100_000_000), cell=cell.id, qpos=qpos) for i in range(3)]
    assert cam.handle("state", st[0]) == []  # off until switched on
    assert cam.handle("enable", _wire(Enable(node="depth_camera", enabled=True))) == []  # not its name
    assert cam.handle("state", st[1]) == []
    cam.handle("enable", _wire(Enable(node="cam", enabled=True, reason="observing the hole")))
    frame = cam.handle("state", st[2])
    assert [n for n, _ in frame] == ["depth", "camera_info", "points", "pose"]
    cam.handle("enable", Enable(node="cam", enabled=False))
    assert cam.handle("state", SceneState(header=Header(stamp_ns=10**9), cell=cell.id, qpos=qpos)) == []
    cam.close()
    points, pose = dict(frame)["points"], dict(frame)["pose"]

    tracker = TRACKER.make_logic({}, cell=cell)  # start_enabled: works as before until told otherwise
    tracker.handle("gripper", GripperState(opening=OPENING, grasped=True, object=name))
    assert [n for n, _ in tracker.handle("points", points)] == ["object_pose"]
    tracker.handle("enable", Enable(node="tracker", enabled=False))
    assert tracker.handle("points", points) == []
    tracker.handle("enable", Enable(node="tracker", enabled=True))
    assert [n for n, _ in tracker.handle("points", points)] == ["object_pose"]

    hole = HOLE.make_logic({"start_enabled": False}, cell=cell)
    hole.handle("target", PoseStamped(header=Header(frame_id="base"), pose=Pose.from_matrix(cell.hole_poses()[0])))
    assert hole.handle("points", points) + hole.handle("pose", pose) == []
    hole.handle("enable", Enable(node="hole_estimator", enabled=True))
    assert [n for n, _ in hole.handle("points", points) + hole.handle("pose", pose)] == ["hole"]


def test_the_depth_camera_switches_mode_when_the_master_asks_and_the_tracker_follows(cell, caplog):
    """pbd.Enable.mode switches the camera's mode from the next frame (camera_info and the points say so); without
    a stride it keeps the parameters' point density; an unknown mode is refused and the mode kept; "" goes back to
    the parameters. The tracker takes the new focal length from camera_info without losing its track."""
    from schemas import Enable

    sv = SimViews(cell, mode="424x240", stride=1)
    name, h = cell.sample_body_names[0], float(cell.sample_heights[0])
    T_ts = held_pose(np.random.default_rng(5), z_range=(0.03 - h / 2, 0.031 - h / 2))  # grasped near its top
    q = sv.ik_optical(optical_pose_looking_at(cell, np.array([0.3, 0.15, 0.0]), 0.4, tool_down_R(0.4)))
    qpos = sv.scene_qpos(q, OPENING, held=(name, T_ts))
    sv.close()
    cam = CAMERA.make_logic({"mode": "424x240", "points_stride": 1}, cell=cell)
    tracker = TRACKER.make_logic({}, cell=cell)
    tracker.handle("gripper", GripperState(opening=OPENING, grasped=True, object=name))
    stamp = iter(range(1, 100))

    def frame():
        out = dict(cam.handle("state", SceneState(header=Header(stamp_ns=next(stamp) * 10**9), cell=cell.id,
                                                  qpos=qpos)))
        return out["camera_info"], out["points"], out["depth"]

    info, pts, depth = frame()
    assert (info.width, info.height, depth.data.shape) == (424, 240, (240, 424))
    tracker.handle("camera_info", _wire(info))
    assert dict(tracker.handle("points", _wire(pts)))["object_pose"].tracking
    n424 = len(pts.points)
    cam.handle("enable", Enable(node="depth_camera", enabled=True, mode="848x480"))
    info, pts, depth = frame()
    assert (info.width, info.height, depth.data.shape) == (848, 480, (480, 848))
    assert info.fx == pytest.approx(2 * 216.4857, rel=1e-4)
    assert abs(len(pts.points) - n424) < 0.3 * n424  # stride 2: the density of 424x240 at stride 1
    tracker.handle("camera_info", _wire(info))
    assert tracker.tracker.params.focal_px == info.fx
    cam.handle("enable", Enable(node="depth_camera", enabled=True, mode="848x480/1"))
    assert len(frame()[1].points) > 3 * n424
    with caplog.at_level("ERROR"):
        cam.handle("enable", Enable(node="depth_camera", enabled=True, mode="1280x720"))
    assert "refused" in caplog.text
    assert frame()[0].width == 848  # kept
    cam.handle("enable", Enable(node="other", enabled=True, mode="424x240"))  # not its name
    assert frame()[0].width == 848
    cam.handle("enable", Enable(node="depth_camera", enabled=True, mode=""))
    info, pts, _ = frame()
    assert info.width == 424 and abs(len(pts.points) - n424) < 0.01 * n424  # (dropouts differ per frame)
    cam.close()
