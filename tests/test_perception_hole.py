"""Hole estimation (Algorithm 1, nodes.perception.hole) against the simulator's truth, on frames rendered with the
depth camera's renderer and D435 noise model (848x480, points every 2nd pixel, as the depth_camera node)."""

import math

import numpy as np
import pytest

from nodes.perception import hole as H
from nodes.perception.bench import sample_model
from nodes.perception.gripper_filter import GripperFilter
from nodes.perception.scenes import SimViews, draw_approach, held_pose
from sim.cell import build_cell
from sim.kinematics import inv_T, make_T, rot_x

R_HOLE = 0.0302 / 2


@pytest.fixture(scope="module")
def scene():
    cell = build_cell(seed=3)
    sv = SimViews(cell, mode="848x480", stride=2)
    rng = np.random.default_rng(7)
    T_ts = held_pose(rng)
    held = (cell.sample_body_names[0], T_ts)
    ap = draw_approach(sv, rng, hole=1, n_views=4, held=held)
    assert ap is not None
    gf = GripperFilter(cell)
    frames = []
    for T_bo, q in ap.views:
        f = sv.render(sv.scene_qpos(q, 0.0341, held=held), rng)
        frames.append((gf(f.points, 0.0341), f.T_base_optical))
    sv.close()
    return cell, ap, frames


@pytest.fixture(scope="module")
def near(scene):
    """The nearest view's cloud in the target frame, cropped, its plane and projection."""
    cell, ap, frames = scene
    pts, T_bo = frames[-1]
    P_base = H.transform_points(T_bo, pts)
    Pt = H.transform_cloud(P_base, ap.T_base_target)
    Pc = Pt[H.crop_cube(Pt, H.HoleParams().crop_side)]
    plane = H.segment_plane(Pc, 0.0015, 3, 200, seed=0)
    return P_base, Pt, Pc, plane


def test_transform_cloud_maps_base_to_target_frame(scene, near):
    _, ap, _ = scene
    P_base, Pt, _, _ = near
    T = ap.T_base_target
    assert np.allclose(H.transform_points(T, Pt), P_base, atol=1e-9)
    assert np.allclose(H.transform_cloud(T[:3, 3][None], T), 0.0, atol=1e-12)


def test_crop_keeps_exactly_the_cube(near):
    _, Pt, Pc, _ = near
    l = H.HoleParams().crop_side
    m = H.crop_cube(Pt, l)
    assert np.all(np.abs(Pt[m]) <= l / 2) and np.all(np.any(np.abs(Pt[~m]) > l / 2, axis=1))
    assert len(Pc) > 500


def test_plane_is_the_disk_top(scene, near):
    _, ap, _ = scene
    _, _, Pc, plane = near
    T_th = inv_T(ap.T_base_target) @ ap.T_base_hole_true  # the true hole in the target frame
    assert math.degrees(math.acos(abs(plane.normal @ T_th[:3, 2]))) < 1.0
    assert abs(plane.normal @ T_th[:3, 3] + plane.d) < 1e-3  # the true hole centre lies on it
    assert len(plane.inliers) > 0.5 * len(Pc)


def test_projected_inliers_lie_on_the_plane(near):
    _, _, Pc, plane = near
    proj, uv, R = H.project_inliers(Pc, plane)
    assert np.max(np.abs(proj @ plane.normal + plane.d)) < 1e-9
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.allclose(R[:, 2], plane.normal)
    origin = -plane.d * plane.normal
    assert np.allclose(origin + uv @ R[:, :2].T, proj, atol=1e-9)


def test_concave_hull_has_the_hole_as_an_inner_contour(scene, near):
    _, ap, _ = scene
    _, _, Pc, plane = near
    _, uv, R = H.project_inliers(Pc, plane)
    contours = H.concave_hull(uv, 0.003, 2.5)
    T_th = inv_T(ap.T_base_target) @ ap.T_base_hole_true
    hole_uv = (T_th[:3, 3] + plane.d * plane.normal) @ R[:, :2]
    inner = [c for c in contours if c.inner]
    d = [np.linalg.norm(c.centroid - hole_uv) for c in inner]
    c = inner[int(np.argmin(d))]
    assert min(d) < 2e-3
    assert abs(c.area / (math.pi * R_HOLE**2) - 1.0) < 0.3
    assert any(not c.inner and c.area > 3 * math.pi * R_HOLE**2 for c in contours)  # the disk top around it


