"""Hole (assembly target) estimation: Algorithm 1 of the paper, step by step, plus a circle refinement and a
fusion of successive views.

Algorithm 1 (HoleEstimate(P_base, T_base_target, l, alpha, P_obj, rho)), one function per step:

1. the demonstrated target stands as the estimate until a candidate replaces it;
2. `transform_cloud`: the cloud into the demonstrated target frame;
3. `crop_cube`: the points inside the search volume centred on the target (side l in x, y; beyond the paper, a
   slab of crop_height along the hole axis, so the hole's walls and the platen do not win the plane fit);
4. (empty crop: the target stands, reason "empty_crop");
5. `segment_plane`: RANSAC plane (Open3D ``segment_plane``), inliers and model (a, b, c, d);
6. `project_inliers`: inliers onto the plane, with 2-D coordinates in a plane basis;
7. `concave_hull`: an alpha shape of the projected points, every closed contour it bounds, the outer boundary
   and the inner contours the holes make (by default the alpha hull of an alpha-closed occupancy raster,
   `raster_regions`, and each region whose area may pass rho made a contour from the points an empty disk
   of radius alpha touches, `raster_contour`: the same holes, without a triangulation; HoleParams.hull);
8-14. `area_ratio` of each contour against `object_projected_area` (the grasped object's model projected along
   the plane normal); of the contours with ratio > rho the one whose centroid is nearest the target (and nearer
   than max_offset) is the hole (`select_candidate`).

Beyond the paper:

* what hides the disk from the camera is known: the fingers, pads and held sample (`GripperFilter.occluders`),
  whose shadows on the plane seen from both imagers (`shadow_on_plane`), and the plane outside the image
  (`outside_footprint`), are filled in as surface (`fill_polygon`) before the hull, so a hole partly hidden by
  the held sample stays an enclosed contour; one that borders them is judged by its visible rim
  (`HoleEstimator.occluded_candidate`), and a hole at the target that cannot be seen is reported "occluded" or
  "out_of_view", with what was seen and from where (`HoleResult.detail`), not as missing;
* `refine_centre` fits the chosen contour's rim by a robust circle fit with the D435's edge filter modelled
  (`edge_offsets`, `fit_circle_offsets`: the near side lies up to a pixel and a half outside the rim, the far
  side on it), which removes the pull towards the camera that a plain circle fit has;
* `HoleFusion` fuses the per-view estimates (a running mean with its covariance; a view whose estimate is
  farther than a chi-square gate from the running one is rejected as an outlier);
* near views are thinned inside the surface (`thin_interior`), their edges kept.

Frames: ``base`` (robot base), ``target`` (the demonstrated target: origin at the hole centre on the hole's top
face as demonstrated, +z out of the surface along the hole axis). Units: m, rad. No wall clock, no ground truth:
the inputs are the cloud, the camera-independent target and the object model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.kinematics import inv_T

# reasons a view gives no candidate (the demonstrated target then stands)
EMPTY_CROP = "empty_crop"
NO_PLANE = "no_plane"
NO_CONTOUR = "no_contour"
OCCLUDED = "occluded"  # the hole's far rim lies in the shadow of the gripper / held sample (`shadow_on_plane`)
OUT_OF_VIEW = "out_of_view"  # the hole's far rim lies outside the image (`outside_footprint`)
HULLS = ("raster", "traced", "delaunay")  # HoleParams.hull


@dataclass(frozen=True)
class HoleParams:
    """Parameters of the hole estimator (units in brackets).

    crop_side: l, side of the search volume centred on the demonstrated target, in the target's x and y [m]. It
        holds the hole where the disk may have brought it: max_offset plus the hole's radius and a margin.
    crop_height: its extent along the target's z (the hole axis) [m]: a slab about the demonstrated top face,
        so the hole's walls, the platen under it and what stands on the disk do not outvote the top face in the
        plane fit (Algorithm 1's cube is crop_height = crop_side).
    max_offset: a candidate's centre must lie within this of the demonstrated target [m] (Algorithm 1 uses l):
        a disk turned by half the hole spacing brings the nearest hole 41 mm away (default cell), and a hole
        farther than that is a neighbour of the nearest one.
    inner_only: only inner contours (an empty region enclosed by the surface) are candidates: a hole is one.
    alpha: alpha-shape radius: Delaunay triangles whose circumradius exceeds it are cut away [m]; the value used
        is max(alpha, alpha_spacing_factor x the median Delaunay edge length), so that a sparse (far or decimated)
        cloud does not break into islands.
    alpha_spacing_factor: see alpha [1].
    area_ratio_min: rho, a contour is a candidate when min(A, A_obj) / max(A, A_obj) > rho [1]. 0.6: seen from
        0.45 m at 424x240 the hole's contour is up to 1.5 x the sample's section (the D435's edge filter takes
        a pixel, 2 mm there, off the rim all round).
    plane_distance: RANSAC plane inlier distance [m].
    ransac_n: points per RANSAC plane hypothesis [1]. ransac_iterations: hypotheses [1].
    min_crop_points: fewer points in the crop count as an empty crop [1].
    min_plane_inliers: fewer inliers count as no plane [1].
    max_plane_tilt: a plane whose normal is farther than this from the target's z axis is no plane [rad].
    min_contour_vertices: contours with fewer vertices are ignored [1].
    refine_circle: refine the chosen contour's centre by a robust circle fit.
    circle_loss_scale: soft-L1 scale of the circle fit residuals [m].
    circle_radius_tolerance: the fitted radius must be within this fraction of the object's radius [1], else the
        contour centroid stands.
    near_side_deg: with the camera position known, rim points whose outward direction is within this angle of the
        in-plane direction to the camera are left out of the circle fit [deg] (see `HoleEstimator.refine_centre`).
    steep_view_deg: views nearer the plane normal than this [deg] keep the full-contour fit.
    hole_clearance: > 0: the far-side refit takes the hole's radius as the object's plus this radial clearance
        [m] and fits only the centre (0: radius fitted too); the default is the cell's design clearance,
        (30.2 - 29.5) / 2 mm.
    seed: seed of Open3D's RANSAC (open3d.utility.random.seed) [1].
    ransac_points: RANSAC scores its hypotheses, and the least-squares refits that follow fit the plane, on at
        most this many points of the crop (an even stride through it) [1]; the plane's inliers are then taken
        among every point of the crop.
    hull: how step 7 (ConcaveHull) is computed. "raster" (default): the alpha hull is found on an occupancy
        raster of the projected points closed by a disk of radius alpha (`raster_regions`: the closing of a
        point set by a disk of radius alpha is its alpha hull, so alpha keeps its meaning: gaps narrower than
        2 alpha are bridged, empty disks of radius alpha are the outside), and each inner region whose raster
        area may pass rho is made a contour from the points that bound it (`raster_contour`: the candidates in
        the ring of cells about it that an empty disk of radius alpha touches), no triangulation (a hole that
        borders the occluders' shadow, judged by its visible rim alone, is traced exactly); "traced": the
        same regions traced exactly by the alpha shape (Delaunay) of the points around them
        (`traced_contour`); "delaunay": the alpha shape of all projected points (`concave_hull`), the
        reference. All three give the same holes: the contours' vertices agree to a few hundredths of a
        millimetre, the estimates within 0.1 mm (tests/test_perception_hole.py).
    raster_cells_per_alpha: raster cells per alpha radius [1] (cell = alpha / this).
    raster_band_cells: `raster_contour` takes its candidates from the cells within this many cells of the
        region [1].
    spacing_from_camera: with the intrinsics and the points in the optical frame, the points' spacing comes
        from the camera (`camera_point_spacing`: the image lattice carried onto the plane) instead of a k-d
        tree (`point_spacing`), the same figure within a few percent at a third of the cost.
    raster_ratio_slack: a raster region is made a contour when its raster area ratio exceeds rho x this [1] (the
        raster's area differs from the alpha shape's by up to about a cell along the rim).
    trace_margin_alphas: a traced region's contour is the alpha shape of the points within this many alphas
        (plus two cells) of its raster cells [1]; 2 makes it provably the full alpha shape's (see
        `traced_contour`); 1 (about half the points) gave the same contours as 2 on all 130 frames of
        `bench_hole` seeds 0 and 1, and 0.5 (the default: Delaunay on about 60% of 1's points, its cost) the
        same estimates as 1 on 30 frames of the approach and camera-over-target classes.
    occluded_min_arc_deg: given the occluders (`HoleEstimator.estimate`), a contour that borders their shadow on
        the plane (the hole partly hidden by the held sample or the fingers) is a candidate when its visible rim
        (the vertices off the shadow) covers at least this arc about the fitted centre (the sum of the angles
        between successive vertices, where they are less than 20 deg apart) [deg], the radius fixed to
        the hole's (object radius + hole_clearance) ...
    occluded_rms_max: ... the fit's residual RMS is at most this [m] ...
    occluded_max_hidden: ... at most this share of the fitted hole's area is in the shadow [1], and the contour's
        area passes rho against the fitted hole's visible area (the circle less the shadow).
    thin_cell: a cloud denser than this spacing (a near view) keeps one point per cell of this side [m] inside
        the surface and every point of the cells at its edges (`thin_interior`): the contours stay those of all
        the points, at the cost of a far view (0 = keep all).
    edge_model: with the camera's intrinsics given, fit the rim with the D435's edge filter modelled
        (`edge_offsets`, `HoleEstimator.refine_centre`) instead of the far-side / steep-view rule.
    edge_near_px: the filter's neighbourhood radius: how many pixels it takes off the disk top next to a depth
        jump [px] (`sim.camera.D435Params.edge_radius_px`).
    edge_rel_jump: the depth camera's edge filter threshold (relative depth jump in a 3x3 neighbourhood) [1]
        (`sim.camera.D435Params.edge_rel_jump`).
    hidden_reason: with no candidate, the reason is OCCLUDED (or OUT_OF_VIEW) rather than NO_CONTOUR when at
        least this share of the hole's area at the target, or of the search area (max_offset about it), is
        unseen, or a hole's contour bordered the unseen part [1].
    shadow_buffer_alphas: a contour vertex within this many (effective) alphas of the shadow is on its edge, not
        on the rim [1] (the D435 also loses the pixels next to an occluder's silhouette: edge filter, stereo).
    """

    crop_side: float = 0.13
    crop_height: float = 0.012
    max_offset: float = 0.045
    inner_only: bool = True
    alpha: float = 0.003
    alpha_spacing_factor: float = 2.5
    area_ratio_min: float = 0.6
    plane_distance: float = 0.0015
    ransac_n: int = 3
    ransac_iterations: int = 200
    min_crop_points: int = 30
    min_plane_inliers: int = 100
    max_plane_tilt: float = math.radians(30.0)
    min_contour_vertices: int = 8
    refine_circle: bool = True
    circle_loss_scale: float = 0.0005
    circle_radius_tolerance: float = 0.3
    near_side_deg: float = 100.0
    steep_view_deg: float = 8.0
    hole_clearance: float = 0.00035
    seed: int = 0
    ransac_points: int = 1500
    hull: str = "raster"
    raster_cells_per_alpha: float = 2.0
    raster_band_cells: float = 2.0
    spacing_from_camera: bool = True
    raster_ratio_slack: float = 0.7
    trace_margin_alphas: float = 0.5
    occluded_min_arc_deg: float = 150.0
    occluded_rms_max: float = 0.0006
    occluded_max_hidden: float = 0.6
    shadow_buffer_alphas: float = 1.0
    hidden_reason: float = 0.25
    edge_model: bool = True
    edge_rel_jump: float = 0.03
    edge_near_px: float = 1.0
    thin_cell: float = 0.001

    def __post_init__(self) -> None:
        for name in ("crop_side", "crop_height", "max_offset", "alpha", "plane_distance", "circle_loss_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HoleParams.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.area_ratio_min < 1.0:
            raise ValueError("HoleParams.area_ratio_min (rho) must be in (0, 1)")
        if self.ransac_n < 3 or self.ransac_iterations < 1:
            raise ValueError("HoleParams.ransac_n must be >= 3 and ransac_iterations >= 1")
        if self.hull not in HULLS:
            raise ValueError(f"HoleParams.hull must be one of {HULLS}, got {self.hull!r}")
        if not self.raster_band_cells >= 1.0:
            raise ValueError("HoleParams.raster_band_cells must be >= 1")
        if self.ransac_points < self.ransac_n or not self.raster_cells_per_alpha >= 1:
            raise ValueError("HoleParams.ransac_points must be >= ransac_n and raster_cells_per_alpha >= 1")
        if not 0.0 < self.raster_ratio_slack <= 1.0:
            raise ValueError("HoleParams.raster_ratio_slack must be in (0, 1]")


# ---------------------------------------------------------------------------------------------------------------
# the steps
# ---------------------------------------------------------------------------------------------------------------


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T (4x4) applied to points (N, 3), float64 out."""
    P = np.asarray(points, dtype=np.float64)
    return P @ T[:3, :3].T + T[:3, 3]


def transform_cloud(points_base: np.ndarray, T_base_target: np.ndarray) -> np.ndarray:
    """Step 2, TransformCloud: points (N, 3) in base to the target frame (p_target = T_target_base p_base)."""
    return transform_points(inv_T(np.asarray(T_base_target, float)), points_base)


def crop_cube(points_target: np.ndarray, side: float, height: float | None = None) -> np.ndarray:
    """Step 3, CropCloud: boolean mask of the points inside the axis-aligned cube of ``side`` [m] centred on the
    target origin (with ``height``, a box of that extent along z [m])."""
    h = np.array([side, side, side if height is None else height]) / 2.0
    P = np.asarray(points_target)
    m = np.abs(P[:, 0]) <= h[0]  # column by column (a reduction along rows of 3 is numpy's slow one); NaN out
    m &= np.abs(P[:, 1]) <= h[1]
    m &= np.abs(P[:, 2]) <= h[2]
    return m


def box_precut(points: np.ndarray, T_points_box: np.ndarray, lo, hi) -> np.ndarray:
    """Mask of the points (N, 3) that may lie in the box [lo, hi] (3,) [m] of another frame (``T_points_box``
    maps box coordinates to the points' frame): those inside the box's axis-aligned bounding box in the points'
    own frame, three comparisons a point and no transform (a superset of the box; NaNs out). Cut a large cloud
    with it before transforming what is left."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = corners @ np.asarray(T_points_box, float)[:3, :3].T + np.asarray(T_points_box, float)[:3, 3]
    a, b = c.min(axis=0).tolist(), c.max(axis=0).tolist()  # Python floats: float32 points stay float32
    P = np.asarray(points)
    z = P[:, 2]
    idx = np.flatnonzero((z >= a[2]) & (z <= b[2]))  # depth first (the slab's), then x, y on what is left
    for k in (0, 1):
        x = P[idx, k]
        idx = idx[(x >= a[k]) & (x <= b[k])]
    m = np.zeros(len(P), bool)
    m[idx] = True
    return m


@dataclass(frozen=True)
class Plane:
    """A plane n . p + d = 0 with unit normal n (oriented towards the target's +z); inlier indices."""

    normal: np.ndarray
    d: float
    inliers: np.ndarray

    @property
    def model(self) -> np.ndarray:
        return np.array([*self.normal, self.d])


def segment_plane(points: np.ndarray, distance: float, ransac_n: int = 3, iterations: int = 200,
                  seed: int = 0, up=(0.0, 0.0, 1.0), refine: int = 5, max_points: int | None = None) -> Plane:
    """Step 5, SACPlaneSegmentation with Open3D's ``segment_plane`` (seeded, on one thread), then up to ``refine``
    least-squares refits of the plane to its inliers (inliers recomputed each time). With ``max_points``, RANSAC
    and the refits run on at most that many points (an even stride through them: RANSAC's cost is hypotheses x
    points, a refit's is the points, and the least-squares plane of a thousand points of a flat face is within
    hundredths of a millimetre of that of all of them), and the plane's inliers are then taken among all
    points. The normal is turned to the side of ``up``. Raises ValueError for fewer than ransac_n points."""
    import open3d as o3d

    P = np.asarray(points, dtype=np.float64)
    if len(P) < ransac_n:
        raise ValueError(f"plane segmentation needs >= {ransac_n} points, got {len(P)}")
    o3d.utility.random.seed(int(seed))
    step = 1 if max_points is None or len(P) <= max_points else -(-len(P) // int(max_points))
    S = np.ascontiguousarray(P[::step]) if step > 1 else P  # (Open3D copies a contiguous array 3x faster)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S))
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)  # Open3D's RANSAC reproduces its result for a seed only on one thread
    try:
        model, inl = pc.segment_plane(distance_threshold=float(distance), ransac_n=int(ransac_n),
                                      num_iterations=int(iterations))
    finally:
        o3d.utility.set_max_threads(threads)
    m = np.asarray(model, float)
    s = np.linalg.norm(m[:3])
    n, d = m[:3] / s, m[3] / s
    # a few least-squares refits on the inliers (of S): a better plane than any sample of 3. Each from the
    # inliers' first and second moments, one matrix-vector product over the points' (x, y, z, xx, xy, ...)
    # columns (the points centred on their mean, so the moments do not cancel)
    if refine > 0 and len(inl) >= 3:
        St = np.ascontiguousarray(S.T)  # (3, N): row-wise reductions are the fast ones
        o = St.mean(axis=1)
        St -= o[:, None]
        M = np.empty((9, len(S)))
        M[:3] = St
        for r, (i, j) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), start=3):
            np.multiply(St[i], St[j], out=M[r])
        d = d + float(n @ o)  # the plane in the centred coordinates
        mask = np.abs(n @ St + d) <= distance  # RANSAC's inliers (its list, as a mask, costs more to convert)
        for _ in range(refine):
            cnt = int(np.count_nonzero(mask))
            if cnt < 3:
                break
            m = M @ mask.astype(np.float64) / cnt
            c = m[:3]
            C = np.array([[m[3], m[4], m[5]], [m[4], m[6], m[7]], [m[5], m[7], m[8]]]) - np.outer(c, c)
            n = np.linalg.eigh(C)[1][:, 0]  # the scatter's least axis (= the SVD's last right vector)
            d = -float(n @ c)
            new = np.abs(n @ St + d) <= distance
            if np.array_equal(new, mask):
                break
            mask = new
        d = d - float(n @ o)
        inl = np.flatnonzero(mask)
    else:
        inl = np.asarray(inl, dtype=np.int64)
    if step > 1:  # the inliers among all points
        inl = np.flatnonzero(np.abs(P @ n + d) <= distance)
    if np.dot(n, up) < 0:
        n, d = -n, -d
    return Plane(n, float(d), inl)


def plane_basis(normal: np.ndarray, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """3x3 rotation whose columns are (e1, e2, n): e1 the projection of x_hint on the plane (or any in-plane
    direction when x_hint is along n)."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    e1 = np.asarray(x_hint, float) - np.dot(x_hint, n) * n
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[0]) > 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(n, e1), n])


def project_inliers(points: np.ndarray, plane: Plane) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 6, ProjectInliers: (projected points (M, 3) on the plane, their 2-D coordinates (M, 2), R_frame_plane)
    where the plane frame has its origin at the foot of the frame origin on the plane, axes `plane_basis`."""
    P = np.asarray(points, float)[plane.inliers]
    n = plane.normal
    proj = P - np.outer(P @ n + plane.d, n)
    uv, R = plane_coordinates(P, plane)
    return proj, uv, R


def plane_coordinates(points: np.ndarray, plane: Plane) -> tuple[np.ndarray, np.ndarray]:
    """The 2-D coordinates (M, 2) of points (M, 3) projected onto the plane, in `project_inliers`' plane frame,
    and R_frame_plane: the projection along the normal leaves the in-plane coordinates as they are, so these
    are the points' own coordinates along the basis' in-plane axes, less the origin's."""
    n = plane.normal
    R = plane_basis(n)
    E = R[:, :2]
    return np.asarray(points, float) @ E - (-plane.d * n) @ E, R


@dataclass(frozen=True)
class Contour:
    """A closed contour of the concave hull, in plane coordinates: vertices (k, 2) [m] (closed ring without the
    repeated last vertex), area [m^2], centroid (2,) [m], inner: True when it bounds a hole of the point region
    (an inner ring of the alpha shape); region: the raster region it was made from (hull "raster"), or None."""

    vertices: np.ndarray
    area: float
    centroid: np.ndarray
    inner: bool
    region: "RasterRegion | None" = field(default=None, compare=False, repr=False)


def alpha_radius(uv: np.ndarray, alpha: float, spacing_factor: float, tri: np.ndarray | None = None) -> float:
    """The alpha used: max(alpha, spacing_factor x median Delaunay edge length) [m]."""
    if tri is None:
        from scipy.spatial import Delaunay

        tri = Delaunay(uv).simplices
    e = uv[tri[:, [1, 2, 0]]] - uv[tri]
    return max(float(alpha), spacing_factor * float(np.median(np.linalg.norm(e, axis=2))))


def concave_hull(uv: np.ndarray, alpha: float, spacing_factor: float = 0.0) -> list[Contour]:
    """Step 7, ConcaveHull: the alpha shape of 2-D points (Delaunay triangles with circumradius <= alpha, the
    effective alpha of `alpha_radius`) and every closed contour of its boundary: each outer boundary of a region
    and each inner contour around a hole in it (``Contour.inner``). Empty list for < 3 points or a degenerate set.
    """
    import shapely
    from scipy.spatial import Delaunay, QhullError

    uv = np.asarray(uv, float)
    if len(uv) < 3:
        return []
    try:
        dl = Delaunay(uv)
    except QhullError:
        return []
    tri = dl.simplices
    a = alpha_radius(uv, alpha, spacing_factor, tri) if spacing_factor > 0 else float(alpha)
    A, B, C = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    la = np.linalg.norm(B - C, axis=1)
    lb = np.linalg.norm(C - A, axis=1)
    lc = np.linalg.norm(A - B, axis=1)
    area2 = np.abs((B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        circum = la * lb * lc / (2.0 * area2)  # R = abc / (4 K), K = area2 / 2
    kept = np.isfinite(circum) & (circum <= a)
    if not kept.any():
        return []
    # boundary edges: edges of a kept triangle whose neighbour across them (Delaunay.neighbors[:, k] is opposite
    # vertex k) is missing or cut away
    nb = dl.neighbors
    across_cut = np.where(nb >= 0, ~kept[np.maximum(nb, 0)], True) & kept[:, None]
    ti, k = np.nonzero(across_cut)
    bnd = np.column_stack([tri[ti, (k + 1) % 3], tri[ti, (k + 2) % 3]])
    keep = tri[kept]
    if len(bnd) < 3:
        return []
    lines = shapely.linestrings(uv[bnd])  # (k, 2, 2) -> k segments
    faces = shapely.get_parts(shapely.polygonize(lines))
    # A face is either a region of the alpha shape or the inside of one of its holes; the faces bounded by the
    # boundary edges are exactly the closed contours. A face is "inner" when its inside lies outside the kept
    # triangles: test a point inside it against the triangle set.
    out = []
    if len(faces) == 0:
        return out
    probe = shapely.point_on_surface(faces)
    pts = shapely.get_coordinates(probe)
    inside_kept = _points_in_triangles(pts, uv, keep)
    shells = shapely.polygons(shapely.get_exterior_ring(faces))  # the area a contour encloses, holes and all
    areas = shapely.area(shells)
    cents = shapely.get_coordinates(shapely.centroid(shells))
    for f, ink, a_, c in zip(faces, inside_kept, areas, cents):
        ring = np.asarray(f.exterior.coords)[:-1]
        out.append(Contour(vertices=ring, area=float(a_), centroid=c.copy(), inner=not bool(ink)))
    return out


def point_spacing(uv: np.ndarray, stride: int = 11) -> float:
    """Typical spacing of 2-D points [m]: the median distance from every stride-th point to its 6 nearest
    neighbours (a Delaunay vertex has about 6 edges: this is close to the median Delaunay edge length, at a
    fraction of the cost of the triangulation)."""
    from scipy.spatial import cKDTree

    k = min(7, len(uv))
    d, _ = cKDTree(uv, balanced_tree=False, compact_nodes=False).query(uv[::stride], k=k)  # same tree, built faster
    return float(np.median(d[:, 1:])) if k > 1 else 0.0


def camera_point_spacing(points_optical: np.ndarray, normal: np.ndarray, d: float, fx: float, fy: float,
                         every: int = 17, index: np.ndarray | None = None) -> float | None:
    """`point_spacing` of a depth camera's points on a plane, from the camera's intrinsics instead of a k-d tree:
    points_optical (M, 3) [m] in the optical frame, in the image's row-major order (a depth image's pixels, every
    s-th of each row and column: s, the cloud's stride, is the commonest step in u between successive points of
    a row), on the plane normal . p + d = 0 (optical frame). At every ``every``-th point the image lattice's
    two steps (s pixels in u, in v) are carried onto the plane along the rays (a, b [m]); the nearest lattice
    neighbours lie at |a|, |b|, |a + b|, |a - b|, and the median over the points of the three shortest is the
    median distance to the 6 nearest neighbours that `point_spacing` measures. fx, fy: focal lengths [px]. None
    when the points do not lie on a pixel lattice (too few successive points in a row, steps not whole pixels):
    then `point_spacing` it is. index: the points are points_optical[index] (ascending; only the ones used are
    gathered)."""
    Q = np.asarray(points_optical)
    ix = np.arange(len(Q)) if index is None else np.asarray(index)
    if len(ix) < 40:
        return None
    q = Q[ix[:1024]].astype(float)  # the stride from a run of rows
    with np.errstate(divide="ignore", invalid="ignore"):
        du, dv = np.diff(fx * q[:, 0] / q[:, 2]), np.diff(fy * q[:, 1] / q[:, 2])
    row = (np.abs(dv) < 0.25) & (du > 0.5) & (du < 16.5)
    if np.count_nonzero(row) < 20:
        return None
    step = du[row]
    k = np.rint(step)
    if np.mean(np.abs(step - k) < 0.05) < 0.8:
        return None
    s = float(np.argmax(np.bincount(k.astype(np.int64))))
    n = np.asarray(normal, float)
    q = Q[ix[::every]].astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs, ys = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    nm = n[0] * xs + n[1] * ys + n[2]  # n . m, m = (x, y, 1) the ray through the point
    ok = np.abs(nm) > 1e-6
    xs, ys, nm = xs[ok], ys[ok], nm[ok]
    t = -float(d) / nm  # the plane's point on the ray: t m
    cols = []
    for dm, nd in (((s / fx, 0.0), n[0] * s / fx), ((0.0, s / fy), n[1] * s / fy)):
        f = nd / nm  # X(m + dm) - X(m) = t (dm - m (n . dm) / (n . m)) to first order
        cols.append(np.column_stack([t * (dm[0] - xs * f), t * (dm[1] - ys * f), t * (-f)]))
    A, B = cols
    L = np.column_stack([np.linalg.norm(A, axis=1), np.linalg.norm(B, axis=1), np.linalg.norm(A + B, axis=1),
                         np.linalg.norm(A - B, axis=1)])
    L.sort(axis=1)
    v = L[:, :3]
    v = v[np.isfinite(v).all(axis=1)]
    return float(np.median(v)) if len(v) else None


@dataclass(frozen=True)
class RasterRegion:
    """A closed region of the alpha hull found on the raster (`raster_regions`): inner (an enclosed empty region:
    a hole) or outer (a connected part of the hull, its holes filled); area [m^2], centroid (2,) [m] in plane
    coordinates; cells: its raster cells within its bounding box (bool array), whose corner (cell [0, 0]'s low
    corner) lies at origin (2,) [m]; cell: the raster's cell size [m]."""

    inner: bool
    area: float
    centroid: np.ndarray
    cells: np.ndarray
    origin: np.ndarray
    cell: float


def raster_regions(uv: np.ndarray, alpha: float, cell: float, index: bool = False):
    """The alpha hull of 2-D points on a raster: cells holding a point, closed (dilated, then eroded) by a disk
    of radius alpha [m] -- the closing of a point set by a disk is its alpha hull, the complement of every empty
    disk of radius alpha -- with cell size ``cell`` [m]. Returns every region: each enclosed empty component
    (inner) and each connected component of the hull with its holes filled (outer). Distance transforms and
    labelling by scipy.ndimage; the raster's boundary is about a cell off the points' (see `concave_hull`).
    index: return (regions, every point's cell (2, M), the raster's low corner (2,) [m]) (for `raster_contour`)."""
    from scipy import ndimage

    uv = np.asarray(uv, float)
    if len(uv) < 3:
        return ([], np.zeros((2, 0), np.int64), np.zeros(2)) if index else []
    r = alpha / cell
    pad = int(math.ceil(r)) + 2
    x, y = uv[:, 0], uv[:, 1]  # column by column (numpy's reductions along a short axis are slow)
    lo = np.array([x.min(), y.min()]) - pad * cell
    ij = np.empty((2, len(uv)), np.int64)  # every point's cell (the coordinates are >= 0: truncation floors)
    ij[0], ij[1] = (x - lo[0]) / cell, (y - lo[1]) / cell
    shape = (int(ij[0].max()) + pad + 1, int(ij[1].max()) + pad + 1)
    occ = np.zeros(shape, bool)
    occ[ij[0], ij[1]] = True
    # the closing by the disk of r cells (the cell offsets (i, j) with i^2 + j^2 <= r^2): the same cells as
    # thresholding distance transforms (EDT(~occ) <= r, then EDT(dil) > r), by shifted row segments (`_disk_morph`)
    dil = _disk_morph(occ, r)
    closed = _disk_morph(dil, r, erode=True) | occ  # a closing holds the set
    out: list[RasterRegion] = []
    bg, nbg = ndimage.label(~closed)  # the background 4-connected (a diagonal step joins cells, never gaps)
    lut = np.zeros(nbg + 1, bool)  # the background components that touch the raster's border
    lut[np.concatenate([bg[0], bg[-1], bg[:, 0], bg[:, -1]])] = True
    lut[0] = False
    outside = lut[bg]  # the background around everything; the other background components are the holes
    lab8, _ = ndimage.label(~outside, np.ones((3, 3), bool))  # the hull's parts (holes filled), 8-connected
    for lab, inner in ((bg, True), (lab8, False)):
        for k, sl in enumerate(ndimage.find_objects(lab), start=1):
            if sl is None or (inner and lut[k]):
                continue
            cells = lab[sl] == k  # area and centroid from the region's own box, not the whole raster
            ri, rj = np.count_nonzero(cells, axis=1), np.count_nonzero(cells, axis=0)  # its row and column counts
            cnt = int(ri.sum())
            cen = lo + (np.array([ri @ np.arange(len(ri)) / cnt + sl[0].start,
                                  rj @ np.arange(len(rj)) / cnt + sl[1].start]) + 0.5) * cell
            out.append(RasterRegion(inner, float(cnt) * cell * cell, cen, cells,
                                    lo + np.array([sl[0].start, sl[1].start]) * cell, cell))
    return (out, ij, lo) if index else out


def _disk_morph(a: np.ndarray, r: float, erode: bool = False) -> np.ndarray:
    """Binary dilation (or erosion, the outside counted as set) of a 2-D bool array by the disk of radius r cells
    (`_disk`), as scipy.ndimage.binary_dilation / binary_erosion(border_value=1) with that element give it: the
    disk is the union of its rows, the segments of half-width w_j = floor(sqrt(r^2 - j^2)) at row offset j, so
    the result is the OR (AND) over j of the array dilated (eroded) along its rows by w_j and shifted by j rows;
    a few whole-array operations instead of one pass per element of the disk."""
    k = int(math.floor(r))
    widths = [int(math.floor(math.sqrt(max(r * r - j * j, 0.0)))) for j in range(-k, k + 1)]
    P = np.pad(a, k, constant_values=erode)
    op = np.logical_and if erode else np.logical_or
    rows = {0: P}
    cur = P
    for w in range(1, max(widths) + 1):  # along the rows by w: by w - 1, and the array shifted by +-w
        nxt = cur.copy()
        op(nxt[:, w:], P[:, :-w], out=nxt[:, w:])
        op(nxt[:, :-w], P[:, w:], out=nxt[:, :-w])
        rows[w] = cur = nxt
    n0, n1 = a.shape
    out = rows[widths[k]][k:k + n0, k:k + n1].copy()
    for i, j in enumerate(range(-k, k + 1)):
        if j:
            op(out, rows[widths[i]][k + j:k + j + n0, k:k + n1], out=out)
    return out


def _disk(r: float) -> np.ndarray:
    """The structuring element of the raster cells within r cells of the centre cell (bool, odd side)."""
    k = int(math.floor(r))
    i, j = np.mgrid[-k:k + 1, -k:k + 1]
    return i * i + j * j <= r * r


def traced_contour(uv: np.ndarray, region: RasterRegion, alpha: float, margin: float) -> Contour | None:
    """The alpha-shape contour (`concave_hull` with the given alpha [m]) of a raster region, from the points
    within ``margin`` [m] of the region's cells only: a triangle with a vertex on the rim and circumradius
    <= alpha has its circumcircle within 2 alpha of that vertex, so it is a Delaunay triangle of these points
    exactly when it is one of all the points, and with margin >= 2 alpha + a cell (the raster's rim is within a
    cell of the points') the contour is the one the alpha shape of all the points has. The contour of the same
    kind (inner/outer) whose centroid is nearest the region's, or None."""
    from scipy import ndimage

    k = int(math.ceil(margin / region.cell)) + 1
    near = ndimage.distance_transform_edt(~np.pad(region.cells, k)) * region.cell <= margin
    ij = np.floor((uv - (region.origin - k * region.cell)) / region.cell).astype(np.int64)
    m = np.all((ij >= 0) & (ij < near.shape), axis=1)
    m[m] = near[ij[m, 0], ij[m, 1]]
    cs = [c for c in concave_hull(uv[m], alpha) if c.inner == region.inner]
    if not cs:
        return None
    return min(cs, key=lambda c: float(np.linalg.norm(c.centroid - region.centroid)))


# the directions `raster_contour` tries for the empty disk at a rim point, turned from the region's centroid [rad]
DISK_TURNS = tuple(math.radians(t) for t in (0, 25, -25, 50, -50, 75, -75))


def raster_contour(uv: np.ndarray, region: RasterRegion, alpha: float, band_cells: float = 2.0,
                   ij: np.ndarray | None = None, lo: np.ndarray | None = None,
                   tolerance: float = 0.02) -> Contour | None:
    """The contour of an inner raster region (a hole of the alpha hull, `raster_regions`) from the points that
    bound it, without a triangulation. The candidates are the points (uv (M, 2) [m]) in the raster cells within
    ``band_cells`` cells of the region's cells (the ring of cells about it); a candidate p is a vertex when the
    disk of radius ``alpha`` [m] that touches it from the region's side (centred alpha from p towards the
    region's centroid) holds no other candidate nearer its centre than alpha (1 - tolerance): the alpha shape's
    test (an empty alpha disk touches each of its vertices) with the disk's direction fixed, which for a hole,
    whose rim bends round the disk, is the one that matters. So a point behind a gap the alpha shape bridges (an
    edge shorter than 2 alpha) is no vertex, as in the alpha shape. The vertices in angular order about the
    centroid make the contour; its area and centroid are that polygon's. ij, lo: every point's raster cell and
    the raster's low corner [m] when known (`raster_regions` with index: (2, M) cells; else computed). None when
    fewer than 3 vertices are found."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    c = region.cell
    k = int(math.ceil(band_cells)) + 1
    if ij is None or lo is None:
        lo = region.origin
        ij = np.floor((np.asarray(uv, float) - lo) / c).astype(np.int64).T
    o = np.rint((region.origin - lo) / c).astype(np.int64) - k  # the padded box's first cell in the raster
    n0, n1 = region.cells.shape[0] + 2 * k, region.cells.shape[1] + 2 * k
    a, b = ij[0] - o[0], ij[1] - o[1]
    idx = np.flatnonzero((a >= 0) & (a < n0) & (b >= 0) & (b < n1))
    if len(idx) < 3:
        return None
    cells = np.pad(region.cells, k)
    near = (ndimage.distance_transform_edt(~cells) <= band_cells) & ~cells
    idx = idx[near[a[idx], b[idx]]]
    if len(idx) < 3:
        return None
    P = np.asarray(uv, float)[idx]
    d = region.centroid - P
    u = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    turns = np.asarray(DISK_TURNS)
    ct, st = np.cos(turns)[:, None], np.sin(turns)[:, None]  # every direction's disk centres, one query
    centres = P + alpha * np.stack([ct * u[:, 0] - st * u[:, 1], st * u[:, 0] + ct * u[:, 1]], axis=-1)
    r_free = alpha * (1.0 - tolerance)  # a disk is empty when no candidate lies nearer its centre than this
    gap, _ = cKDTree(P, balanced_tree=False, compact_nodes=False).query(centres.reshape(-1, 2), k=1,
                                                                         distance_upper_bound=r_free)
    free = (gap.reshape(len(turns), len(P)) >= r_free).any(axis=0)
    V = P[free]
    if len(V) < 3:
        return None
    V = V[np.argsort(np.arctan2(V[:, 1] - region.centroid[1], V[:, 0] - region.centroid[0]), kind="stable")]
    x, y = V[:, 0], V[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    A = 0.5 * float(cr.sum())
    if abs(A) < 1e-15:
        return None
    cen = np.array([float(((x + xn) * cr).sum()), float(((y + yn) * cr).sum())]) / (6.0 * A)
    return Contour(vertices=V, area=abs(A), centroid=cen, inner=True, region=region)


def _points_in_triangles(p: np.ndarray, uv: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """For each point (k, 2), whether it lies in any of the triangles tri (m, 3) of vertices uv (vectorized)."""
    A, B, C = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]

    def cross(o, a, b):
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])

    P = p[:, None, :]
    d1, d2, d3 = cross(P, A, B), cross(P, B, C), cross(P, C, A)
    neg = (d1 < 0) | (d2 < 0) | (d3 < 0)
    pos = (d1 > 0) | (d2 > 0) | (d3 > 0)
    return np.any(~(neg & pos), axis=1)


def object_projected_area(object_points: np.ndarray, axis) -> float:
    """Area [m^2] of the grasped object's model points (N, 3) projected onto the plane normal to ``axis``
    (2-D convex hull; the samples are convex)."""
    from scipy.spatial import ConvexHull

    P = np.asarray(object_points, float)
    R = plane_basis(np.asarray(axis, float))
    uv = P @ R[:, :2]
    return float(ConvexHull(uv).volume)  # in 2-D, "volume" is the area


def area_ratio(contour_area: float, object_area: float) -> float:
    """AreaRatio: min(A, A_obj) / max(A, A_obj) in (0, 1], 1 for equal areas."""
    if contour_area <= 0 or object_area <= 0:
        return 0.0
    return float(min(contour_area, object_area) / max(contour_area, object_area))


def fit_circle(points: np.ndarray, loss_scale: float = 0.0005, radius: float | None = None,
               max_iterations: int = 30, tol: float = 1e-7) -> tuple[np.ndarray, float, float]:
    """Robust circle fit of 2-D points (k, 2): algebraic (Kasa) start, then soft-L1 least squares on the radial
    residuals r_i = |p_i - c| - R, i.e. minimising sum 2 f^2 (sqrt(1 + (r_i / f)^2) - 1) with f = loss_scale,
    by iteratively reweighted Gauss-Newton (weights (1 + (r / f)^2)^-1/2, the loss's derivative: the same
    stationary point as scipy's soft_l1 least_squares, without its per-call overhead); with ``radius`` given, only
    the centre is fitted. Returns (centre (2,), radius, RMS of the inlying residuals) [m]."""
    P = np.asarray(points, float)
    if len(P) < 3:
        raise ValueError("a circle fit needs >= 3 points")
    A = np.column_stack([2 * P, np.ones(len(P))])
    b = (P**2).sum(1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    x = np.array([sol[0], sol[1], math.sqrt(max(sol[2] + sol[:2] @ sol[:2], 1e-12)) if radius is None else radius])
    x = _irls_circle(P, np.zeros(len(P)), x, 3 if radius is None else 2, loss_scale, max_iterations, tol, 1e-12)
    e = np.hypot(P[:, 0] - x[0], P[:, 1] - x[1]) - x[2]
    inl = np.abs(e) < 3 * loss_scale
    rms = float(np.sqrt(np.mean(e[inl] ** 2))) if inl.any() else float(np.sqrt(np.mean(e**2)))
    return x[:2].copy(), float(x[2]), rms


def _solve_small(A: list, b: list) -> np.ndarray | None:
    """x with A x = b for a 2x2 or 3x3 system (nested lists; Cramer's rule on Python floats: np.linalg.solve's
    call overhead is most of the cost of so small a system), or None when it is singular."""
    if len(b) == 2:
        (a, c), (d, e) = A
        det = a * e - c * d
        if det == 0.0 or not math.isfinite(det):
            return None
        return np.array([(b[0] * e - c * b[1]) / det, (a * b[1] - d * b[0]) / det])
    (a, c, f), (g, h, i), (j, k, m) = A
    c0, c1, c2 = h * m - i * k, i * j - g * m, g * k - h * j
    det = a * c0 + c * c1 + f * c2
    if det == 0.0 or not math.isfinite(det):
        return None
    x0 = (b[0] * c0 + c * (i * b[2] - b[1] * m) + f * (b[1] * k - h * b[2])) / det
    x1 = (a * (b[1] * m - i * b[2]) + b[0] * c1 + f * (g * b[2] - b[1] * j)) / det
    x2 = (a * (h * b[2] - b[1] * k) + c * (b[1] * j - g * b[2]) + b[0] * c2) / det
    return np.array([x0, x1, x2])


def _irls_circle(P: np.ndarray, radii: np.ndarray, x: np.ndarray, k: int, loss_scale: float, max_iterations: int,
                 tol: float, damping: float, tol_k: int | None = None) -> np.ndarray:
    """The reweighted Gauss-Newton of `fit_circle` / `fit_circle_offsets`: x = (cx, cy, s), residuals
    |p_i - c| - radii_i - s, soft-L1 weights (1 + (r / f)^2)^-1/2; the first k of x are fitted; stops when the
    step's largest of its first tol_k (default k) components is below tol [m]. The normal equations are built
    from the (3, n) stack of the Jacobian's rows (two matrix products an iteration, no per-point Python)."""
    x = np.array(x, float)
    Px, Py = np.ascontiguousarray(P[:, 0]), np.ascontiguousarray(P[:, 1])
    U = np.ones((3, len(P)))
    reg = damping * np.eye(k)
    f2 = 1.0 / (loss_scale * loss_scale)
    tk = k if tol_k is None else tol_k
    for _ in range(max_iterations):
        dx, dy = Px - x[0], Py - x[1]
        dist = np.sqrt(dx * dx + dy * dy)
        np.maximum(dist, 1e-12, out=dist)
        e = dist - radii - x[2]
        w = 1.0 / np.sqrt(1.0 + e * e * f2)
        np.divide(dx, dist, out=U[0])
        np.divide(dy, dist, out=U[1])
        Uk = U[:k]
        WU = Uk * w  # J = -U: J^T W J = U W U^T, -J^T W e = U W e
        step = _solve_small((WU @ Uk.T + reg).tolist(), (WU @ e).tolist())
        if step is None:
            break
        x[:k] += step
        if float(np.abs(step[:tk]).max()) < tol:
            break
    return x


def shadow_on_plane(occluders: list, viewpoints: list, plane: Plane, origin: np.ndarray, R_frame_plane: np.ndarray,
                    half_extent: float):
    """The shadow on the plane of convex occluders seen from viewpoints, in plane coordinates (a shapely
    geometry, or None when nothing falls on the plane): for each viewpoint C above the plane and each occluder
    (its hull's vertices (k, 3), all in the plane's frame [m]) between C and the plane, the convex hull of its
    vertices projected from C onto the plane (a convex body's shadow is the hull of its vertices' shadows).
    Vertices below the plane are taken on it; an occluder reaching above C (behind the lens) is skipped.
    Clipped to the square of half_extent [m] about the origin (shadows whose bounding box misses it are left
    out before the union)."""
    import shapely

    n, d = plane.normal, plane.d
    occ = [np.asarray(O, float) for O in occluders if len(O) >= 3]
    if not occ:
        return None
    O = np.vstack(occ)  # every occluder's vertices, projected from each viewpoint at once
    which = np.repeat(np.arange(len(occ)), [len(o) for o in occ])
    ho = np.maximum(O @ n + d, 0.0)
    top = np.maximum.reduceat(ho, np.r_[0, np.cumsum([len(o) for o in occ])[:-1]])
    coords, ids = [], []
    for k, C in enumerate(np.asarray(viewpoints, float).reshape(-1, 3)):
        hc = float(n @ C + d)
        use = top < 0.95 * hc  # occluders wholly below the lens (none when the viewpoint is under the plane)
        if hc <= 0 or not use.any():
            continue
        m = use[which]
        t = hc / (hc - ho[m])
        X = C + t[:, None] * (O[m] - C)
        coords.append((X - origin) @ R_frame_plane[:, :2])
        ids.append(k * len(occ) + which[m])
    if not coords:
        return None
    ids = np.concatenate(ids)
    XY = np.vstack(coords)
    # each shadow's vertices are one run (viewpoint by viewpoint, occluder by occluder): the shadows whose
    # bounding box misses the square cannot reach it (most of them: the fingers' fall beside the crop)
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    lo_, hi_ = np.minimum.reduceat(XY, starts, axis=0), np.maximum.reduceat(XY, starts, axis=0)
    hit = np.all((hi_ >= -half_extent) & (lo_ <= half_extent), axis=1)
    if not hit.any():
        return None
    run = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(ids)]))
    sel = hit[run]
    _, ids = np.unique(run[sel], return_inverse=True)  # the shadows kept, in the loop's order
    polys = shapely.convex_hull(shapely.multipoints(XY[sel], indices=ids))
    box = shapely.box(-half_extent, -half_extent, half_extent, half_extent)
    s = shapely.union_all(polys).intersection(box)
    return None if s.is_empty or s.area <= 0 else s


def outside_footprint(intrinsics, T_plane_optical: np.ndarray, plane: Plane, origin: np.ndarray,
                      R_frame_plane: np.ndarray, half_extent: float, inset_px: float = 1.0):
    """The part of the square of half_extent [m] about the origin (plane coordinates) that lies outside the image
    of a pinhole camera (intrinsics (fx, fy, cx, cy, width, height) [px], optical frame T_plane_optical in the
    plane's frame), ``inset_px`` inside its border; None when all of it is in view. Corner rays that miss the plane
    are cut to a far point along the plane (a camera tilted towards the horizon)."""
    import shapely

    fx, fy, cx, cy, w, h = intrinsics
    # the image's footprint on a plane is convex (the plane cut by the image's pyramid): when the square's four
    # corners are in view, all of it is, and no polygon need be made
    sq = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half_extent
    Xo = (origin + sq @ R_frame_plane[:, :2].T - T_plane_optical[:3, 3]) @ T_plane_optical[:3, :3]  # optical
    if np.all(Xo[:, 2] > 1e-6):
        uc, vc = fx * Xo[:, 0] / Xo[:, 2] + cx, fy * Xo[:, 1] / Xo[:, 2] + cy
        if np.all((uc >= inset_px) & (uc <= w - 1 - inset_px) & (vc >= inset_px) & (vc <= h - 1 - inset_px)):
            return None
    u = np.array([inset_px, w - 1 - inset_px, w - 1 - inset_px, inset_px])
    v = np.array([inset_px, inset_px, h - 1 - inset_px, h - 1 - inset_px])
    # the image border sampled densely enough that its projection stays a polygon
    t = np.linspace(0.0, 1.0, 9)[:-1]
    uu = np.concatenate([u[i] + t * (u[(i + 1) % 4] - u[i]) for i in range(4)])
    vv = np.concatenate([v[i] + t * (v[(i + 1) % 4] - v[i]) for i in range(4)])
    rays = np.column_stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)]) @ T_plane_optical[:3, :3].T
    C = T_plane_optical[:3, 3]
    n, d = plane.normal, plane.d
    hc = float(n @ C + d)
    den = rays @ n
    far = 100.0 * half_extent
    tt = np.where(den < -1e-9, -hc / np.where(den < -1e-9, den, -1.0), far / np.maximum(np.linalg.norm(rays, axis=1), 1e-9))
    X = C + tt[:, None] * rays
    X = X - np.outer(X @ n + d, n)  # onto the plane (exact for the hits)
    fp = shapely.Polygon((X - origin) @ R_frame_plane[:, :2])
    if not fp.is_valid:
        fp = fp.buffer(0)
    box = shapely.box(-half_extent, -half_extent, half_extent, half_extent)
    rest = box.difference(fp)
    return None if rest.is_empty or rest.area <= 1e-9 else rest


