"""The hole estimator from the master's viewpoints (tool vertical above the taught hole, the held sample and the
fingers in view, the disk turned since the demonstration), against the simulator's truth: found where the hole
is seen, the hole partly hidden by the held sample judged by its visible rim, and where it cannot be seen the
reason says why and from where (nodes.perception.hole; the node shell as the kinesthetic pipeline wires it).
Also the geometry the estimator's shadows and rim model rest on, each against a case worked by hand."""

import math

import numpy as np
import pytest

import schemas
from nodes.hole_estimator import NODE as HOLE
from nodes.perception import hole as H
from nodes.perception.bench import LIVE_CLASSES, _estimate, sample_model
from nodes.perception.gripper_filter import GripperFilter
from nodes.perception.scenes import SimViews, held_pose, tool_vertical_q, turned_target
from schemas import CameraInfo, GripperState, Header, Pose, PointCloud, PoseStamped
from sim.cell import build_cell

R_S = 0.0295 / 2
R_HOLE = 0.0302 / 2


@pytest.fixture(scope="module")
def live():
    """Cell seed 1, hole 2, the disk turned 17 deg since the demonstration (the true hole 24 mm from the target),
    a sample held near its top; renders views with the tool vertical above the target at 424x240 and 848x480."""
    cell = build_cell(seed=1)
    holes = cell.hole_poses()
    target = turned_target(cell, holes[2], math.radians(17.0), (0.0005, -0.0003))
    rng = np.random.default_rng(3)
    h = float(cell.sample_heights[0])
    T_ts = held_pose(rng, z_range=(0.03 - h / 2, 0.031 - h / 2))
    opening = 2 * R_S / math.sin(cell.params.gripper.pad_half_angle)
    views = {m: SimViews(cell, mode=m, stride=1 if m == "424x240" else 2) for m in ("424x240", "848x480")}
    est = H.HoleEstimator(sample_model(R_S, h))
    gf = GripperFilter(cell)

    def view(mode, height, offset, yaw=0.4):
        sv = views[mode]
        q, _ = tool_vertical_q(sv, target, height, offset, yaw)
        f = sv.render(sv.scene_qpos(q, opening, held=(cell.sample_body_names[0], T_ts)), np.random.default_rng(5))
        return f, _estimate(est, gf, f, target, opening, sv.intrinsics)[0]

    yield cell, holes[2], target, opening, view, views
    for sv in views.values():
        sv.close()


def _err_mm(res, T_true):
    return 1e3 * float(np.linalg.norm(res.position - T_true[:3, 3]))


@pytest.mark.parametrize("height", [0.055, 0.11, 0.17])
def test_the_camera_over_the_target_finds_the_hole_at_424x240(live, height):
    """The camera above the taught target (the TCP 64 mm off it): the hole the disk brought 24 mm away is found
    within 0.3 mm from 0.13 to 0.25 m, nearer than the 848x480 mode can see."""
    _, T_true, _, _, view, _ = live
    _, res = view("424x240", height, LIVE_CLASSES["camera_over_target"])
    assert res.found and res.centre_source == "circle_edge", res.detail
    assert _err_mm(res, T_true) < 0.3


def test_848x480_sees_nothing_nearer_than_its_minimum_range_and_says_so(live):
    _, T_true, _, _, view, _ = live
    _, res = view("848x480", 0.08, LIVE_CLASSES["camera_over_target"])  # the disk 0.16 m from the lens
    assert not res.found and res.reason == H.EMPTY_CROP
    assert "minimum range" in res.detail and "0.158 m from the target" in res.detail
    _, res = view("848x480", 0.17, LIVE_CLASSES["camera_over_target"])
    assert res.found and _err_mm(res, T_true) < 0.3


