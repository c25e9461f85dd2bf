"""Tests of the D435 depth camera model (sim/camera.py): geometry, noise, invalid pixels, determinism."""

import math

import numpy as np
import pytest

from sim.camera import (
    D435DepthModel,
    D435Params,
    DepthRenderer,
    apply_d435_model,
    calibration_scene_xml,
    depth_to_points,
)
from sim.bench import bench_camera

import mujoco

MODES = ("848x480", "424x240")
NO_DROPOUT = D435Params(dropout_fraction=0.0)


@pytest.fixture(scope="module")
def calib_model():
    return mujoco.MjModel.from_xml_string(calibration_scene_xml(box_center_xy_m=(0.0, 0.0)))


@pytest.fixture(scope="module")
def renderers(calib_model):
    rs = {mode: DepthRenderer(calib_model, "d435", mode) for mode in MODES}
    yield rs
    for r in rs.values():
        r.close()


def wall_only(r: DepthRenderer, z: float) -> None:
    r.set_qpos(np.array([z, z + 1.0]))  # box hidden behind the wall


# ------------------------------------------------------------------------------------------------ intrinsics


@pytest.mark.parametrize("mode", MODES)
def test_intrinsics_consistent_with_fov(mode):
    p = D435Params()
    fx, fy, cx, cy, w, h = p.intrinsics(mode)
    assert (w, h) == tuple(int(s) for s in mode.split("x"))
    assert fx == fy  # square pixels, as MuJoCo renders them
    assert math.degrees(2 * math.atan(0.5 * h / fy)) == pytest.approx(58.0, abs=1e-9)
    hfov = math.degrees(p.fov_h_rad(mode))
    assert hfov == pytest.approx(88.8, abs=0.05)
    assert abs(hfov - math.degrees(p.fov_h_datasheet_rad)) <= 3.0  # datasheet 87 +/- 3 deg
    assert (cx, cy) == ((w - 1) / 2, (h - 1) / 2)
    assert p.sigma_z_m(1.0, mode) == pytest.approx(1.0**2 * 0.08 / (fx * 0.05))


def test_lower_mode_halves_focal_length_and_min_z():
    p = D435Params()
    assert p.intrinsics("424x240")[0] == pytest.approx(0.5 * p.intrinsics("848x480")[0])
    assert p.mode("424x240").min_z_m < p.mode("848x480").min_z_m
    with pytest.raises(ValueError, match="unknown D435 mode"):
        p.mode("640x480")


# ------------------------------------------------------------------------------------------------ true depth


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("z", [0.4, 1.0, 2.5])
def test_true_depth_of_fronto_parallel_wall(renderers, mode, z):
    r = renderers[mode]
    wall_only(r, z)
    depth = r.render_true_depth()
    assert depth.dtype == np.float32 and depth.shape == (r.mode.height, r.mode.width)
    # Along the optical axis, so the same in the corners as in the centre (the range there is 1.7 x larger).
    assert np.max(np.abs(depth - z)) < 1e-3


TILTED_XML = """<mujoco>
  <statistic extent="1" center="0 0 0"/>
  <visual><global offwidth="848" offheight="480"/><map znear="0.01" zfar="40"/></visual>
  <worldbody>
    <camera name="cam" pos="0 0 0" fovy="58"/>
    <body pos="0 0 -1" euler="20 -30 0"><geom type="box" size="20 20 0.01" pos="0 0 -0.01"/></body>
  </worldbody>
</mujoco>"""


@pytest.mark.parametrize("mode", MODES)
def test_true_depth_of_tilted_plane_matches_published_intrinsics(mode):
    """Per-pixel analytic depth from (fx, fy, cx, cy) fixes focal length, principal point and pixel centres."""
    model = mujoco.MjModel.from_xml_string(TILTED_XML)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    n_world = data.geom_xmat[0].reshape(3, 3)[:, 2]  # plane normal; the front face passes through (0, 0, -1)
    p0 = np.array([0.0, 0.0, -1.0])
    fx, fy, cx, cy, w, h = D435Params().intrinsics(mode)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    ray_opt = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, float)], -1)
    ray_world = ray_opt * np.array([1.0, -1.0, -1.0])  # camera at the origin, looking along world -z
    expected = (n_world @ p0) / (ray_world @ n_world)
    with DepthRenderer(model, "cam", mode) as r:
        depth = r.render_true_depth()
    assert expected.min() < 0.6 and expected.max() > 4.0  # the plane really is tilted across the image
    # 0.25 mm: a 0.1 px error in the principal point or a 0.03 % error in the focal length already exceeds it.
    assert np.max(np.abs(depth - expected)) < 2.5e-4