def thin_interior(uv: np.ndarray, cell: float) -> np.ndarray:
    """2-D points (M, 2) thinned on a grid of ``cell`` [m]: every point of a cell with an empty cell among its
    8 neighbours (the edges, where the contours run), one point of every other cell."""
    from scipy import ndimage

    uv = np.asarray(uv, float)
    if len(uv) == 0:
        return uv
    x, y = uv[:, 0], uv[:, 1]  # column by column (numpy's reductions along a short axis are slow)
    i = ((x - x.min()) / cell).astype(np.int64) + 1  # >= 0 before the 1: truncation floors
    j = ((y - y.min()) / cell).astype(np.int64) + 1
    occ = np.zeros((int(i.max()) + 2, int(j.max()) + 2), bool)
    occ[i, j] = True
    cid = i * occ.shape[1] + j
    inside = ndimage.binary_erosion(occ, np.ones((3, 3), bool)).ravel()[cid]
    idx = np.flatnonzero(inside)
    first = np.full(occ.size, len(uv), np.int64)  # each inside cell's first point (in order), unsorted
    np.minimum.at(first, cid[idx], idx)
    keep = ~inside
    keep[first[first < len(uv)]] = True
    return uv[keep]


def fill_polygon(geom, spacing: float, half_extent: float) -> np.ndarray:
    """Points (k, 2) on a square grid of ``spacing`` [m] inside a shapely geometry (the shadow filled in as
    surface for the concave hull), within the square of half_extent [m]."""
    if geom is None or spacing <= 0:
        return np.zeros((0, 2))
    x0, y0, x1, y1 = geom.bounds
    x0, y0, x1, y1 = max(x0, -half_extent), max(y0, -half_extent), min(x1, half_extent), min(y1, half_extent)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 2))
    gx, gy = np.meshgrid(np.arange(x0, x1 + spacing, spacing), np.arange(y0, y1 + spacing, spacing))
    g = np.column_stack([gx.ravel(), gy.ravel()])
    return g[_contains(geom, g)]


