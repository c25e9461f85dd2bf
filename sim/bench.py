"""Benchmarks of the simulated cell: real-time factor of the full cell and the collision checker's cost.

Run ``python -m sim.bench`` (prints a JSON dict). Wall time is read here only to report figures (DESIGN.md rule 4).
"""

from __future__ import annotations

import json
import time

import mujoco
import numpy as np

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


def bench_sim(duration_s: float = 5.0, seed: int = 0, n_collision_checks: int = 500) -> dict:
    """Step the full cell (no camera) for ``duration_s`` [s] of sim time while the robot executes a trajectory.

    Returns ``rtf`` (sim time / wall time of `SimRobot.step`), ``step_us`` (mean wall time per MuJoCo step incl.
    the robot logic), ``mj_step_us`` (bare ``mj_step`` of the same scene), ``step_over_mj_step`` (their ratio, the
    robot logic's overhead independent of the machine's speed), ``collision_check_us`` (mean wall time
    of `CollisionModel.in_collision` over random configurations), ``collision_batch_us`` (per configuration in
    `in_collision_batch`) and ``collision_fraction`` (share of those configurations in collision).
    """
    cell = build_cell(CellParams(), seed=seed)
    robot = SimRobot(cell, seed=seed)
    ts, P = _bench_trajectory(robot, duration_s)
    robot.set_trajectory(ts, P)
    n = int(round(duration_s / robot.dt))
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
        "rtf": float(duration_s / wall),
        "step_us": float(wall / n * 1e6),
        "mj_step_us": float(bare * 1e6),
        "step_over_mj_step": float((wall / n) / bare),
        "collision_check_us": float(single * 1e6),
        "collision_batch_us": float(batch * 1e6),
        "collision_fraction": float(np.mean(hits)),
        "warnings": robot.warnings(),
        "status": robot.status().mode,
    }


if __name__ == "__main__":
    print(json.dumps(bench_sim(), indent=2))


def bench_cell_camera(seconds: float = 2.0, seed: int = 0) -> dict:
    """The depth camera in the full cell, as the node runs it: pose the scene from the sim's qpos while the arm
    moves, render, apply the D435 model, make the stride-2 point cloud. Frames per second per mode (one thread),
    and noise_points_over_render_<mode>_cell: median (D435 model + point cloud) time over median render time."""
    from sim.camera import D435Params, DepthRenderer, depth_to_points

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
