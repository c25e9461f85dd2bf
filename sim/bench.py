"""Benchmarks of the simulated cell: real-time factor of the full cell, the collision checker's cost, the D435
model's throughput and noise (alone and in the cell).

Run ``python -m sim.bench`` (prints a JSON dict). Wall time is read here only to report figures (DESIGN.md rule 4).
"""

from __future__ import annotations

import json
import math
import time

import mujoco
import numpy as np

from sim.camera import D435Params, DepthRenderer, calibration_scene_xml, depth_to_points
from sim.cell import CellParams, build_cell
from sim.collision import CollisionModel
from sim.robot import SimRobot


def _bench_trajectory(robot: SimRobot, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth out-and-back joint trajectory of ``duration_s`` [s] from the current reference, within limits."""
    q0 = robot.reference()[0]
    amp = np.array([0.6, -0.3, 0.4, 0.5, -0.5, 1.0])
    ts = np.linspace(0.0, duration_s, max(3, int(duration_s * 20) + 1))
    s = ts / duration_s
    P = q0 + np.outer(np.sin(np.pi * s) ** 2, amp)
    return ts, P


def bench_sim(seconds: float = 5.0, seed: int = 0, n_collision_checks: int = 500) -> dict:
    """Step the full cell (no camera) for ``seconds`` [s] of sim time while the robot executes a trajectory.

    Returns ``rtf`` (sim time / wall time of `SimRobot.step`), ``step_us`` (mean wall time per MuJoCo step incl.
    the robot logic), ``mj_step_us`` (bare ``mj_step`` of the same scene), ``step_over_mj_step`` (their ratio, the
    robot logic's overhead independent of the machine's speed), ``collision_check_us`` (mean wall time
    of `CollisionModel.in_collision` over random configurations), ``collision_batch_us`` (per configuration in
    `in_collision_batch`) and ``collision_fraction`` (share of those configurations in collision).
    """
    cell = build_cell(CellParams(), seed=seed)
    robot = SimRobot(cell, seed=seed)
    ts, P = _bench_trajectory(robot, seconds)
    robot.set_trajectory(ts, P)
    n = int(round(seconds / robot.dt))
    t0 = time.perf_counter()
    robot.step(n)
    wall = time.perf_counter() - t0
    m = cell.model()
    d = mujoco.MjData(m)
    cell.reset_data(m, d)
    t0 = time.perf_counter()
    for _ in range(min(n, 2000)):
        mujoco.mj_step(m, d)
    bare = (time.perf_counter() - t0) / min(n, 2000)
    cm = CollisionModel(cell)
    rng = np.random.default_rng(seed)
    Q = rng.uniform(cell.joint_position_lower, cell.joint_position_upper, size=(n_collision_checks, 6))
    t0 = time.perf_counter()
    hits = [cm.in_collision(q) for q in Q]
    single = (time.perf_counter() - t0) / len(Q)
    t0 = time.perf_counter()
    cm.in_collision_batch(Q)
    batch = (time.perf_counter() - t0) / len(Q)
    return {
        "rtf": float(seconds / wall),
        "step_us": float(wall / n * 1e6),
        "mj_step_us": float(bare * 1e6),
        "step_over_mj_step": float((wall / n) / bare),
        "collision_check_us": float(single * 1e6),
        "collision_batch_us": float(batch * 1e6),
        "collision_fraction": float(np.mean(hits)),
        "warnings": robot.warnings(),
        "status": robot.status().mode,
    }


def _plane_rmse_mm(r: DepthRenderer, distance_m: float, rng: np.random.Generator, frames: int) -> float:
    """RMSE [mm] of D435 depth vs true depth over the valid pixels of a fronto-parallel wall at distance_m."""
    r.set_qpos(np.array([distance_m, distance_m + 1.0]))
    true = r.render_true_depth()
    sq, n = 0.0, 0
    for _ in range(frames):
        d = r.render(rng)
        valid = d != 0
        err = d[valid] * r.params.depth_unit_m - true[valid].astype(np.float64)
        sq += float(np.dot(err, err))
        n += err.size
    return 1e3 * math.sqrt(sq / n)


def bench_camera(seconds: float = 3.0, seed: int = 0, params: D435Params = D435Params()) -> dict:
    """Throughput and noise of the camera model on one thread (wall time is only measured here, never used).

    fps_<mode>: full frames per second (render + D435 model + point cloud at stride 1) of the calibration scene
    with a box 0.5 m in front of a wall at 1.0 m, each mode timed for about seconds/2. ms_render_<mode>,
    ms_noise_model_<mode>, ms_points_<mode>: the per-stage mean times [ms] of a frame.
    noise_points_over_render_<mode>: median over frames of (D435 model + point cloud) time over the median render
    time of the same frames, the machine-independent figure (target <= 1). depth_rmse_mm_at_<z>m: measured RMSE
    [mm] of the 848x480 depth against the true depth of a wall at z; model_sigma_mm_at_<z>m: the datasheet
    formula's sigma at z.
    """
    rng = np.random.default_rng(seed)
    model = mujoco.MjModel.from_xml_string(calibration_scene_xml(params))
    out: dict = {}
    for mode in ("848x480", "424x240"):
        with DepthRenderer(model, "d435", mode, params) as r:
            r.set_qpos(np.array([1.0, 0.5]))
            for _ in range(3):  # warm-up
                depth_to_points(r.render(rng), r.intrinsics)
            times = []  # (render, model, points) [s] per frame
            t_end = time.perf_counter() + 0.5 * seconds
            while True:
                t0 = time.perf_counter()
                true = r._render_into(r._depth)
                t1 = time.perf_counter()
                d = r._noise(true, rng, out=r._out)
                t2 = time.perf_counter()
                depth_to_points(d, r.intrinsics)
                t3 = time.perf_counter()
                times.append((t1 - t0, t2 - t1, t3 - t2))
                if t3 >= t_end:
                    break
            t = np.array(times)
            out[f"fps_{mode}"] = len(t) / float(t.sum())
            out[f"ms_render_{mode}"], out[f"ms_noise_model_{mode}"], out[f"ms_points_{mode}"] = (
                float(x) for x in 1e3 * t.mean(axis=0))
            out[f"noise_points_over_render_{mode}"] = float(np.median(t[:, 1] + t[:, 2]) / np.median(t[:, 0]))
    out["noise_points_over_render"] = out["noise_points_over_render_848x480"]  # the headline figure
    with DepthRenderer(model, "d435", "848x480", params) as r:
        for z in (0.3, 1.0):
            out[f"depth_rmse_mm_at_{z}m"] = _plane_rmse_mm(r, z, rng, frames=3)
            out[f"model_sigma_mm_at_{z}m"] = 1e3 * float(params.sigma_z_m(z, "848x480"))
    return out


def bench_camera_all(seconds: float = 3.0) -> dict:
    """``pbd bench camera``: :func:`bench_camera` and :func:`bench_cell_camera` in one dict."""
    out = bench_camera(seconds)
    out.update(bench_cell_camera(min(seconds, 2.0)))
    return out


def bench_cell_camera(seconds: float = 2.0, seed: int = 0) -> dict:
    """The depth camera in the full cell, as the node runs it: pose the scene from the sim's qpos while the arm
    moves, render, apply the D435 model, make the stride-2 point cloud. Frames per second per mode (one thread),
    and noise_points_over_render_<mode>_cell: median (D435 model + point cloud) time over median render time."""
    cell = build_cell(CellParams(), seed=seed)
    robot = SimRobot(cell, seed=seed)
    ts, P = _bench_trajectory(robot, 4.0)
    robot.set_trajectory(ts, P)
    qs = []
    for _ in range(120):
        robot.step(16)
        qs.append(robot.state().qpos)
    out = {}
    cam = D435Params()
    for mode in ("848x480", "424x240"):
        r = DepthRenderer(cell.model(), cell.camera_name, mode=mode, params=cam)
        intr = cam.intrinsics(mode)
        rng = np.random.default_rng(seed)
        n, t0 = 0, time.perf_counter()
        stages = []  # (render, model + points) [s] per frame
        while time.perf_counter() - t0 < seconds:
            r.set_qpos(qs[n % len(qs)])
            ta = time.perf_counter()
            true = r._render_into(r._depth)
            tb = time.perf_counter()
            depth = r._noise(true, rng, out=r._out)
            depth_to_points(depth, intr, stride=2)
            stages.append((tb - ta, time.perf_counter() - tb))
            n += 1
        out[f"fps_{mode}_cell"] = n / (time.perf_counter() - t0)
        s = np.array(stages)
        out[f"noise_points_over_render_{mode}_cell"] = float(np.median(s[:, 1]) / np.median(s[:, 0]))
        out[f"valid_fraction_{mode}_cell"] = float((depth > 0).mean())
        r.close()
    return out


if __name__ == "__main__":
    print(json.dumps(bench_sim(), indent=2))