def _contains(geom, xy: np.ndarray) -> np.ndarray:
    """Points (k, 2) in a shapely geometry or on its boundary: a point intersects a polygon exactly when it is
    inside it or on its boundary (one predicate; the geometry prepared when there are many points)."""
    import shapely

    if len(xy) > 256:  # preparing pays for itself on many points only
        shapely.prepare(geom)
    return shapely.intersects_xy(geom, xy[:, 0], xy[:, 1])


def edge_offsets(V: np.ndarray, centre: np.ndarray, cam_uvh: np.ndarray, focal_px: float, rel_jump: float,
                 spacing: float, near_px: float = 1.0, ramp: tuple = (1.2, 0.5)) -> np.ndarray:
    """How far [m] outside the rim the contour of a depth-camera hole lies at each rim vertex (k, 2) (plane
    coordinates [m], rim about ``centre``; camera at cam_uvh: in-plane position and height [m]).

    Across the rim the ray one pixel further in drops into the hole. On the far side (the rim's outward direction
    u along the ray's horizontal direction d) it meets the hole's wall after falling about px / (t u.d), t the
    ray's slope there, px = z / focal_px the pixel's footprint; on the near side it falls to the bottom. The
    D435's edge filter drops a pixel whose 3x3 neighbourhood spans more than ``rel_jump`` of its depth, so the
    disk top's last valid pixel lies near_px pixels (its radius) plus half the points' spacing (``spacing`` [m]:
    the cloud's decimation, stride s = spacing / px) outside the rim where x = t u.d rel_jump focal_px <= 0, and
    on the rim (the wall's top points are plane inliers) for x >= x1 = ramp[0] + ramp[1] s, linearly between.
    Calibrated against the simulator's D435 model (cells 100-111, approach and master viewpoints, 424x240 at
    stride 1: 1.55 px out at x <= 0, on the rim from x = 1.7; 848x480 at stride 2: 1.9 px, from about 2.3)."""
    C = np.asarray(cam_uvh, float)
    hv = V - C[:2]
    dist_h = np.maximum(np.linalg.norm(hv, axis=1), 1e-12)
    t = dist_h / max(float(C[2]), 1e-9)
    out = V - np.asarray(centre, float)
    u = out / np.maximum(np.linalg.norm(out, axis=1), 1e-12)[:, None]
    ud = np.einsum("ij,ij->i", u, hv / dist_h[:, None])
    px = np.hypot(dist_h, float(C[2])) / focal_px
    stride = max(1.0, round(float(spacing) / float(np.median(px))))
    x = t * ud * rel_jump * focal_px
    x1 = ramp[0] + ramp[1] * stride
    return px * (near_px + 0.5 * stride) * np.clip(1.0 - x / x1, 0.0, 1.0)