def test_a_hole_partly_hidden_by_the_held_sample_is_judged_by_its_visible_rim(live):
    """The TCP 55 mm above the target: the held sample's shadow covers most of the target's hole area, the hole
    itself (24 mm away) borders it; its visible rim gives the centre."""
    _, T_true, _, _, view, _ = live
    _, res = view("424x240", 0.055, LIVE_CLASSES["over_target"], yaw=-2.0)
    assert res.found and res.centre_source == "circle_visible", res.detail
    assert res.candidates[res.chosen].accepted and res.candidates[res.chosen].inner
    assert _err_mm(res, T_true) < 0.3


def test_the_hole_behind_the_tool_is_reported_occluded_with_the_viewpoint_that_would_do(live):
    """The skill's transport end (the TCP 40 mm short of the hole, 55 mm above the disk): the hole lies behind
    the held sample as the camera sees it. No estimate; the reason and message say so and what to do."""
    _, _, target, _, view, _ = live
    _, res = view("424x240", 0.055, LIVE_CLASSES["behind_target"])
    assert not res.found and res.reason == H.OCCLUDED
    assert "shadow of the gripper / held sample" in res.detail and "camera's side of the tool" in res.detail
    assert np.array_equal(res.T_base_hole, target)  # the demonstrated target stands


def test_the_node_as_the_pipeline_wires_it_reports_the_live_failure_then_finds_the_hole(live):
    """The hole_estimator node fed as pipelines/kinesthetic.yaml feeds it (points and pose of the depth camera,
    camera_info, the gripper state, the master's hole_target), via the codec: at the transport's end it says
    occluded in its message; with the camera brought over the target it publishes the fused hole."""
    cell, T_true, target, opening, view, views = live

    def wire(m):
        return schemas.decode(schemas.encode(m))

    node = HOLE.make_logic({}, cell=cell)
    fx, fy, cx, cy, w, h = views["424x240"].intrinsics
    node.handle("camera_info", wire(CameraInfo(header=Header(stamp_ns=1), width=w, height=h, fx=fx, fy=fy, cx=cx,
                                               cy=cy)))
    node.handle("target", wire(PoseStamped(header=Header(frame_id="base"), pose=Pose.from_matrix(target))))
    node.handle("gripper", wire(GripperState(opening=opening, grasped=True, object=cell.sample_body_names[0])))
    out = []
    for k, (height, cls) in enumerate([(0.055, "behind_target"), (0.17, "camera_over_target"),
                                       (0.11, "camera_over_target")]):
        f, _ = view("424x240", height, LIVE_CLASSES[cls])
        hd = Header(stamp_ns=(k + 2) * 10**8, frame_id="d435_optical")
        node.handle("points", wire(PointCloud(header=hd, points=f.points)))
        [(_, msg)] = node.handle("pose", wire(PoseStamped(header=Header(stamp_ns=hd.stamp_ns, frame_id="base"),
                                                          pose=Pose.from_matrix(f.T_base_optical))))
        out.append(msg)
    assert not out[0].found and out[0].reason == H.OCCLUDED and "camera's side" in out[0].message
    assert out[1].found and out[2].found and out[2].fused and out[2].views == 2
    assert 1e3 * np.linalg.norm(out[2].pose.matrix()[:3, 3] - T_true[:3, 3]) < 0.3


def test_a_neighbour_hole_is_never_taken_for_the_hidden_one():
    """The true hole hidden behind the tool, its neighbour (80 mm away) in the crop: no candidate, not the wrong
    hole (candidates lie within max_offset of the target)."""
    cell = build_cell(seed=2)
    sv = SimViews(cell, mode="424x240", stride=1)
    try:
        holes = cell.hole_poses()
        opening = 2 * R_S / math.sin(cell.params.gripper.pad_half_angle)
        est, gf = H.HoleEstimator(sample_model(R_S, 0.03)), GripperFilter(cell)
        rng = np.random.default_rng(0)
        T_ts = held_pose(rng, z_range=(0.03 - 0.015, 0.031 - 0.015))
        for k, off in enumerate((-0.03, -0.04, -0.05)):
            target = holes[k]
            q, _ = tool_vertical_q(sv, target, 0.07 + 0.02 * k, off, 0.3 + k)
            f = sv.render(sv.scene_qpos(q, opening, held=(cell.sample_body_names[0], T_ts)), rng)
            res = _estimate(est, gf, f, target, opening, sv.intrinsics)[0]
            if res.found:
                d = np.linalg.norm(holes[:, :3, 3] - res.position, axis=1)
                assert int(np.argmin(d)) == k
            assert all(np.linalg.norm(c.centroid_base - target[:3, 3]) < H.HoleParams().max_offset
                       for c in res.candidates if c.accepted)
    finally:
        sv.close()


