"""Benchmarks of the perception algorithms on frames of the real D435 renderer and noise model (`sim.camera`).

`bench_hole(scenes, seed)` and `bench_track(scenes, seed)` return JSON-able dicts (the CLI prints them); they
print nothing. Truth comes from the simulator (`nodes.perception.scenes`), never from inside the algorithms. Wall
time is measured here only (perf_counter around the algorithm calls), never used by the algorithms.
"""

from __future__ import annotations

import math
import time

import numpy as np

from nodes.perception.gripper_filter import GripperFilter, held_sample_filter
from nodes.perception.hole import HoleEstimator, HoleFusion
from nodes.perception.scenes import (SimViews, draw_approach, held_pose, optical_pose_looking_at, tool_down_R,
                                     tool_vertical_q, turned_target)
from nodes.perception.tracker import InHandTracker, TrackerParams, cylinder_model, pose_errors
from sim.cell import build_cell
from sim.kinematics import make_T, rot_x


def _warm_up() -> None:
    """Import the libraries the algorithms load lazily, so the first timed frame does not pay for it."""
    import open3d  # noqa: F401
    import scipy.ndimage  # noqa: F401
    import scipy.optimize  # noqa: F401
    import scipy.spatial  # noqa: F401
    import shapely  # noqa: F401


def _pct(x, q) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else float("nan")