def fit_circle_offsets(V: np.ndarray, radii: np.ndarray, loss_scale: float = 0.0005, centre0=None,
                       max_iterations: int = 30, tol: float = 1e-7) -> tuple[np.ndarray, float, float]:
    """Centre of a circle from points (k, 2) expected at known distances ``radii`` (k,) [m] from it, give or
    take one common offset e (fitted: the model's error in the radius): residuals |v - c| - radii - e, soft-L1
    by reweighted Gauss-Newton as in `fit_circle`. Returns (centre (2,), e [m], RMS of the inliers [m])."""
    V = np.asarray(V, float)
    R = np.asarray(radii, float)
    x = np.array([*(V.mean(axis=0) if centre0 is None else centre0), 0.0])
    x = _irls_circle(V, R, x, 3, loss_scale, max_iterations, tol, 1e-15, tol_k=2)
    D = V - x[:2]
    e = np.hypot(D[:, 0], D[:, 1]) - R - x[2]
    inl = np.abs(e) < 3 * loss_scale
    rms = float(np.sqrt(np.mean(e[inl] ** 2))) if inl.any() else float(np.sqrt(np.mean(e**2)))
    return x[:2].copy(), float(x[2]), rms


def arc_covered(V: np.ndarray, centre: np.ndarray, max_gap_deg: float = 20.0) -> float:
    """The arc [deg] of a circle about ``centre`` that vertices (k, 2) cover: the sum of the angles between
    successive vertices where they are less than max_gap_deg apart."""
    if len(V) < 2:
        return 0.0
    a = np.sort(np.arctan2(V[:, 1] - centre[1], V[:, 0] - centre[0]))
    gaps = np.diff(np.r_[a, a[0] + 2 * np.pi])
    return math.degrees(float(gaps[gaps <= math.radians(max_gap_deg)].sum()))