# -- the geometry, by hand ------------------------------------------------------------------------------------


def test_shadow_of_a_box_from_a_point_is_its_central_projection():
    """A 10 mm cube centred 50 mm above the plane z = 0, seen from 100 mm straight above its centre: its shadow is
    the square of its top face (55 mm up, the nearer to the camera) scaled by 100 / (100 - 55); a camera below
    its top casts none."""
    plane = H.Plane(np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(0, int))
    cube = np.array([[x, y, z] for x in (-0.005, 0.005) for y in (-0.005, 0.005) for z in (0.045, 0.055)])
    sh = H.shadow_on_plane([cube], [np.array([0.0, 0.0, 0.1])], plane, np.zeros(3), np.eye(3), 0.05)
    side = 0.01 * 0.1 / (0.1 - 0.055)
    assert sh.area == pytest.approx(side**2, rel=1e-6)
    assert H.shadow_on_plane([cube], [np.array([0.0, 0.0, 0.05])], plane, np.zeros(3), np.eye(3), 0.05) is None


def test_outside_footprint_is_what_the_image_does_not_cover():
    """A camera 0.2 m straight above the plane, looking down: its image covers w / fx x 0.2 by h / fy x 0.2; of
    the square of 0.2 m side the rest is outside."""
    plane = H.Plane(np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(0, int))
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical z down, x along the plane's x
    T[2, 3] = 0.2
    intr = (200.0, 200.0, 99.5, 49.5, 200, 100)
    rest = H.outside_footprint(intr, T, plane, np.zeros(3), np.eye(3), 0.1, inset_px=0.0)
    covered = (199 / 200 * 0.2) * (99 / 200 * 0.2)
    assert rest.area == pytest.approx(0.2**2 - covered, rel=1e-3)
    # a square inside the image (its four corners in view: all of it, the footprint being convex) has no rest,
    # and one a little larger than the image's short side has the strips beyond it
    assert H.outside_footprint(intr, T, plane, np.zeros(3), np.eye(3), 0.049, inset_px=0.0) is None
    strip = H.outside_footprint(intr, T, plane, np.zeros(3), np.eye(3), 0.051, inset_px=0.0)
    assert strip.area == pytest.approx(0.102**2 - 0.102 * (99 / 200 * 0.2), rel=1e-3)


def test_edge_offsets_put_the_near_rim_a_pixel_and_a_half_out_and_the_far_rim_on_it():
    """Camera 0.2 m above a point 30 mm from the hole centre (slope 0.15 at the rim): at 424x240 (focal 216 px)
    the rim vertex facing the camera is (1 + 0.5) px out, the one facing away on the rim when x = t u.d 0.03 f
    passes 1.7 (linearly before); straight above the hole every vertex alike."""
    f = 216.0
    a = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    V = R_HOLE * np.column_stack([np.cos(a), np.sin(a)])
    cam = np.array([-0.03, 0.0, 0.2])  # the camera on the -x side: vertex at a = pi faces it
    off = H.edge_offsets(V, np.zeros(2), cam, f, 0.03, 0.2 / f)
    px_near = np.hypot(0.03 - R_HOLE, 0.2) / f
    assert off[18] == pytest.approx(1.5 * px_near, rel=1e-6)
    x_far = (0.03 + R_HOLE) / 0.2 * 0.03 * f
    assert off[0] == pytest.approx(max(0.0, 1.5 * np.hypot(0.03 + R_HOLE, 0.2) / f * (1 - x_far / 1.7)), abs=1e-9)
    above = H.edge_offsets(V, np.zeros(2), np.array([0.0, 0.0, 0.2]), f, 0.03, 0.2 / f)
    x_above = R_HOLE / 0.2 * 0.03 * f  # the same slope all round: an even offset, no pull on the centre
    assert np.allclose(above, 1.5 * np.hypot(R_HOLE, 0.2) / f * (1 - x_above / 1.7))