# ------------------------------------------------------------------------------------------------ noise


@pytest.mark.parametrize("z", [0.5, 1.0])
def test_point_cloud_of_wall_lies_on_it_with_modelled_sigma(renderers, z):
    r = renderers["848x480"]
    wall_only(r, z)
    rng = np.random.default_rng(42)
    pts = np.concatenate([depth_to_points(r.render(rng), r.intrinsics) for _ in range(2)])
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and len(pts) > 0.9 * 2 * 848 * 480
    resid = pts[:, 2].astype(np.float64) - z  # distance to the plane z = const in the optical frame
    sigma = float(D435Params().sigma_z_m(z))
    rms = math.sqrt(np.mean(resid**2))
    assert abs(rms / sigma - 1.0) < 0.2, (rms, sigma)
    assert abs(np.mean(resid)) < 0.05 * sigma + 1e-5  # unbiased
    # x, y back-projected from the same pixels: the cloud spans the image's field of view at that depth.
    assert np.max(pts[:, 0]) / z == pytest.approx(0.5 * 847 / r.intrinsics[0], rel=0.02)
    assert np.min(pts[:, 1]) / z == pytest.approx(-0.5 * 479 / r.intrinsics[1], rel=0.02)


def test_noise_is_independent_between_pixels_and_frames():
    """The table draw: within a frame neighbours are uncorrelated; at one pixel, frames are uncorrelated, so the
    mean of K frames has RMS sigma / sqrt(K) (a frozen noise pattern would not average out)."""
    z = 1.5
    p = D435Params(dropout_fraction=0.0, stereo_occlusion=False, depth_unit_m=1e-4, max_range_m=6.0)  # 0.1 mm units
    m = D435DepthModel(p, "424x240")
    rng = np.random.default_rng(11)
    frames = np.array([m(np.full((240, 424), z, np.float32), rng) * 1e-4 - z for _ in range(16)])
    sigma = float(p.sigma_z_m(z, "424x240"))
    assert np.sqrt(np.mean(frames**2)) == pytest.approx(sigma, rel=0.02)
    a, b = frames[0].ravel(), frames[1].ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.02  # same pixel, two frames
    assert abs(np.corrcoef(a[:-1], a[1:])[0, 1]) < 0.02  # neighbouring pixels
    assert np.sqrt(np.mean(frames.mean(axis=0) ** 2)) == pytest.approx(sigma / 4, rel=0.05)


def test_noise_grows_with_square_of_depth():
    p = D435Params(dropout_fraction=0.0, stereo_occlusion=False)
    rng = np.random.default_rng(0)
    rms = []
    for z in (1.0, 2.0, 4.0):
        d = apply_d435_model(np.full((480, 848), z, np.float32), p, "848x480", rng)
        rms.append(math.sqrt(np.mean((d * 1e-3 - z) ** 2)))
        assert rms[-1] == pytest.approx(float(p.sigma_z_m(z)), rel=0.05)
    assert rms[2] / rms[0] == pytest.approx(16.0, rel=0.05)


# ------------------------------------------------------------------------------------------------ invalid pixels


def test_edges_and_stereo_shadow_of_box_in_front_of_wall(calib_model):
    """Box front face at 0.5 m, |x|, |y| <= 0.05 m, in front of a wall at 1.0 m; 848x480, no random dropout."""
    with DepthRenderer(calib_model, "d435", "848x480", NO_DROPOUT) as r:
        r.set_qpos(np.array([1.0, 0.5]))
        true = r.render_true_depth()
        depth = r.render(np.random.default_rng(1))
    fx, _, cx, cy, _, _ = r.intrinsics
    row = int(round(cy))
    t, d = true[row], depth[row]
    box_cols = np.flatnonzero(np.abs(t - 0.5) < 1e-3)
    u_left, u_right = box_cols[0], box_cols[-1]
    assert u_left == math.ceil(cx - fx * 0.1) and u_right == math.floor(cx + fx * 0.1)

    # Depth discontinuities: both sides of each box edge are invalid.
    assert np.all(d[u_left - 1 : u_left + 1] == 0) and np.all(d[u_right : u_right + 2] == 0)
    assert np.all(d[u_left + 2 : u_right - 1] != 0)  # the box face itself is measured

    # Stereo shadow: the right imager (+x) cannot see the wall just LEFT of the box, over the disparity
    # difference fx b (1/0.5 - 1/1.0) = 21.6 px; just right of the box it sees the wall.
    shadow = fx * 0.05 * (1 / 0.5 - 1 / 1.0)
    first_seen = u_left - fx * 0.05 * (1 / 0.5) + fx * 0.05 / 1.0  # wall column whose r equals the box edge's
    assert np.all(d[math.ceil(first_seen) : u_left] == 0)
    assert np.all(d[math.floor(first_seen) - 12 : math.floor(first_seen)] != 0)
    left_run = u_left - 1 - np.flatnonzero(d[: u_left - 1] != 0)[-1]
    assert abs(left_run - shadow) <= 2.0  # shadow plus the 1 px edge band
    assert np.all(d[u_right + 2 : u_right + 60] != 0)

    # The band at the left of the image that the right imager does not see (wall at 1 m: 21.6 px).
    band = fx * 0.05 / 1.0
    assert np.all(depth[:, : math.floor(band - 0.5)] == 0)
    assert np.all(depth[:, math.ceil(band) : 300] != 0)