@dataclass(frozen=True)
class Candidate:
    """A contour considered: centroid in base [m], area [m^2], area ratio, whether it passed rho, inner ring."""

    centroid_base: np.ndarray
    area: float
    ratio: float
    accepted: bool
    inner: bool


@dataclass
class HoleResult:
    """One view's estimate.

    found: a candidate replaced the demonstrated target. T_base_hole: the estimate (the demonstrated target when
    not found): origin at the hole centre on the plane, +z the plane normal, +x the target's x projected.
    reason: "" when found, else EMPTY_CROP | NO_PLANE | NO_CONTOUR | OCCLUDED | OUT_OF_VIEW. candidates: every contour considered
    (with hull "raster", the regions too far from the object's area to be traced come last, with their raster
    area, never accepted).
    n_crop, n_inliers: point counts. plane: the plane in the target frame (or None). chosen: index into
    candidates or -1. centre_source: "circle" or "centroid". circle_radius, circle_rms [m] (nan if not fitted).
    n_edge: edge points of the chosen contour. covariance: 3x3 position covariance [m^2] in base (a view model:
    see `view_covariance`), identity x 1 m^2 when not found.
    detail: what was seen and from where, and when not found why and which viewpoint would do (the node's
    message). hidden_fraction: share of the hole's area at the target unseen (shadow or outside the image; nan
    without occluders or intrinsics). view_distance [m], view_angle_deg [deg]: the camera's distance to the
    target and its angle from the target's axis. target_pixel: (u, v [px], depth [m]) of the target in the image
    (with intrinsics), image_size (w, h) [px].
    """

    found: bool
    T_base_hole: np.ndarray
    reason: str
    candidates: list[Candidate] = field(default_factory=list)
    n_crop: int = 0
    n_inliers: int = 0
    plane: Plane | None = None
    chosen: int = -1
    centre_source: str = ""
    circle_radius: float = float("nan")
    circle_rms: float = float("nan")
    n_edge: int = 0
    covariance: np.ndarray = field(default_factory=lambda: np.eye(3))
    detail: str = ""
    hidden_fraction: float = float("nan")
    view_distance: float = float("nan")
    view_angle_deg: float = float("nan")
    target_pixel: tuple | None = None
    image_size: tuple = (0, 0)

    @property
    def position(self) -> np.ndarray:
        return self.T_base_hole[:3, 3].copy()

    @property
    def normal(self) -> np.ndarray:
        return self.T_base_hole[:3, 2].copy()