def test_concave_hull_of_a_plate_with_a_hole():
    g = np.arange(-0.03, 0.0301, 0.001)
    X, Y = np.meshgrid(g, g)
    uv = np.column_stack([X.ravel(), Y.ravel()])
    uv = uv[np.hypot(uv[:, 0] - 0.005, uv[:, 1]) > 0.01]
    cs = H.concave_hull(uv, 0.002)
    inner = [c for c in cs if c.inner]
    outer = [c for c in cs if not c.inner]
    assert len(inner) == 1 and len(outer) == 1
    assert np.allclose(inner[0].centroid, [0.005, 0.0], atol=2e-4)
    assert abs(inner[0].area - math.pi * 0.01**2) < 0.08 * math.pi * 0.01**2
    assert abs(outer[0].area - 0.06**2) < 0.02 * 0.06**2
    assert H.concave_hull(uv[:2], 0.002) == []


def test_area_ratio_against_the_projected_model():
    r, h = 0.01475, 0.03
    a = H.object_projected_area(sample_model(r, h, n=4000), (0, 0, 1))
    assert abs(a / (math.pi * r * r) - 1) < 0.01
    side = H.object_projected_area(sample_model(r, h, n=4000), (1, 0, 0))  # seen from the side: a rectangle
    assert abs(side / (2 * r * h) - 1) < 0.02
    assert H.area_ratio(2.0, 1.0) == H.area_ratio(1.0, 2.0) == 0.5 and H.area_ratio(0.0, 1.0) == 0.0


def test_robust_circle_fit_ignores_outliers():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 80)
    P = np.column_stack([0.002 + 0.015 * np.cos(a), -0.001 + 0.015 * np.sin(a)]) + rng.normal(0, 1e-4, (80, 2))
    P[:8] += 0.004  # outliers
    c, r, rms = H.fit_circle(P, 0.0005)
    assert np.linalg.norm(c - [0.002, -0.001]) < 1e-4 and abs(r - 0.015) < 1e-4 and rms < 3e-4


def test_estimate_finds_the_true_hole(scene):
    cell, ap, frames = scene
    est = H.HoleEstimator(sample_model(0.01475, 0.03))
    holes = cell.hole_poses()
    for pts, T_bo in frames:
        r = est.estimate(pts, ap.T_base_target, T_bo, T_bo[:3, 3])
        assert r.found and r.reason == "" and r.centre_source == "circle"
        d = np.linalg.norm(holes[:, :3, 3] - r.position, axis=1)
        assert int(np.argmin(d)) == ap.hole
        assert d[ap.hole] < 1.5e-3
        assert math.degrees(math.acos(abs(r.normal @ holes[ap.hole][:3, 2]))) < 1.0
        assert r.candidates[r.chosen].inner and r.candidates[r.chosen].accepted
        assert np.allclose(r.T_base_hole[:3, :3].T @ r.T_base_hole[:3, :3], np.eye(3), atol=1e-9)


def test_fusion_tightens_and_gates_outliers(scene):
    _, ap, frames = scene
    est = H.HoleEstimator(sample_model(0.01475, 0.03))
    fus = H.HoleFusion()
    results = [est.estimate(p, ap.T_base_target, T, T[:3, 3]) for p, T in frames]
    traces = []
    for r in results:
        assert fus.update(r)
        traces.append(np.trace(fus.covariance))
    assert all(b < a for a, b in zip(traces, traces[1:]))
    assert np.linalg.norm(fus.position - ap.T_base_hole_true[:3, 3]) < 1.0e-3
    before = fus.position.copy()
    bad = H.HoleResult(found=True, T_base_hole=results[-1].T_base_hole.copy(), reason="",
                       covariance=results[-1].covariance)
    bad.T_base_hole[:3, 3] += [0.01, 0.0, 0.0]
    assert not fus.update(bad) and fus.rejected == 1 and np.allclose(fus.position, before)
    assert not fus.update(H.HoleResult(found=False, T_base_hole=np.eye(4), reason=H.NO_PLANE))
    for _ in range(H.FusionParams().reset_after - 2):
        assert not fus.update(bad)
    assert fus.update(bad)  # the target moved: the running estimate restarts from the new views
    assert np.allclose(fus.position, bad.position) and fus.views == 1