def _brute_force_invalid(m: D435DepthModel, z: np.ndarray) -> np.ndarray:
    """The model's deterministic invalid pixels straight from their definitions, O(W^2) per row."""
    p = m.params
    w = z.shape[1]
    r = np.arange(w, dtype=np.float32) - m._fb / z
    later = np.triu(np.ones((w, w), bool), 1)  # later[u, u'] = u' > u
    occluded = np.any((r[:, None, :] <= r[:, :, None]) & later, axis=2)
    return occluded | (r < -0.5) | (z < p.mode(m.mode.name).min_z_m) | (z > p.max_range_m)


def test_stereo_occlusion_matches_brute_force_definition():
    """The windowed running minimum equals: occluded iff some u' > u has u' - d(u') <= u - d(u)."""
    rng = np.random.default_rng(3)
    p = D435Params(edge_radius_px=0, dropout_fraction=0.0, max_range_m=60.0)
    m = D435DepthModel(p, "424x240")
    for _ in range(5):
        # Random piecewise-constant rows with near objects (large disparities) and far ones.
        z = np.repeat(rng.uniform(0.2, 50.0, size=(240, 53)).astype(np.float32), 8, axis=1)
        z[:, rng.integers(0, 424, 30)] = rng.uniform(0.11, 0.3, 30).astype(np.float32)
        z[rng.random(z.shape) < 0.01] = np.inf
        assert np.array_equal(m.invalid_mask(z), _brute_force_invalid(m, z))


def test_stereo_occlusion_exact_where_only_a_few_rows_and_columns_can_be_hidden():
    """Smooth slanted surfaces (r strictly increasing: bands skipped) with a near box in one band and a narrow
    near post at the right edge in another (column ranges restricted): still exactly the definition."""
    p = D435Params(edge_radius_px=0, dropout_fraction=0.0)
    m = D435DepthModel(p, "424x240")
    v, u = np.mgrid[0:240, 0:424].astype(np.float32)
    z = 1.0 + 0.002 * u + 0.001 * v  # a slanted plane: disparity falls slowly along each row
    z[100:130, 200:260] = 0.35  # a box
    z[10:20, 415:] = 0.25  # a post at the right edge of the image
    z[200, 300] = 0.2  # one near pixel
    z = z.astype(np.float32)
    got = m.invalid_mask(z)
    assert np.array_equal(got, _brute_force_invalid(m, z))
    assert got[110, 150:199].any() and not got[50, 20:].any()  # box shadow; clean row


def test_edge_test_matches_separable_filter_definition():
    """max(d) > (1 + edge_rel_jump) min(d) over the (2r+1)^2 window (edge pixels use the pixels present)."""
    rng = np.random.default_rng(4)
    for rad in (1, 2):
        p = D435Params(edge_radius_px=rad, dropout_fraction=0.0, stereo_occlusion=False)
        m = D435DepthModel(p, "424x240")
        z = np.repeat(np.repeat(rng.uniform(0.3, 5.0, (30, 53)), 8, 0), 8, 1).astype(np.float32)
        z += rng.uniform(0.0, 0.01, z.shape).astype(np.float32)
        z[rng.random(z.shape) < 0.002] = np.inf
        d = m._fb / z
        pad = lambda a: np.pad(a, rad, mode="edge")  # noqa: E731
        win = [pad(d)[i : i + 240, j : j + 424] for i in range(2 * rad + 1) for j in range(2 * rad + 1)]
        edges = np.max(win, axis=0) > m._jump * np.min(win, axis=0)
        expected = edges | (z < p.mode("424x240").min_z_m) | (z > p.max_range_m)
        got = m.invalid_mask(z)
        assert 0.05 < edges.mean() < 0.8 and np.array_equal(got, expected)