def select_candidate(centres: list, accepted: list, max_distance: float, target_uv=(0.0, 0.0)) -> int:
    """Steps 11-14: the index of the accepted candidate (area ratio > rho, or a partly hidden hole's visible rim
    passing `HoleEstimator.occluded_candidate`) whose centre (2,) is nearest target_uv and nearer than
    max_distance [m], or -1."""
    best, dmin = -1, float(max_distance)
    for i, (c, ok) in enumerate(zip(centres, accepted)):
        d = float(np.linalg.norm(np.asarray(c) - np.asarray(target_uv)))
        if ok and d < dmin:
            best, dmin = i, d
    return best


def view_covariance(rms: float, n_edge: int, distance_sigma: float, R_base_plane: np.ndarray,
                    floor: float = 2e-4) -> np.ndarray:
    """Position covariance [m^2] of one view's estimate in base: in-plane sigma = max(floor, 2 rms / sqrt(n)),
    along the normal the plane's depth sigma (max(floor, distance_sigma)); rotated from the plane frame."""
    s_xy = max(floor, 2.0 * rms / math.sqrt(max(n_edge, 1)))
    s_z = max(floor, distance_sigma)
    return R_base_plane @ np.diag([s_xy**2, s_xy**2, s_z**2]) @ R_base_plane.T