def _mean(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def _load() -> float:
    """The machine's 1-minute load average at the end of the run (the figures' context; nan where unknown)."""
    try:
        import os

        return float(os.getloadavg()[0])
    except (OSError, AttributeError):
        return float("nan")


def sample_model(radius: float, height: float, n: int = 2000, seed: int = 0) -> np.ndarray:
    """P_obj: points (n, 3) on a cylinder's side (the grasped sample's model, object frame, z the axis)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a), rng.uniform(-height / 2, height / 2, n)])


# the master's observation poses, tool vertical above the taught target (`scenes.tool_vertical_q`): the TCP's
# offset against the tool's x axis [m] (+: the camera, 64 mm along x from the tool axis, towards the target).
# over_target: the TCP above the target (the master's rest above the taught hole); camera_over_target: the camera
# above it; behind_target: the target beyond the tool as seen from the camera (the taught skill's transport end:
# the TCP about 40 mm short of the hole)
LIVE_CLASSES = {"over_target": 0.0, "camera_over_target": 0.064, "behind_target": -0.04}
LIVE_HEIGHTS = (0.055, 0.08, 0.11, 0.14, 0.17)  # TCP above the disk top [m]


def _estimate(est: HoleEstimator, gf: GripperFilter, f, target: np.ndarray, opening: float, intrinsics):
    """The hole estimator node's steps on one frame (`nodes.hole_estimator`: the cloud cut to the crop's
    bounding box, the gripper filter on what is left, the estimator): (result, filter ms, estimator ms, CPU ms of
    the whole frame: the process's CPU time (process_time, all its threads), which other processes' load
    inflates far less than wall time, wall ms of the whole frame)."""
    T_bo = f.T_base_optical
    cam = T_bo[:3, 3]
    c0, t0 = time.process_time(), time.perf_counter()
    pts = f.points[est.precut(f.points, target, T_bo)]
    pts = gf(pts, opening)
    t1 = time.perf_counter()
    res = est.estimate(pts, target, T_bo, cam, occluders=gf.occluders(opening),
                       viewpoints=[cam, cam + 0.05 * T_bo[:3, 0]], intrinsics=intrinsics, precut_done=True)
    t2, c2 = time.perf_counter(), time.process_time()
    return res, 1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (c2 - c0), 1e3 * (t2 - t0)


def _judge(res, holes: np.ndarray, hole: int) -> tuple[bool, float, float]:
    """(wrong hole, position error [mm], normal error [deg]) of a found estimate against the truth."""
    d = np.linalg.norm(holes[:, :3, 3] - res.position, axis=1)
    nerr = math.degrees(math.acos(min(1.0, abs(float(res.normal @ holes[hole][:3, 2])))))
    return int(np.argmin(d)) != hole, 1e3 * float(d[hole]), nerr


def _figures(rows: list) -> dict:
    """Figures of frames (found, wrong, err_mm, reason, ms, camera distance, angle)."""
    found = [r[0] for r in rows]
    errs = [r[2] for r in rows if r[0]]
    reasons: dict = {}
    for r in rows:
        if not r[0]:
            reasons[r[3]] = reasons.get(r[3], 0) + 1
    ok = [r for r in rows if r[0]]
    return {"frames": len(rows), "found_rate": float(np.mean(found)) if rows else float("nan"),
            "wrong_hole_rate": float(np.mean([r[1] for r in ok])) if ok else 0.0,
            "err_mm_p50": _pct(errs, 50), "err_mm_p95": _pct(errs, 95), "err_mm_max": _pct(errs, 100),
            "ms_p50": _pct([r[4] for r in rows], 50),
            "camera_distance_m": [_pct([r[5] for r in rows], 0), _pct([r[5] for r in rows], 100)],
            "camera_angle_deg": [_pct([r[6] for r in rows], 0), _pct([r[6] for r in rows], 100)],
            "not_found_reasons": reasons}


def bench_hole(scenes: int = 20, seed: int = 0, views: int = 5, mode: str = "848x480", stride: int = 2,
               live: bool = True, max_turn_deg: float = 25.0) -> dict:
    """Hole estimation over `scenes` cells (cell seed = seed * 1000 + i: disk angle, sample heights), one approach
    each toward a random hole with `views` views from 0.45 to 0.25 m (see `scenes.draw_approach`), holding a
    sample; the D435 `mode` with the depth camera node's `stride`. The estimator runs as the node runs it:
    gripper filter, the occluders' shadows seen from both imagers, the image's footprint.

    Per frame: err_mm_p50/p95 (|estimated - true hole centre|), normal_err_deg_p95, found_rate, wrong_hole_rate
    (found, but nearer another hole than the true one), ms_p50/ms_p99 (estimator, wall time) and filter_ms_p50
    (the cut to the crop's bounding box and the gripper filter, wall time); cpu_ms_p50/p99/mean: the process's
    CPU time (process_time) for the whole frame (cut, filter, estimator: what a loaded machine inflates far less
    than wall time), frame_ms_p50/p99 its wall time; live_cpu_ms_*, live_frame_ms_* the same over the live
    viewpoints' frames; load_avg_1min: the machine's load when the run ended (wall figures on a loaded machine
    are not the algorithm's); fused_*: the same errors of the fused estimate after the approach's last view.
    approaches_redrawn:
    approaches drawn again because the truth said the hole was occluded or IK failed (not counted as frames).

    live (the master's viewpoints, not redrawn when the hole is hidden): per scene the disk stops up to
    max_turn_deg [deg] from the demonstration (the true hole that far from the taught target: 25 deg, 35 mm,
    keeps it the nearest hole; a turn of 30 deg makes two holes equally near) and the tool is put vertical above
    the target at each of LIVE_HEIGHTS for each of LIVE_CLASSES. ``viewpoints``: figures per class (all heights)
    and per class and height (found_rate, err, wrong_hole_rate, reasons, the camera's distance to the target and
    angle from its axis); ``live_fused``: the fused error per class of a descent through the heights (highest
    first).
    """
    _warm_up()
    rng = np.random.default_rng(seed)
    errs, nerrs, ms, fms, cpu, found, wrong, ferrs, fnerrs, reasons = [], [], [], [], [], [], [], [], [], {}
    wall: list = []
    live_rows: dict = {}
    live_fused: dict = {}
    live_cpu: list = []
    live_wall: list = []
    redrawn, skipped = 0, 0
    for i in range(scenes):
        cell = build_cell(seed=seed * 1000 + i)
        sv = SimViews(cell, mode=mode, stride=stride)
        try:
            name = cell.sample_body_names[0]
            gf = held_sample_filter(cell, name)  # as the hole_estimator node filters
            r_s = cell.params.tray.sample_diameter / 2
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
                res, f_ms, e_ms, c_ms, w_ms = _estimate(est, gf, f, ap.T_base_target, opening, sv.intrinsics)
                fms.append(f_ms)
                cpu.append(c_ms)
                wall.append(w_ms)
                ms.append(e_ms)
                found.append(res.found)
                if not res.found:
                    reasons[res.reason] = reasons.get(res.reason, 0) + 1
                    continue
                w, e, ne = _judge(res, holes, hole)
                wrong.append(w)
                errs.append(e)
                nerrs.append(ne)
                fus.update(res)
            if fus.views:
                ferrs.append(1e3 * float(np.linalg.norm(fus.position - holes[hole][:3, 3])))
                fnerrs.append(math.degrees(math.acos(min(1.0, abs(float(fus.normal @ holes[hole][:3, 2]))))))
            if live:
                _live_views(sv, est, gf, np.random.default_rng([seed, i, 17]), holes, opening, name, max_turn_deg,
                            live_rows, live_fused, live_cpu, live_wall)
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
        "cpu_ms_p50": _pct(cpu, 50), "cpu_ms_p99": _pct(cpu, 99), "cpu_ms_mean": _mean(cpu),
        "frame_ms_p50": _pct(wall, 50), "frame_ms_p99": _pct(wall, 99),
        **({"live_cpu_ms_p50": _pct(live_cpu, 50), "live_cpu_ms_p99": _pct(live_cpu, 99),
            "live_cpu_ms_mean": _mean(live_cpu), "live_frame_ms_p50": _pct(live_wall, 50),
            "live_frame_ms_p99": _pct(live_wall, 99)} if live else {}),
        "load_avg_1min": _load(),
        "fused_err_mm_p50": _pct(ferrs, 50), "fused_err_mm_p95": _pct(ferrs, 95), "fused_err_mm_max": _pct(ferrs, 100),
        "fused_normal_err_deg_p95": _pct(fnerrs, 95),
        "not_found_reasons": reasons, "approaches_redrawn": redrawn, "scenes_without_approach": skipped,
        **({"viewpoints": {c: {"all": _figures([r for (k, _), rows in live_rows.items() if k == c for r in rows]),
                               **{f"tcp_{hh:.3f}m": _figures(live_rows.get((c, hh), [])) for hh in LIVE_HEIGHTS}}
                           for c in LIVE_CLASSES},
            "live_fused": {c: {"fused_err_mm_p50": _pct(v, 50), "fused_err_mm_p95": _pct(v, 95),
                               "fused_err_mm_max": _pct(v, 100), "descents_found": int(np.isfinite(v).sum()),
                               "descents": len(v)} for c, v in live_fused.items()}} if live else {}),
    }


def _live_views(sv: SimViews, est: HoleEstimator, gf: GripperFilter, rng: np.random.Generator, holes: np.ndarray,
                opening: float, name: str, max_turn_deg: float, rows: dict, fused: dict, cpu: list,
                wall: list) -> None:
    """The master's viewpoints (`bench_hole`, live) of one scene, appended to rows[(class, height)] as
    (found, wrong, err_mm, reason, ms, camera distance, angle), the fused error of each descent to fused[class] and
    each frame's CPU ms (process time: cut, filter and estimator) to cpu and its wall ms to wall."""
    cell = sv.cell
    h = float(cell.sample_heights[0])
    hole = int(rng.integers(len(holes)))
    target = turned_target(cell, holes[hole], math.radians(rng.uniform(-max_turn_deg, max_turn_deg)),
                           rng.normal(0.0, 0.001, 2))
    T_ts = held_pose(rng, z_range=(0.027 - h / 2, 0.035 - h / 2))  # grasped near its top, for an insertion
    for cls, off in LIVE_CLASSES.items():
        yaw, q, fus = rng.uniform(-np.pi, np.pi), None, HoleFusion()
        for hh in sorted(LIVE_HEIGHTS, reverse=True):
            sol = tool_vertical_q(sv, target, hh, off, yaw, q)
            if sol is None:
                continue
            q = sol[0]
            f = sv.render(sv.scene_qpos(q, opening, held=(name, T_ts)), rng)
            res, _, e_ms, c_ms, w_ms = _estimate(est, gf, f, target, opening, sv.intrinsics)
            cpu.append(c_ms)
            wall.append(w_ms)
            w, e = (False, float("nan")) if not res.found else _judge(res, holes, hole)[:2]
            rows.setdefault((cls, hh), []).append((res.found, w, e, res.reason, e_ms, res.view_distance,
                                                   res.view_angle_deg))
            fus.update(res)
        fused.setdefault(cls, []).append(1e3 * float(np.linalg.norm(fus.position - holes[hole][:3, 3]))
                                         if fus.views else float("nan"))


def bench_track(scenes: int = 10, seed: int = 0, frames: int = 8, mode: str = "424x240", stride: int = 1) -> dict:
    """In-hand tracking over `scenes` cells: the tallest sample held with its bottom 27-35 mm below the TCP
    (grasped near its top, as for an insertion; the D435's Min-Z hides everything nearer, so the 848x480 mode,
    Min-Z 195 mm, sees no held sample at all and the default here is 424x240 at stride 1), a random tool pose
    over the table, `frames` frames while the sample slips slowly (0.1 mm and 0.1 deg per frame) in the grasp.

    pos_err_mm_p95, ang_err_deg_p95 (axis angle; the cylinder's symmetries are blind) over tracked frames;
    global_ms_p50 (frames that ran a global registration), icp_ms_p50 (ICP-only frames; wall clock) and
    cpu_global_ms_p50 / p99, cpu_icp_ms_p50 / p99 the same in this process's CPU time (every frame, the
    recovery frames too; on a loaded machine the better guide to the idle figure); lost_rate (frames
    without a pose); recovered_rate: started from a deliberately wrong pose (8 mm off, 20 deg tilted), the share
    of scenes tracked again within 1 mm and 2 deg after at most 2 frames.
    """
    _warm_up()
    rng = np.random.default_rng(seed)
    pe, ae, gms, ims, lost, rec, npts = [], [], [], [], [], [], []
    cg, ci = [], []  # CPU time [ms] of global / ICP-only frames (all frames, the recovery's too)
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
                t0, c0 = time.perf_counter(), time.process_time()
                r = tr.update(f.points, opening)
                dt = 1e3 * (time.perf_counter() - t0)
                (cg if r.reinitialised else ci).append(1e3 * (time.process_time() - c0))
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
        "cpu_global_ms_p50": _pct(cg, 50), "cpu_global_ms_p99": _pct(cg, 99),
        "cpu_icp_ms_p50": _pct(ci, 50), "cpu_icp_ms_p99": _pct(ci, 99),
        "lost_rate": float(np.mean(lost)) if lost else float("nan"),
        "recovered_rate": float(np.mean(rec)) if rec else float("nan"),
        "object_points_p50": _pct(npts, 50),
    }