def test_min_and_max_range(renderers):
    p = D435Params(dropout_fraction=0.0)
    rng = np.random.default_rng(0)
    for mode in MODES:
        h, w = p.intrinsics(mode)[5], p.intrinsics(mode)[4]
        min_z = p.mode(mode).min_z_m
        assert not np.any(apply_d435_model(np.full((h, w), min_z - 0.005, np.float32), p, mode, rng))
        assert np.mean(apply_d435_model(np.full((h, w), min_z + 0.005, np.float32), p, mode, rng) != 0) > 0.5
        assert not np.any(apply_d435_model(np.full((h, w), 10.5, np.float32), p, mode, rng))
        assert np.mean(apply_d435_model(np.full((h, w), 9.5, np.float32), p, mode, rng) != 0) > 0.9
        assert not np.any(apply_d435_model(np.full((h, w), np.inf, np.float32), p, mode, rng))  # no surface
    # Rendered: a wall at 0.15 m is too close for 848x480 (Min-Z 0.195 m), not for 424x240 (0.105 m).
    for mode, any_valid in (("848x480", False), ("424x240", True)):
        r = renderers[mode]
        wall_only(r, 0.15)
        assert bool(np.any(r.render(rng))) is any_valid
    r = renderers["848x480"]
    wall_only(r, 12.0)  # beyond the 10 m maximum range
    assert not np.any(r.render(rng))


def test_random_dropout_fraction():
    p = D435Params(dropout_fraction=0.01, stereo_occlusion=False)
    d = apply_d435_model(np.full((480, 848), 1.0, np.float32), p, "848x480", np.random.default_rng(5))
    assert np.mean(d == 0) == pytest.approx(1 - math.exp(-0.01), abs=0.001)  # uniform with replacement
    p0 = D435Params(dropout_fraction=0.0, stereo_occlusion=False)
    assert np.all(apply_d435_model(np.full((480, 848), 1.0, np.float32), p0, "848x480", np.random.default_rng(5)))


def test_bad_true_depth_is_rejected():
    rng = np.random.default_rng(0)
    z = np.full((240, 424), 1.0, np.float32)
    with pytest.raises(ValueError, match="shape"):
        apply_d435_model(z, D435Params(), "848x480", rng)
    z[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        apply_d435_model(z, D435Params(), "424x240", rng)
    with pytest.raises(ValueError, match="Generator"):
        apply_d435_model(np.ones((240, 424), np.float32), D435Params(), "424x240", None)


# ------------------------------------------------------------------------------------------------ determinism


def test_same_seed_same_frame_different_seed_different_frame(renderers):
    r = renderers["848x480"]
    r.set_qpos(np.array([1.0, 0.5]))
    a = r.render(np.random.default_rng(7))
    b = r.render(np.random.default_rng(7))
    c = r.render(np.random.default_rng(8))
    assert a.dtype == np.uint16 and np.array_equal(a, b)
    assert np.mean(a != c) > 0.5


# ------------------------------------------------------------------------------------------------ frames


POSE_XML = """<mujoco>
  <statistic extent="1" center="0 0 0"/>
  <visual><global offwidth="848" offheight="480"/><map znear="0.01" zfar="40"/></visual>
  <worldbody>
    <body name="mount" pos="0.3 -0.2 0.9" euler="15 -25 40">
      <camera name="cam" pos="0.02 0 0" xyaxes="0 -1 0 0.6 0 0.8" fovy="58"/>
    </body>
    <body name="target" pos="0 0 0">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.01"/>
    </body>
  </worldbody>
</mujoco>"""


def test_optical_frame_pose_convention():
    model = mujoco.MjModel.from_xml_string(POSE_XML)
    with DepthRenderer(model, "cam", "848x480") as r:
        T = r.camera_pose()  # T_world_camera_optical
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.linalg.det(T[:3, :3]) == pytest.approx(1)
        pos, quat = r.camera_pose_pos_quat()
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, quat)  # (w, x, y, z)
        assert np.allclose(R.reshape(3, 3), T[:3, :3]) and np.allclose(pos, T[:3, 3])
        # MuJoCo cameras look along their -z with +y up: optical z = -mujoco z, optical y = -mujoco y.
        R_mj = r.data.cam_xmat[r.camera_id].reshape(3, 3)
        assert np.allclose(T[:3, 2], -R_mj[:, 2]) and np.allclose(T[:3, 1], -R_mj[:, 1])

        # A point 0.6 m ahead, right of and below the axis: positive z, projects where the depth image shows it.
        p_opt = np.array([0.12, 0.07, 0.6])
        p_world = T[:3, :3] @ p_opt + T[:3, 3]
        qpos = np.concatenate([p_world, [1.0, 0.0, 0.0, 0.0]])
        r.set_qpos(qpos)
        p_back = np.linalg.inv(r.camera_pose()) @ np.append(p_world, 1.0)
        assert p_back[2] > 0 and np.allclose(p_back[:3], p_opt)
        fx, fy, cx, cy, _, _ = r.intrinsics
        u, v = fx * p_opt[0] / p_opt[2] + cx, fy * p_opt[1] / p_opt[2] + cy
        assert u > cx and v > cy  # x right, y down
        depth = r.render_true_depth()
    hit = np.isfinite(depth)
    vs, us = np.nonzero(hit)
    assert 50 < hit.sum() < 2000  # the ball, nothing else
    assert us.mean() == pytest.approx(u, abs=0.5) and vs.mean() == pytest.approx(v, abs=0.5)
    rng_ = np.linalg.norm(p_opt)
    expected = (rng_ - 0.01) * p_opt[2] / rng_  # front of the ball along the ray through its centre
    assert depth[int(round(v)), int(round(u))] == pytest.approx(expected, abs=1e-3)