class HoleEstimator:
    """Algorithm 1 with the circle refinement, on one cloud at a time.

    object_points: the grasped object's model (M, 3) in its own frame [m]; object_axis: its insertion axis in
    that frame (the model is projected along it for the area ratio, once, here).
    """

    def __init__(self, object_points: np.ndarray, params: HoleParams = HoleParams(), object_axis=(0.0, 0.0, 1.0)):
        P = np.asarray(object_points, float)
        if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3 or not np.all(np.isfinite(P)):
            raise ValueError("object_points must be a finite (M >= 3, 3) array")
        self.params = params
        self.object_area = object_projected_area(P, object_axis)
        self.object_radius = math.sqrt(self.object_area / math.pi)
        self._disks = None

    def precut(self, points: np.ndarray, T_base_target: np.ndarray, T_base_points: np.ndarray | None = None
               ) -> np.ndarray:
        """Mask of the points (N, 3) (in base, or in the frame T_base_points) that may lie in the crop
        (`box_precut`: a superset, no transform). `estimate` cuts with it first; a caller may cut a camera
        cloud with it before the gripper filter, so the filter only tests the points near the target (the
        result is the same: both are point-wise)."""
        p = self.params
        T_pt = np.asarray(T_base_target, float)  # box (target) coordinates to the points' frame
        if T_base_points is not None:
            T_pt = inv_T(np.asarray(T_base_points, float)) @ T_pt
        h, hz = p.crop_side / 2.0, p.crop_height / 2.0
        return box_precut(np.asarray(points), T_pt, (-h, -h, -hz), (h, h, hz))

    def estimate(self, points: np.ndarray, T_base_target: np.ndarray, T_base_points: np.ndarray | None = None,
                 camera_position: np.ndarray | None = None, occluders: list | None = None,
                 viewpoints: list | None = None, intrinsics=None, precut_done: bool = False) -> HoleResult:
        """One view. points: (N, 3) [m] in base, or in the frame T_base_points (e.g. the optical frame, with the
        camera pose), gripper points already filtered. T_base_target: the demonstrated target (4x4).
        camera_position: the camera's optical centre in base [m]; given, the circle fit leaves out the rim's near
        side (as seen from the camera), where the D435 drops the disk-top pixels next to the depth jump into the
        hole (see `refine_centre`).
        occluders: convex bodies between the camera and the disk (the gripper's fingers and pads, the held
        sample: `GripperFilter.occluders`), each the (k, 3) vertices of its hull in the points' frame [m];
        viewpoints: the centres they are seen from in base (default [camera_position]; the D435's right imager
        too, whose view a valid pixel also needs). Their shadows on the plane (`shadow_on_plane`) are where the
        disk cannot be seen: filled in as surface, so a hole partly hidden by the held sample stays an enclosed
        contour, judged by its visible rim (`occluded_candidate`); a hole hidden behind them is reported as
        OCCLUDED, not as missing. intrinsics: (fx, fy, cx, cy, width, height) [px] of the camera whose optical
        frame T_base_points is: the plane outside the image's footprint is treated as shadow too (a hole at the
        image's edge). precut_done: the points are already cut by `precut` (with these frames), as the node
        cuts the camera cloud before the gripper filter: the cut is not made again."""
        p = self.params
        T_bt = np.asarray(T_base_target, float)
        if T_bt.shape != (4, 4) or not np.all(np.isfinite(T_bt)):
            raise ValueError("T_base_target must be a finite 4x4 transform")
        P = np.asarray(points)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {P.shape}")
        res = HoleResult(found=False, T_base_hole=T_bt.copy(), reason=EMPTY_CROP)
        T_tb = inv_T(T_bt)
        T_tp = T_tb if T_base_points is None else T_tb @ np.asarray(T_base_points, float)
        cam_t = None
        if camera_position is not None:
            cam_t = transform_points(T_tb, np.asarray(camera_position, float)[None])[0]
            rng_, ang = float(np.linalg.norm(cam_t)), math.degrees(math.atan2(np.hypot(*cam_t[:2]), cam_t[2]))
            res.view_distance, res.view_angle_deg = rng_, ang
        if intrinsics is not None and T_base_points is not None:  # where the target is in the image
            q = transform_points(inv_T(T_tp), np.zeros((1, 3)))[0]
            fx, fy, cx, cy, w, hgt = intrinsics
            res.target_pixel = (float(fx * q[0] / q[2] + cx), float(fy * q[1] / q[2] + cy), float(q[2])) \
                if q[2] > 1e-6 else (float("nan"), float("nan"), float(q[2]))
            res.image_size = (int(w), int(hgt))
        h = p.crop_side / 2.0
        if not precut_done:
            P = P[self.precut(P, T_bt, T_base_points)]  # few points left to transform
        Pt = transform_points(T_tp.astype(np.float32), P.astype(np.float32, copy=False))  # step 2
        keep = crop_cube(Pt, p.crop_side, p.crop_height)  # step 3 (NaN and inf fail it)
        Pt, P = Pt[keep].astype(np.float64), P[keep]
        res.n_crop = len(Pt)
        if len(Pt) < max(p.min_crop_points, p.ransac_n):  # step 4
            res.detail = (f"{len(Pt)} points in the crop: the target is out of the camera's view, or nearer than "
                          "its minimum range" + self._where(res))
            return res
        plane = segment_plane(Pt, p.plane_distance, p.ransac_n, p.ransac_iterations, p.seed,  # step 5
                              max_points=p.ransac_points)
        res.n_inliers = len(plane.inliers)
        tilt = math.acos(min(1.0, abs(float(plane.normal[2]))))
        if len(plane.inliers) < p.min_plane_inliers or tilt > p.max_plane_tilt:
            res.reason = NO_PLANE
            res.detail = (f"best plane {len(plane.inliers)} of {len(Pt)} points, tilted {math.degrees(tilt):.0f} "
                          f"deg: too little of the top face is seen" + self._where(res))
            return res
        res.plane = plane
        uv, R_tp = plane_coordinates(Pt[plane.inliers], plane)  # step 6 (`project_inliers`' 2-D coordinates)
        origin = -plane.d * plane.normal  # the target origin's foot on the plane = (0, 0) in uv
        cam_uvh = None if cam_t is None else (cam_t - origin) @ R_tp  # in-plane coordinates, height above it
        focal = None if intrinsics is None else float(intrinsics[0])
        shadow = None
        if occluders:
            views = [np.asarray(v, float) for v in (viewpoints if viewpoints else
                                                    ([] if camera_position is None else [camera_position]))]
            occ_t = [transform_points(T_tp, np.asarray(o, float)) for o in occluders]
            shadow = shadow_on_plane(occ_t, [transform_points(T_tb, v[None])[0] for v in views], plane, origin,
                                     R_tp, h)
        grip_shadow, out_of_view = shadow, None
        if intrinsics is not None and T_base_points is not None:
            out_of_view = outside_footprint(intrinsics, T_tp, plane, origin, R_tp, h)
            if out_of_view is not None:
                shadow = out_of_view if shadow is None else shadow.union(out_of_view)
        spacing = None
        if intrinsics is not None and T_base_points is not None and p.spacing_from_camera:
            R_, t_ = T_tp[:3, :3], T_tp[:3, 3]  # the plane in the optical frame: n_o = R^T n, d_o = n . t + d
            spacing = camera_point_spacing(P, R_.T @ plane.normal, float(plane.normal @ t_) + plane.d,
                                           float(intrinsics[0]), float(intrinsics[1]), index=plane.inliers)
        if spacing is None:
            spacing = point_spacing(uv) if len(uv) >= 3 else p.alpha
        if p.thin_cell > 0 and spacing < p.thin_cell:  # a near view: thin the surface's inside, keep its edges
            uv = thin_interior(uv, p.thin_cell)
        if shadow is not None:
            uv = np.vstack([uv, fill_polygon(shadow, max(spacing, p.thin_cell), h)])
        contours, untraced = self.contours(uv, spacing)  # step 7
        a_eff = max(p.alpha, p.alpha_spacing_factor * spacing)
        shade = None if shadow is None else shadow.buffer(p.shadow_buffer_alphas * a_eff)
        ratios, ok, centres, fits = [], [], [], []
        for i, c in enumerate(contours):  # steps 8-14, with the shadow
            virtual = (np.zeros(len(c.vertices), bool) if shade is None else
                       _contains(shade, c.vertices))
            if virtual.any() and c.region is not None and c.inner:
                # a hole bordering the shadow is judged by its visible rim alone (`occluded_candidate`): its
                # contour traced exactly (`traced_contour`; rare, so the Delaunay's cost stays off most frames)
                t = traced_contour(uv, c.region, a_eff, p.trace_margin_alphas * a_eff
                                   + 2 * a_eff / p.raster_cells_per_alpha)
                if t is not None and len(t.vertices) >= p.min_contour_vertices:
                    contours[i] = c = t
                    virtual = _contains(shade, c.vertices)
            fit = None
            if p.inner_only and not c.inner:
                r, good, cen = area_ratio(c.area, self.object_area), False, c.centroid
            elif virtual.any():
                fit = self.occluded_candidate(c, virtual, shadow, cam_uvh, focal, spacing)
                r, good, cen = fit["ratio"], fit["ok"], fit["centre"]
            else:
                r = area_ratio(c.area, self.object_area)
                good, cen = r > p.area_ratio_min and len(c.vertices) >= 3, c.centroid
            good = bool(good and np.linalg.norm(cen) < p.max_offset)
            ratios.append(r), ok.append(good), centres.append(cen), fits.append(fit)
        best = select_candidate(centres, ok, p.max_offset)

        def to_base(uv2):  # plane coordinates (k, 2) or (2,) to base
            X = transform_points(T_bt, origin + np.reshape(uv2, (-1, 2)) @ R_tp[:, :2].T)
            return X if np.ndim(uv2) == 2 else X[0]

        cb = to_base(np.array([*centres, *(g.centroid for g in untraced)]).reshape(-1, 2))  # one transform
        res.candidates = [Candidate(x, c.area, float(r), bool(g), c.inner)
                          for x, c, r, g in zip(cb, contours, ratios, ok)]
        res.candidates += [Candidate(x, g.area, area_ratio(g.area, self.object_area), False, g.inner)
                           for x, g in zip(cb[len(contours):], untraced)]
        r_hole = self.object_radius + p.hole_clearance
        hid_grip = hid_view = search_grip = search_view = 0.0
        if shadow is not None:
            import shapely

            if self._disks is None:  # per-estimator constants: the hole at the target, the search area
                self._disks = (shapely.Point(0.0, 0.0).buffer(r_hole, 32),
                               shapely.Point(0.0, 0.0).buffer(p.max_offset, 32))  # where the hole's centre may be
            disk, search = self._disks
            res.hidden_fraction = float(disk.intersection(shadow).area / disk.area)
            if grip_shadow is not None:
                hid_grip = float(disk.intersection(grip_shadow).area / disk.area)
                search_grip = float(search.intersection(grip_shadow).area / search.area)
            if out_of_view is not None:
                hid_view = float(disk.intersection(out_of_view).area / disk.area)
                search_view = float(search.intersection(out_of_view).area / search.area)
        if best < 0:
            shaded = [f for f, c in zip(fits, contours) if f is not None and c.inner
                      and np.linalg.norm(f["centre"]) < p.max_offset]
            hid_grip, hid_view = max(hid_grip, search_grip), max(hid_view, search_view)
            if max(hid_grip, hid_view) >= p.hidden_reason or shaded:
                seen = (f"; the hole's contour borders it, its visible rim covers "
                        f"{max(f['arc_deg'] for f in shaded):.0f} deg (needs {p.occluded_min_arc_deg:.0f})"
                        if shaded else "")
                if hid_grip >= hid_view:
                    res.reason = OCCLUDED
                    res.detail = (f"{100 * hid_grip:.0f}% of the hole at the target or of the search area "
                                  f"({1e3 * p.max_offset:.0f} mm about it) lies in the shadow of the "
                                  f"gripper / held sample{seen}: see it with the hole on the camera's side of the "
                                  "tool (the TCP moved towards the camera), or from higher" + self._where(res))
                else:
                    res.reason = OUT_OF_VIEW
                    res.detail = (f"{100 * hid_view:.0f}% of the hole at the target or of the search area lies "
                                  f"outside the image{seen}: "
                                  "aim the camera closer to the target" + self._where(res))
            else:
                res.reason = NO_CONTOUR
                res.detail = (f"{len(contours)} contour(s), none a hole within {1e3 * p.max_offset:.0f} mm "
                              f"(area ratios {', '.join(f'{x:.2f}' for x in ratios[:6])})" + self._where(res))
            return res
        c = contours[best]
        if fits[best] is not None:
            f = fits[best]
            centre, src, rms, n_edge, radius = f["centre"], "circle_visible", f["rms"], f["n_edge"], f["radius"]
        else:
            centre, src, rms, n_edge, radius = self.refine_centre(c, cam_uvh, focal, spacing=spacing)
        res.centre_source, res.n_edge = src, n_edge
        if src.startswith("circle"):
            res.circle_radius, res.circle_rms = radius, rms
        R_base_plane = T_bt[:3, :3] @ R_tp
        T = np.eye(4)
        T[:3, :3] = R_base_plane
        T[:3, 3] = to_base(centre)
        res.T_base_hole = T
        res.found, res.reason, res.chosen = True, "", best
        res.detail = "found" + self._where(res)
        res.covariance = view_covariance(rms, n_edge, p.plane_distance / 2.0, R_base_plane)
        return res

    @staticmethod
    def _where(res: HoleResult) -> str:
        if not np.isfinite(res.view_distance):
            return ""
        px = ""
        if res.target_pixel is not None:
            u, v, z = res.target_pixel
            w, h = res.image_size
            px = (f", the target at pixel ({u:.0f}, {v:.0f}) of {w}x{h}, {z:.3f} m deep"
                  if np.isfinite(u) and 0 <= u < w and 0 <= v < h else ", the target outside the image")
        return f" (camera {res.view_distance:.3f} m from the target, {res.view_angle_deg:.0f} deg off its axis{px})"

    def occluded_candidate(self, c: Contour, virtual: np.ndarray, shadow, cam_uvh: np.ndarray | None = None,
                           focal_px: float | None = None, spacing: float | None = None) -> dict:
        """A contour bordering the occluders' shadow (``virtual``: its vertices on the shadow's edge): the circle
        of the hole's radius (object radius + hole_clearance) fitted to the visible rim, accepted (``ok``)
        when it covers occluded_min_arc_deg (`arc_covered`), fits within occluded_rms_max, a free-radius fit
        agrees within circle_radius_tolerance, at most occluded_max_hidden of the circle is in the shadow and the
        contour's area passes rho against the circle's visible area (``ratio``). The visible rim is fitted with
        the D435's edge filter modelled (`edge_offsets`, with the camera and its focal length known and
        edge_model on); else, seen more than steep_view_deg from the hole's axis, on its far side only (outward
        more than near_side_deg from the camera: the near side lies a pixel outside the rim and, the far side
        hidden, would pull the centre towards the camera). Keys: ok, centre (2,), radius, rms, n_edge, arc_deg,
        hidden, ratio."""
        import shapely

        p = self.params
        V = c.vertices[~virtual]
        r_h = self.object_radius + p.hole_clearance
        out = {"ok": False, "centre": c.centroid, "radius": float("nan"), "rms": float("nan"), "n_edge": len(V),
               "arc_deg": 0.0, "hidden": 1.0, "ratio": 0.0}
        if len(V) < max(6, p.min_contour_vertices // 2):
            return out
        cc, _, rms = fit_circle(V, p.circle_loss_scale, r_h)
        _, r_free, _ = fit_circle(V, p.circle_loss_scale)
        if cam_uvh is not None and focal_px and p.edge_model:
            cc, rms = self._edge_fit(V, cc, r_h, cam_uvh, focal_px, spacing)
        elif cam_uvh is not None:
            to_cam = np.asarray(cam_uvh[:2], float) - cc
            steep = math.degrees(math.atan2(np.linalg.norm(to_cam), max(float(cam_uvh[2]), 1e-9)))
            if steep > p.steep_view_deg and np.linalg.norm(to_cam) > 1e-6:
                out_dir = V - cc
                cosang = (out_dir @ (to_cam / np.linalg.norm(to_cam))) / np.maximum(
                    np.linalg.norm(out_dir, axis=1), 1e-12)
                V = V[cosang <= math.cos(math.radians(p.near_side_deg))]
                if len(V) < 6:
                    return out
                cc, _, rms = fit_circle(V, p.circle_loss_scale, r_h)
        arc = arc_covered(V, cc)
        disk = shapely.Point(*cc).buffer(r_h, 64)
        hidden = float(disk.intersection(shadow).area / disk.area)
        ratio = area_ratio(c.area, disk.area * (1.0 - hidden))
        ok = (arc >= p.occluded_min_arc_deg and rms <= p.occluded_rms_max and hidden <= p.occluded_max_hidden
              and abs(r_free - r_h) <= p.circle_radius_tolerance * r_h and ratio > p.area_ratio_min)
        out.update(ok=bool(ok), centre=cc, radius=r_h, rms=rms, n_edge=len(V), arc_deg=arc, hidden=hidden,
                   ratio=ratio)
        return out

    def contours(self, uv: np.ndarray, spacing: float | None = None) -> tuple[list[Contour], list[RasterRegion]]:
        """Step 7 on the projected inliers (M, 2): (the closed contours with at least min_contour_vertices
        vertices, the raster regions not made contours). hull "delaunay": every contour of the alpha shape of all
        the points. hull "raster" and "traced": the regions of `raster_regions` at the effective alpha (max(alpha,
        alpha_spacing_factor x `point_spacing`)); those whose raster area ratio exceeds rho x raster_ratio_slack
        are made contours -- "raster": an inner region by `raster_contour` (its bounding points, no
        triangulation), an outer one (a candidate only without inner_only) by `traced_contour`; "traced": every
        one by `traced_contour` (the exact alpha-shape contour) -- the others (far from the object's area: never
        candidates) are returned as regions, for the record. spacing: the points' `point_spacing` [m] when
        known."""
        p = self.params
        if p.hull == "delaunay":
            return [c for c in concave_hull(uv, p.alpha, p.alpha_spacing_factor)
                    if len(c.vertices) >= p.min_contour_vertices], []
        if len(uv) < 3:
            return [], []
        s = point_spacing(uv) if spacing is None else spacing
        a = max(p.alpha, p.alpha_spacing_factor * s)
        cell = a / p.raster_cells_per_alpha
        out, untraced = [], []
        regions, ij, lo = raster_regions(uv, a, cell, index=True)
        for g in regions:
            c = None
            if area_ratio(g.area, self.object_area) > p.area_ratio_min * p.raster_ratio_slack:
                if p.hull == "raster" and g.inner:
                    c = raster_contour(uv, g, a, p.raster_band_cells, ij, lo)
                elif p.hull == "traced" or not p.inner_only:
                    c = traced_contour(uv, g, a, p.trace_margin_alphas * a + 2 * cell)
            if c is not None and len(c.vertices) >= p.min_contour_vertices:
                out.append(c)
            else:
                untraced.append(g)
        return out, untraced

    def _edge_fit(self, V: np.ndarray, cc: np.ndarray, r_h: float, cam_uvh: np.ndarray, focal_px: float,
                  spacing: float | None, rounds: int = 3, settle: float = 2e-5) -> tuple[np.ndarray, float]:
        """The rim vertices V (k, 2) fitted by the circle of radius r_h [m] with the D435's edge filter modelled
        (`edge_offsets`, `fit_circle_offsets`), from the centre cc: the offsets depend on the centre, so up to
        ``rounds`` refits, each from the last centre, until it moves less than ``settle`` [m] (on the bench's
        frames each refit moves the centre some 25 times less than the one before: about 1 mm, 10-50 um,
        then 2 um at most, so a refit that moved less than 20 um leaves the centre within 1 um). (centre, RMS)."""
        p = self.params
        rms = float("nan")
        for _ in range(rounds):
            off = edge_offsets(V, cc, cam_uvh, focal_px, p.edge_rel_jump, spacing or 0.0, p.edge_near_px)
            c_new, _, rms = fit_circle_offsets(V, r_h + off, p.circle_loss_scale, cc)
            moved = float(np.hypot(*(c_new - cc)))
            cc = c_new
            if moved < settle:
                break
        return cc, rms

    def refine_centre(self, c: Contour, cam_uvh: np.ndarray | None = None, focal_px: float | None = None,
                      keep: np.ndarray | None = None, spacing: float | None = None):
        """(centre (2,), source "circle_edge" | "circle" | "centroid", residual RMS [m], edge points used,
        radius [m]).

        With the camera's position and focal length known (and hole_clearance > 0) and edge_model on: the circle
        of the hole's radius fitted to every vertex, each expected where the D435's edge filter leaves the
        contour (`edge_offsets`: up to a pixel and a half outside the rim on the near side, on it on the far
        side), give or take a common offset (`fit_circle_offsets`; "circle_edge"). ``keep``: the vertices that
        may be used (the others border a shadow); spacing: the points' spacing [m] (their decimation). Otherwise:

        The robust circle fit of the contour's vertices replaces the polygon centroid when its radius is within
        circle_radius_tolerance of the object's. Knowing the camera's position in the plane frame (cam_uvh: in-plane
        coordinates and height), an oblique view (more than steep_view_deg from the normal) is refitted on the
        rim's far side only (vertices whose outward direction is more than near_side_deg from the direction to the
        camera), with the radius fixed to the object's plus hole_clearance when that is > 0: on the near side the
        rim borders the deep view into the hole, the D435 invalidates the disk-top pixels next to that jump (edge
        filter) and the contour lies about a pixel outside the rim, which would pull the centre towards the
        camera; on the far side the rim borders the hole's own wall, seen at a slant, and stays put. Seen from
        nearly straight above, the wall is a depth jump all around, the erosion is symmetric and the full fit
        stands.
        """
        p = self.params
        r_obj = self.object_radius
        coarse = (c.centroid, "centroid", r_obj * 0.05, len(c.vertices), float("nan"))
        if not p.refine_circle or len(c.vertices) < 5:
            return coarse
        V = c.vertices if keep is None else c.vertices[keep]
        if len(V) < 5:
            return coarse
        cc, rr, rms = fit_circle(V, p.circle_loss_scale)
        if p.edge_model and cam_uvh is not None and focal_px and p.hole_clearance > 0:
            if abs(rr - r_obj) > p.circle_radius_tolerance * r_obj or np.linalg.norm(cc - c.centroid) > r_obj:
                return coarse
            r_h = r_obj + p.hole_clearance
            cc, rms = self._edge_fit(V, cc, r_h, cam_uvh, focal_px, spacing)
            return cc, "circle_edge", rms, len(V), r_h
        if cam_uvh is not None:
            to_cam = np.asarray(cam_uvh[:2], float) - cc
            nrm = np.linalg.norm(to_cam)
            oblique = math.degrees(math.atan2(nrm, max(float(cam_uvh[2]), 1e-9))) > p.steep_view_deg
            if oblique and nrm > 1e-6:
                out = V - cc
                cosang = (out @ (to_cam / nrm)) / np.maximum(np.linalg.norm(out, axis=1), 1e-12)
                far = cosang <= math.cos(math.radians(p.near_side_deg))
                if far.sum() >= max(5, len(V) // 4):
                    V = V[far]
                    fixed = r_obj + p.hole_clearance if p.hole_clearance > 0 else None
                    cc, rr, rms = fit_circle(V, p.circle_loss_scale, fixed)
        if abs(rr - r_obj) > p.circle_radius_tolerance * r_obj or np.linalg.norm(cc - c.centroid) > r_obj:
            return coarse
        return cc, "circle", rms, len(V), rr


def estimate_hole(points_base: np.ndarray, T_base_target: np.ndarray, object_points: np.ndarray,
                  params: HoleParams = HoleParams(), object_axis=(0.0, 0.0, 1.0),
                  camera_position: np.ndarray | None = None) -> HoleResult:
    """Algorithm 1 (with the circle refinement) on one cloud in base: `HoleEstimator` made and run once."""
    return HoleEstimator(object_points, params, object_axis).estimate(points_base, T_base_target,
                                                                      camera_position=camera_position)


# ---------------------------------------------------------------------------------------------------------------
# fusion of successive views
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FusionParams:
    """Fusion of per-view hole estimates.

    gate_chi2: a view is an outlier when its Mahalanobis distance^2 to the running estimate (with both
        covariances) exceeds this [1] (16.27 = chi-square 3 dof at 0.999).
    gate_floor: minimum position sigma used in the gate [m], so that a tight running estimate does not reject
        views for sub-millimetre disagreements the view model does not capture.
    reset_after: this many consecutive outliers replace the running estimate (the target moved) [1].
    """

    gate_chi2: float = 16.27
    gate_floor: float = 0.0015
    reset_after: int = 3


class HoleFusion:
    """Running estimate of the hole position (inverse-covariance weighted) and normal, with outlier gating.

    `update(result)` takes a `HoleResult`; views without a candidate are ignored. `T_base_hole`,
    `covariance` [m^2], `views` (accepted), `rejected` (total outliers).
    """

    def __init__(self, params: FusionParams = FusionParams()):
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.info = np.zeros((3, 3))  # information matrix
        self.info_vec = np.zeros(3)
        self.normal_sum = np.zeros(3)
        self.x_hint = np.array([1.0, 0.0, 0.0])
        self.views = 0
        self.rejected = 0
        self._consecutive = 0

    @property
    def position(self) -> np.ndarray | None:
        return None if self.views == 0 else np.linalg.solve(self.info, self.info_vec)

    @property
    def covariance(self) -> np.ndarray | None:
        return None if self.views == 0 else np.linalg.inv(self.info)

    @property
    def normal(self) -> np.ndarray | None:
        return None if self.views == 0 else self.normal_sum / np.linalg.norm(self.normal_sum)

    @property
    def T_base_hole(self) -> np.ndarray | None:
        if self.views == 0:
            return None
        T = np.eye(4)
        T[:3, :3] = plane_basis(self.normal, self.x_hint)
        T[:3, 3] = self.position
        return T

    def update(self, result: HoleResult) -> bool:
        """Fuse one view; True if it was accepted."""
        if not result.found:
            return False
        p, C = result.position, result.covariance
        if self.views > 0:
            S = self.covariance + C + np.eye(3) * self.params.gate_floor**2
            e = p - self.position
            if float(e @ np.linalg.solve(S, e)) > self.params.gate_chi2:
                self.rejected += 1
                self._consecutive += 1
                if self._consecutive < self.params.reset_after:
                    return False
                self.reset_keep_counts()
        W = np.linalg.inv(C)
        self.info += W
        self.info_vec += W @ p
        self.normal_sum += result.normal / max(float(np.sqrt(np.trace(C))), 1e-6)
        self.x_hint = result.T_base_hole[:3, 0]
        self.views += 1
        self._consecutive = 0
        return True

    def reset_keep_counts(self) -> None:
        rejected = self.rejected
        self.reset()
        self.rejected = rejected