def test_no_candidate_paths_keep_the_demonstrated_target(scene):
    _, ap, frames = scene
    pts, T_bo = frames[-1]
    est = H.HoleEstimator(sample_model(0.01475, 0.03))
    T_air = ap.T_base_target.copy()
    T_air[2, 3] += 0.15  # in the air above the disk: nothing in the cube
    r = est.estimate(pts, T_air, T_bo)
    assert (r.found, r.reason, r.n_crop) == (False, H.EMPTY_CROP, 0) and np.array_equal(r.T_base_hole, T_air)
    T_side = ap.T_base_target @ make_T(rot_x(math.pi / 2))  # the disk top is a wall in this frame
    r = est.estimate(pts, T_side, T_bo)
    assert (r.found, r.reason) == (False, H.NO_PLANE) and r.n_crop > 0 and np.array_equal(r.T_base_hole, T_side)
    small = H.HoleEstimator(sample_model(0.005, 0.03))  # a 10 mm peg: no contour has its area
    r = small.estimate(pts, ap.T_base_target, T_bo)
    assert (r.found, r.reason) == (False, H.NO_CONTOUR) and len(r.candidates) > 0
    assert not any(c.accepted for c in r.candidates) and np.array_equal(r.T_base_hole, ap.T_base_target)


def test_deterministic_and_rejects_bad_input(scene):
    _, ap, frames = scene
    pts, T_bo = frames[0]
    est = H.HoleEstimator(sample_model(0.01475, 0.03))
    a = est.estimate(pts, ap.T_base_target, T_bo, T_bo[:3, 3])
    b = est.estimate(pts, ap.T_base_target, T_bo, T_bo[:3, 3])
    assert np.array_equal(a.T_base_hole, b.T_base_hole)
    with pytest.raises(ValueError):
        est.estimate(pts[:, :2], ap.T_base_target, T_bo)
    with pytest.raises(ValueError):
        est.estimate(pts, np.full((4, 4), np.nan), T_bo)
    with pytest.raises(ValueError):
        H.HoleParams(area_ratio_min=1.5)


def _plate(rng=None, drop=0.0):
    """A 60 mm plate sampled every 1 mm with a 20 mm hole at (5, 0) mm; optionally a share of points dropped."""
    g = np.arange(-0.03, 0.0301, 0.001)
    X, Y = np.meshgrid(g, g)
    uv = np.column_stack([X.ravel(), Y.ravel()])
    uv = uv[np.hypot(uv[:, 0] - 0.005, uv[:, 1]) > 0.01]
    if drop:
        uv = uv[rng.random(len(uv)) >= drop]
    return uv


def test_raster_regions_find_the_hole_and_close_dropped_points():
    rng = np.random.default_rng(1)
    uv = _plate(rng, drop=0.15)  # 15 % of the points missing, as the D435 drops pixels
    a = 2.5 * H.point_spacing(uv)
    regs = H.raster_regions(uv, a, a / 3)
    inner = [g for g in regs if g.inner]
    outer = [g for g in regs if not g.inner]
    assert len(outer) == 1 and abs(outer[0].area / 0.06**2 - 1) < 0.1
    big = [g for g in inner if g.area > 0.05 * math.pi * 0.01**2]
    assert len(big) == 1  # the dropped points make no hole
    assert np.linalg.norm(big[0].centroid - [0.005, 0.0]) < 5e-4
    assert abs(big[0].area / (math.pi * 0.01**2) - 1) < 0.15
    # traced from the points around it, the region's contour is the full alpha shape's
    traced = H.traced_contour(uv, big[0], a, 2 * a + 2 * a / 3)
    full = [c for c in H.concave_hull(uv, a) if c.inner and c.area > 0.05 * math.pi * 0.01**2]
    assert len(full) == 1 and traced is not None and traced.inner
    assert np.allclose(np.sort(traced.vertices, axis=0), np.sort(full[0].vertices, axis=0), atol=1e-12)
    assert traced.area == pytest.approx(full[0].area, rel=1e-12)
    assert H.raster_regions(uv[:2], a, a / 3) == []


