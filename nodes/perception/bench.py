"""Benchmarks of the perception algorithms on frames of the real D435 renderer and noise model (`sim.camera`).

`bench_hole(scenes, seed)` and `bench_track(scenes, seed)` return JSON-able dicts (the CLI prints them); they
print nothing. Truth comes from the simulator (`nodes.perception.scenes`), never from inside the algorithms. Wall
time is measured here only (perf_counter around the algorithm calls), never used by the algorithms.
"""

from __future__ import annotations

import math
import time

import numpy as np

from nodes.perception.gripper_filter import GripperFilter
from nodes.perception.hole import HoleEstimator, HoleFusion
from nodes.perception.scenes import SimViews, draw_approach, held_pose, optical_pose_looking_at, tool_down_R
from nodes.perception.tracker import InHandTracker, TrackerParams, cylinder_model, pose_errors
from sim.cell import build_cell
from sim.kinematics import make_T, rot_x


def _warm_up() -> None:
    """Import the libraries the algorithms load lazily, so the first timed frame does not pay for it."""
    import open3d  # noqa: F401
    import scipy.optimize  # noqa: F401
    import scipy.spatial  # noqa: F401
    import shapely  # noqa: F401


def _pct(x, q) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else float("nan")


def sample_model(radius: float, height: float, n: int = 2000, seed: int = 0) -> np.ndarray:
    """P_obj: points (n, 3) on a cylinder's side (the grasped sample's model, object frame, z the axis)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a), rng.uniform(-height / 2, height / 2, n)])


def bench_hole(scenes: int = 20, seed: int = 0, views: int = 5, mode: str = "848x480", stride: int = 2) -> dict:
    """Hole estimation over `scenes` cells (cell seed = seed * 1000 + i: disk angle, sample heights), one approach
    each toward a random hole with `views` views from 0.45 to 0.25 m (see `scenes.draw_approach`), holding a
    sample; the D435 `mode` with the depth camera node's `stride`.

    Per frame: err_mm_p50/p95 (|estimated - true hole centre|), normal_err_deg_p95, found_rate, wrong_hole_rate
    (found, but nearer another hole than the true one), ms_p50/ms_p99 (estimator) and filter_ms_p50 (gripper
    filter); fused_*: the same errors of the fused estimate after the approach's last view. approaches_redrawn:
    approaches drawn again because the truth said the hole was occluded or IK failed (not counted as frames).
    """
    _warm_up()
    rng = np.random.default_rng(seed)
    errs, nerrs, ms, fms, found, wrong, ferrs, fnerrs, reasons = [], [], [], [], [], [], [], [], {}
    redrawn, skipped = 0, 0
    for i in range(scenes):
        cell = build_cell(seed=seed * 1000 + i)
        sv = SimViews(cell, mode=mode, stride=stride)
        try:
            gf = GripperFilter(cell)
            r_s = cell.params.tray.sample_diameter / 2
            name = cell.sample_body_names[0]
            est = HoleEstimator(sample_model(r_s, float(cell.sample_heights[0]), seed=i))
            holes = cell.hole_poses()
            hole = int(rng.integers(len(holes)))
            T_ts = held_pose(rng)
            ap = draw_approach(sv, rng, hole, n_views=views, held=(name, T_ts))
            if ap is None:
                skipped += 1
                continue
            redrawn += ap.tries - 1
            fus = HoleFusion()
            opening = 2 * r_s / math.sin(cell.params.gripper.pad_half_angle)
            for T_bo, q in ap.views:
                f = sv.render(sv.scene_qpos(q, opening, held=(name, T_ts)), rng)
                t0 = time.perf_counter()
                pts = gf(f.points, opening)
                t1 = time.perf_counter()
                res = est.estimate(pts, ap.T_base_target, f.T_base_optical, f.T_base_optical[:3, 3])
                t2 = time.perf_counter()
                fms.append(1e3 * (t1 - t0))
                ms.append(1e3 * (t2 - t1))
                found.append(res.found)
                if not res.found:
                    reasons[res.reason] = reasons.get(res.reason, 0) + 1
                    continue
                d = np.linalg.norm(holes[:, :3, 3] - res.position, axis=1)
                wrong.append(int(np.argmin(d)) != hole)
                errs.append(1e3 * d[hole])
                nerrs.append(math.degrees(math.acos(min(1.0, abs(float(res.normal @ holes[hole][:3, 2]))))))
                fus.update(res)
            if fus.views:
                ferrs.append(1e3 * float(np.linalg.norm(fus.position - holes[hole][:3, 3])))
                fnerrs.append(math.degrees(math.acos(min(1.0, abs(float(fus.normal @ holes[hole][:3, 2]))))))
        finally:
            sv.close()
    n = len(found)
    return {
        "scenes": scenes, "seed": seed, "mode": mode, "stride": stride, "frames": n,
        "err_mm_p50": _pct(errs, 50), "err_mm_p95": _pct(errs, 95), "err_mm_max": _pct(errs, 100),
        "normal_err_deg_p95": _pct(nerrs, 95),
        "found_rate": float(np.mean(found)) if n else float("nan"),
        "wrong_hole_rate": float(np.mean(wrong)) if wrong else 0.0,
        "ms_p50": _pct(ms, 50), "ms_p99": _pct(ms, 99), "filter_ms_p50": _pct(fms, 50),
        "fused_err_mm_p50": _pct(ferrs, 50), "fused_err_mm_p95": _pct(ferrs, 95), "fused_err_mm_max": _pct(ferrs, 100),
        "fused_normal_err_deg_p95": _pct(fnerrs, 95),
        "not_found_reasons": reasons, "approaches_redrawn": redrawn, "scenes_without_approach": skipped,
    }


def bench_track(scenes: int = 10, seed: int = 0, frames: int = 8, mode: str = "424x240", stride: int = 1) -> dict:
    """In-hand tracking over `scenes` cells: the tallest sample held with its bottom 27-35 mm below the TCP
    (grasped near its top, as for an insertion; the D435's Min-Z hides everything nearer, so the 848x480 mode,
    Min-Z 195 mm, sees no held sample at all and the default here is 424x240 at stride 1), a random tool pose
    over the table, `frames` frames while the sample slips slowly (0.1 mm and 0.1 deg per frame) in the grasp.

    pos_err_mm_p95, ang_err_deg_p95 (axis angle; the cylinder's symmetries are blind) over tracked frames;
    global_ms_p50 (frames that ran a global registration), icp_ms_p50 (ICP-only frames); lost_rate (frames
    without a pose); recovered_rate: started from a deliberately wrong pose (8 mm off, 20 deg tilted), the share
    of scenes tracked again within 1 mm and 2 deg after at most 2 frames.
    """
    _warm_up()
    rng = np.random.default_rng(seed)
    pe, ae, gms, ims, lost, rec, npts = [], [], [], [], [], [], []
    for i in range(scenes):
        cell = build_cell(seed=seed * 1000 + i)
        sv = SimViews(cell, mode=mode, stride=stride)
        try:
            k = int(np.argmax(cell.sample_heights))
            name, h = cell.sample_body_names[k], float(cell.sample_heights[k])
            r_s = cell.params.tray.sample_diameter / 2
            mp, mn = cylinder_model(r_s, h, 0.001)
            fx = sv.intrinsics[0]
            tr = InHandTracker(cell, mp, mn, TrackerParams(object_height=h, focal_px=fx, seed=seed * 1000 + i))
            opening = 2 * r_s / math.sin(cell.params.gripper.pad_half_angle)
            T_ts = held_pose(rng, z_range=(0.027 - h / 2, 0.035 - h / 2))
            q = None
            while q is None:
                aim = np.array([rng.uniform(0.2, 0.45), rng.uniform(-0.1, 0.3), 0.0])
                q = sv.ik_optical(optical_pose_looking_at(cell, aim, rng.uniform(0.3, 0.5),
                                                          tool_down_R(rng.uniform(-np.pi, np.pi))))
            def frame():
                f = sv.render(sv.scene_qpos(q, opening, held=(name, T_ts)), rng)
                t0 = time.perf_counter()
                r = tr.update(f.points, opening)
                dt = 1e3 * (time.perf_counter() - t0)
                npts.append(r.n_points)
                if r.ok and r.T_tcp_object is not None:
                    return r, dt, *pose_errors(r.T_tcp_object, T_ts)
                return r, dt, float("nan"), float("nan")

            for _ in range(frames):
                r, dt, e, a = frame()
                (gms if r.reinitialised else ims).append(dt)
                lost.append(not r.ok)
                if r.ok:
                    pe.append(1e3 * e)
                    ae.append(math.degrees(a))
                T_ts = T_ts @ make_T(rot_x(math.radians(0.1)), rng.normal(0, 1e-4, 3))  # slow slip in the grasp
            tr.reset(T_ts @ make_T(rot_x(math.radians(20.0)), (0.008, 0.0, 0.0)))  # the deliberately wrong start
            ok = False
            for _ in range(2):
                r, dt, e, a = frame()
                ok = bool(r.ok and e <= 1e-3 and a <= math.radians(2.0))
                if ok:
                    break
            rec.append(ok)
        finally:
            sv.close()
    return {
        "scenes": scenes, "seed": seed, "mode": mode, "stride": stride,
        "pos_err_mm_p50": _pct(pe, 50), "pos_err_mm_p95": _pct(pe, 95),
        "ang_err_deg_p50": _pct(ae, 50), "ang_err_deg_p95": _pct(ae, 95),
        "global_ms_p50": _pct(gms, 50), "icp_ms_p50": _pct(ims, 50), "icp_ms_p99": _pct(ims, 99),
        "lost_rate": float(np.mean(lost)) if lost else float("nan"),
        "recovered_rate": float(np.mean(rec)) if rec else float("nan"),
        "object_points_p50": _pct(npts, 50),
    }