def test_fit_circle_offsets_recovers_the_centre_of_a_rim_pushed_out_on_one_side():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 80)
    off = 0.0012 * np.clip(-np.cos(a), 0, None)  # pushed out on the -x side only
    c_true = np.array([0.002, -0.001])
    V = c_true + (R_HOLE + off + 0.0003)[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    V += rng.normal(0, 5e-5, V.shape)
    c, e, rms = H.fit_circle_offsets(V, R_HOLE + off)
    assert np.linalg.norm(c - c_true) < 3e-5 and e == pytest.approx(0.0003, abs=3e-5) and rms < 1e-4
    plain = H.fit_circle(V, 0.0005, R_HOLE)[0]
    assert np.linalg.norm(plain - c_true) > 3e-4  # what the model corrects


def test_thinning_the_inside_keeps_the_contours():
    """A dense plate (0.5 mm spacing) with a 30 mm hole: thinned at 1 mm, a third of the points, the same inner
    contour (area within 1 %, centre within 0.05 mm)."""
    g = np.arange(-0.04, 0.04, 0.0005)
    X, Y = np.meshgrid(g, g)
    uv = np.column_stack([X.ravel(), Y.ravel()])
    uv = uv[np.hypot(uv[:, 0] - 0.003, uv[:, 1]) > R_HOLE]
    thin = H.thin_interior(uv, 0.001)
    assert len(thin) < 0.4 * len(uv)
    inner = [[c for c in H.concave_hull(p, 0.003) if c.inner][0] for p in (uv, thin)]
    assert inner[1].area == pytest.approx(inner[0].area, rel=0.01)
    assert np.linalg.norm(inner[1].centroid - inner[0].centroid) < 5e-5


def test_observation_tcp_puts_the_camera_over_the_taught_hole_and_it_is_found(live):
    """`nodes.perception.viewpoint.observation_tcp`: the optical centre lands camera_height straight above the
    target with the tool vertical; from there (IK by the arm's kinematics) the hole is found at 424x240."""
    from nodes.perception.viewpoint import observation_tcp

    cell, T_true, target, opening, _, views = live
    sv = views["424x240"]
    T = observation_tcp(cell, target, 0.2, yaw=0.7)
    T_opt = T @ np.linalg.inv(cell.T_flange_tcp) @ cell.T_flange_optical
    assert np.allclose(T_opt[:3, 3], target[:3, 3] + [0, 0, 0.2], atol=1e-9)
    assert T[:3, 2] @ np.array([0.0, 0.0, -1.0]) == pytest.approx(1.0)
    r = None
    for k in range(4):
        r = sv.kin.ik(T, np.array(cell.params.robot.home_q) + [0, 0, 0, 0, 0, k * np.pi / 2 - np.pi / 2], frame="tcp",
                      max_iterations=300)
        if r.success:
            break
    assert r.success
    f = sv.render(sv.scene_qpos(r.q, opening, held=(cell.sample_body_names[0], _grasp())),
                  np.random.default_rng(1))
    res = _estimate(H.HoleEstimator(sample_model(R_S, 0.03)), GripperFilter(cell), f, target, opening,
                    sv.intrinsics)[0]
    assert res.found and _err_mm(res, T_true) < 0.3
    with pytest.raises(ValueError):
        observation_tcp(cell, target, 0.0)


def _grasp():
    """T_tcp_sample of a sample grasped near its top (its centre 7 mm below the TCP, as in the taught skill)."""
    T = np.eye(4)
    T[2, 3] = 0.007
    return T