def test_raster_contour_is_the_alpha_shapes_contour_of_the_hole():
    """`raster_contour` (no triangulation) on a plate with a 20 mm hole and 15 % of its points dropped: its
    vertices are the full alpha shape's hole contour's (over 80 % of them, nothing else), so its area and
    centroid are that contour's, and the circle through them is the true hole."""
    rng = np.random.default_rng(4)
    uv = _plate(rng, drop=0.15)
    a = 2.5 * H.point_spacing(uv)
    regs, ij, lo = H.raster_regions(uv, a, a / 2, index=True)
    hole = [g for g in regs if g.inner and g.area > 0.05 * math.pi * 0.01**2]
    assert len(hole) == 1
    c = H.raster_contour(uv, hole[0], a, 2.0, ij, lo)
    assert c is not None and c.inner
    alone = H.raster_contour(uv, hole[0], a, 2.0)  # the same from the points alone
    assert np.array_equal(alone.vertices, c.vertices) and alone.area == c.area
    full = [k for k in H.concave_hull(uv, a) if k.inner and k.area > 0.05 * math.pi * 0.01**2]
    assert len(full) == 1
    ref = {tuple(v) for v in full[0].vertices}
    got = {tuple(v) for v in c.vertices}
    assert got <= ref and len(got) >= 0.8 * len(ref)  # (the disk tried in 7 directions misses a few)
    assert c.area == pytest.approx(full[0].area, rel=0.02)
    assert np.linalg.norm(c.centroid - full[0].centroid) < 1e-4
    centre, radius, _ = H.fit_circle(c.vertices)
    assert np.linalg.norm(centre - H.fit_circle(full[0].vertices)[0]) < 5e-5
    assert np.linalg.norm(centre - [0.005, 0.0]) < 2e-4 and abs(radius - 0.01) < 5e-4


def test_camera_point_spacing_is_the_k_d_trees(scene):
    """The points' spacing from the intrinsics (the image lattice carried onto the plane) is the median distance
    to the 6 nearest neighbours of the projected inliers (`point_spacing`) within 5 %, on every view of the
    approach (0.45 to 0.25 m); points off a pixel lattice give None."""
    from sim.camera import D435Params

    fx, fy = D435Params().intrinsics("848x480")[:2]
    _, ap, frames = scene
    for pts, T_bo in frames:
        T_tp = inv_T(ap.T_base_target) @ T_bo
        Pt = H.transform_points(T_tp, pts)
        keep = H.crop_cube(Pt, 0.13, 0.012)
        Po, Pt = pts[keep], Pt[keep]
        plane = H.segment_plane(Pt, 0.0015, 3, 200, seed=0)
        uv, _ = H.plane_coordinates(Pt[plane.inliers], plane)
        n_o = T_tp[:3, :3].T @ plane.normal
        s = H.camera_point_spacing(Po[plane.inliers], n_o, float(plane.normal @ T_tp[:3, 3]) + plane.d, fx, fy)
        assert s is not None and s == pytest.approx(H.point_spacing(uv), rel=0.05)
    rng = np.random.default_rng(0)
    assert H.camera_point_spacing(rng.uniform(-0.1, 0.1, (3000, 3)) + [0, 0, 0.4], n_o, 0.3, fx, fy) is None


def test_plane_coordinates_are_the_projected_inliers(near):
    _, _, Pc, plane = near
    proj, uv, R = H.project_inliers(Pc, plane)
    uv2, R2 = H.plane_coordinates(Pc[plane.inliers], plane)
    assert np.allclose(uv, uv2, atol=1e-12) and np.array_equal(R, R2)


def test_raster_hull_agrees_with_the_full_alpha_shape(scene):
    _, ap, frames = scene
    model = sample_model(0.01475, 0.03)
    fast = H.HoleEstimator(model)
    ref = H.HoleEstimator(model, H.HoleParams(hull="delaunay"))
    assert fast.params.hull == "raster"
    for pts, T_bo in frames:
        a = fast.estimate(pts, ap.T_base_target, T_bo, T_bo[:3, 3])
        b = ref.estimate(pts, ap.T_base_target, T_bo, T_bo[:3, 3])
        assert a.found and b.found
        assert np.linalg.norm(a.position - b.position) < 1e-4
        ca, cb = a.candidates[a.chosen], b.candidates[b.chosen]
        assert ca.inner and cb.inner and ca.area == pytest.approx(cb.area, rel=0.02)