def test_depth_to_points_exact_and_strided():
    K = (400.0, 410.0, 3.5, 2.5, 8, 6)
    d = np.zeros((6, 8), np.uint16)
    d[0, 0], d[2, 6], d[5, 1], d[4, 4] = 1000, 2000, 500, 1500
    pts = depth_to_points(d, K)
    expected = np.array(
        [
            [(0 - 3.5) / 400 * 1.0, (0 - 2.5) / 410 * 1.0, 1.0],
            [(6 - 3.5) / 400 * 2.0, (2 - 2.5) / 410 * 2.0, 2.0],
            [(4 - 3.5) / 400 * 1.5, (4 - 2.5) / 410 * 1.5, 1.5],
            [(1 - 3.5) / 400 * 0.5, (5 - 2.5) / 410 * 0.5, 0.5],
        ],
        np.float32,
    )
    assert pts.dtype == np.float32 and np.allclose(pts, expected, atol=1e-7)
    strided = depth_to_points(d, K, stride=2)  # rows 0, 2, 4 and columns 0, 2, 4, 6
    assert np.allclose(strided, expected[:3], atol=1e-7)
    assert np.allclose(depth_to_points(d, K, depth_unit=0.0001), expected / 10, atol=1e-7)
    with pytest.raises(ValueError):
        depth_to_points(d[:5], K)


# ------------------------------------------------------------------------------------------------ model checks


def test_model_requirements_are_loud():
    xml = calibration_scene_xml()
    small = xml.replace('offwidth="848" offheight="480"', 'offwidth="640" offheight="480"')
    with pytest.raises(ValueError, match='offwidth="848"'):
        DepthRenderer(mujoco.MjModel.from_xml_string(small), "d435", "848x480")
    DepthRenderer(mujoco.MjModel.from_xml_string(small), "d435", "424x240").close()  # fits that mode
    wrong_fov = mujoco.MjModel.from_xml_string(xml.replace('fovy="58"', 'fovy="45"'))
    with pytest.raises(ValueError, match='fovy="58"'):
        DepthRenderer(wrong_fov, "d435")
    far_near = mujoco.MjModel.from_xml_string(xml.replace('znear="0.01"', 'znear="0.3"'))
    with pytest.raises(ValueError, match="znear"):
        DepthRenderer(far_near, "d435")
    with pytest.raises(ValueError, match="not in the model"):
        DepthRenderer(mujoco.MjModel.from_xml_string(xml), "nope")


def test_renderer_leaves_callers_model_unchanged():
    model = mujoco.MjModel.from_xml_string(calibration_scene_xml())
    assert model.vis.quality.offsamples == 4  # MuJoCo's default multisampling
    with DepthRenderer(model, "d435", "424x240") as r:
        r.render_true_depth()
    assert model.vis.quality.offsamples == 4  # zeroed only while the renderer made its GL context


def test_bench_reports_noise_matching_model():
    out = bench_camera(seconds=0.3)
    assert out["fps_848x480"] > 0 and out["fps_424x240"] > 0  # figures only; speed is not asserted
    for z in ("0.3", "1.0"):
        assert out[f"depth_rmse_mm_at_{z}m"] == pytest.approx(out[f"model_sigma_mm_at_{z}m"], rel=0.2)