def test_circle_fit_matches_scipy_soft_l1_least_squares():
    from scipy.optimize import least_squares

    rng = np.random.default_rng(3)
    a = rng.uniform(0, 2 * np.pi, 60)
    P = np.column_stack([0.01 + 0.015 * np.cos(a), 0.015 * np.sin(a)]) + rng.normal(0, 2e-4, (60, 2))
    P[:6] *= 1.2
    c, r, _ = H.fit_circle(P, 0.0005)
    ref = least_squares(lambda x: np.hypot(P[:, 0] - x[0], P[:, 1] - x[1]) - x[2], [0.0, 0.0, 0.01],
                        loss="soft_l1", f_scale=0.0005, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    assert np.allclose([*c, r], ref.x, atol=1e-7)
    c2, r2, _ = H.fit_circle(P, 0.0005, radius=0.015)
    ref2 = least_squares(lambda x: np.hypot(P[:, 0] - x[0], P[:, 1] - x[1]) - 0.015, [0.0, 0.0],
                         loss="soft_l1", f_scale=0.0005, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    assert r2 == 0.015 and np.allclose(c2, ref2.x, atol=1e-7)


def test_plane_from_a_ransac_subset_is_the_full_plane(near):
    _, _, Pc, plane = near
    sub = H.segment_plane(Pc, 0.0015, 3, 200, seed=0, max_points=len(Pc) // 4)
    assert math.degrees(math.acos(min(1.0, float(sub.normal @ plane.normal)))) < 0.05
    assert abs(sub.d - plane.d) < 5e-5
    assert abs(len(sub.inliers) - len(plane.inliers)) <= 0.01 * len(plane.inliers)


def test_box_precut_keeps_every_point_of_the_box_and_drops_most_others():
    rng = np.random.default_rng(2)
    P = rng.uniform(-0.2, 0.2, (50000, 3)).astype(np.float32)
    P[:5] = np.nan
    T = make_T(rot_x(0.7) @ H.plane_basis([0.3, -0.2, 1.0]), (0.1, -0.05, 0.2))  # box frame -> points frame
    lo, hi = np.array([-0.04, -0.03, -0.02]), np.array([0.04, 0.03, 0.05])
    m = H.box_precut(P, T, lo, hi)
    Q = H.transform_points(inv_T(T), P)
    inside = np.all((Q >= lo) & (Q <= hi), axis=1)
    assert inside.sum() > 50 and np.all(m[inside])  # a superset of the box
    assert not m[:5].any() and m.sum() < 0.1 * len(P)


def test_precut_then_filter_gives_the_estimate_of_filter_then_crop(scene):
    """The node cuts the camera cloud to the crop's bounding box before the gripper filter
    (`HoleEstimator.precut`): a superset of the crop, and the same estimate as filtering the whole cloud."""
    cell, ap, frames = scene
    sv = SimViews(cell, mode="848x480", stride=2)
    rng = np.random.default_rng(11)
    held = (cell.sample_body_names[0], held_pose(rng))
    f = sv.render(sv.scene_qpos(ap.views[-1][1], 0.0341, held=held), rng)
    sv.close()
    gf = GripperFilter(cell)
    est = H.HoleEstimator(sample_model(0.01475, 0.03))
    T_bo = f.T_base_optical
    pre = est.precut(f.points, ap.T_base_target, T_bo)
    Pt = H.transform_points(inv_T(ap.T_base_target) @ T_bo, f.points)
    p = est.params
    assert np.all(pre[H.crop_cube(Pt, p.crop_side, p.crop_height)]) and pre.mean() < 0.5
    kw = dict(occluders=gf.occluders(0.0341), viewpoints=[T_bo[:3, 3]], intrinsics=sv.intrinsics)
    a = est.estimate(gf(f.points, 0.0341), ap.T_base_target, T_bo, T_bo[:3, 3], **kw)
    b = est.estimate(gf(f.points[pre], 0.0341), ap.T_base_target, T_bo, T_bo[:3, 3], **kw)
    assert a.found and b.found and np.array_equal(a.T_base_hole, b.T_base_hole) and a.n_crop == b.n_crop
    c = est.estimate(gf(f.points[pre], 0.0341), ap.T_base_target, T_bo, T_bo[:3, 3], precut_done=True, **kw)
    assert np.array_equal(c.T_base_hole, a.T_base_hole) and c.n_crop == a.n_crop  # the node's path: cut once
    pre_base = est.precut(H.transform_points(T_bo, f.points), ap.T_base_target)  # the points in base
    assert np.all(pre_base[H.crop_cube(Pt, p.crop_side, p.crop_height)]) and pre_base.mean() < 0.5


def test_the_fast_forms_equal_their_references():
    """The vectorized forms `raster_regions`, `thin_interior` and `segment_plane` use: the closing by the disk
    element (ndimage's and `_disk_morph`'s) is the distance-transform thresholding; the moment refit is the SVD one; the first point per cell."""
    from scipy import ndimage

    rng = np.random.default_rng(5)
    for r in (2.0, 3.0, 4.5):
        occ = np.zeros((60, 50), bool)
        occ[5:-5, 5:-5] = rng.random((50, 40)) < 0.3
        dil = ndimage.distance_transform_edt(~occ) <= r
        closed = (ndimage.distance_transform_edt(dil) > r) | occ
        d2 = ndimage.binary_dilation(occ, H._disk(r))
        assert np.array_equal(d2, dil)
        assert np.array_equal(ndimage.binary_erosion(d2, H._disk(r), border_value=1) | occ, closed)
        assert np.array_equal(H._disk_morph(occ, r), d2)  # the row-segment form raster_regions uses
        assert np.array_equal(H._disk_morph(d2, r, erode=True) | occ, closed)
    P = np.column_stack([rng.uniform(-0.05, 0.05, (4000, 2)), rng.normal(0.0, 0.0003, 4000)])
    P[:, 2] += 0.01 * P[:, 0] + 0.02
    P[:300, 2] += rng.uniform(0.003, 0.01, 300)  # outliers above
    pl = H.segment_plane(P, 0.0015, seed=0)
    Q = P[pl.inliers]
    n = np.linalg.svd(Q - Q.mean(axis=0), full_matrices=False)[2][2]
    assert abs(abs(n @ pl.normal) - 1.0) < 1e-12 and np.all(np.abs(P[pl.inliers] @ pl.normal + pl.d) <= 0.0015)
    uv = rng.uniform(-0.02, 0.02, (3000, 2))
    ij = np.floor((uv - uv.min(axis=0)) / 0.002).astype(np.int64)
    keep = H.thin_interior(uv, 0.002)
    # every kept interior cell keeps its first point: the kept set of a cell is a prefix-closed choice
    cells = {}
    for k, c in enumerate(map(tuple, ij)):
        cells.setdefault(c, []).append(k)
    kept = {tuple(x) for x in keep}
    for idx in cells.values():
        got = [k for k in idx if tuple(uv[k]) in kept]
        assert got and (got == idx or got == idx[:1])


def test_contains_counts_the_boundary_as_inside():
    """`_contains` (one intersects predicate) is "inside or on the boundary", as the shadow fill needs at the
    crop's edge, where the fill grid starts on the clipped shadow's border."""
    import shapely

    g = shapely.box(-0.01, -0.01, 0.01, 0.01).union(shapely.Polygon([(0.01, 0.0), (0.03, 0.0), (0.02, 0.01)]))
    x, y = np.meshgrid(np.arange(-0.02, 0.0351, 0.0025), np.arange(-0.02, 0.0201, 0.0025))
    xy = np.column_stack([x.ravel(), y.ravel()])
    ref = shapely.contains_xy(g, xy[:, 0], xy[:, 1]) | shapely.intersects_xy(g.boundary, xy[:, 0], xy[:, 1])
    for pts in (xy, np.repeat(xy, 3, axis=0)):  # few points, and enough to prepare the geometry
        ref_k = np.repeat(ref, len(pts) // len(xy))
        assert np.array_equal(H._contains(g, pts), ref_k)
    assert H._contains(g, np.array([[0.01, 0.01], [-0.01, 0.0], [0.0, 0.0], [0.04, 0.0]])).tolist() == [
        True, True, True, False]
