"""Benchmarks of the demonstration package (DESIGN: `bench_<what>(...) -> dict`, JSON figures, print nothing).

`bench_fusion`: fingertip accuracy of IMU-only vs fused (Eq. 1-3) hands against the emulator's true hand, the
IMU-only drift, and the fusion's per-frame solve time. `bench_teach`: teaching time, user path length and direct
replay success per teaching method over synthetic subjects.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .fusion import FusionIK, FusionParams
from .glove import GloveEmulator, GloveParams, HandMotion
from .hand_model import shared_model


def session_motion(seconds: float, seed: int, rate: float = 240.0) -> HandMotion:
    """A glove session of ``seconds``: the hand wanders in front of the operator (slow sums of sines, ~0.1 m/s,
    with small wrist rotations) and pinches about every 4 s."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate)) + 1
    t = np.arange(n) / rate
    T = np.repeat(np.eye(4)[None], n, axis=0)
    p = np.zeros((n, 3))
    rv = np.zeros((n, 3))
    for k in range(3):
        for f, a in ((0.05, 0.08), (0.13, 0.04), (0.31, 0.015)):
            p[:, k] += a * np.sin(2 * np.pi * f * rng.uniform(0.8, 1.2) * t + rng.uniform(0, 2 * np.pi))
            rv[:, k] += a * 2.0 * np.sin(2 * np.pi * f * rng.uniform(0.8, 1.2) * t + rng.uniform(0, 2 * np.pi))
    T[:, :3, 3] = p + np.array([0.05, -0.05, 0.02])
    T[:, :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    ph = np.cumsum(2 * np.pi / 4.0 * rng.uniform(0.7, 1.3, n) / rate)
    pinch = 0.5 - 0.5 * np.cos(ph)
    return HandMotion.from_hand_poses(t, T, pinch, seed=seed)


def bench_fusion(seconds: float = 120.0, seed: int = 0) -> dict:
    """Replay a ``seconds`` glove session (`session_motion`, seed ``seed``) through `FusionIK` frame by frame.

    Fingertip error [mm] = |estimated - true| sensor position (transmitter frame) over all valid Liberty frames
    and five fingers. IMU-only: the Cobra's joint angles through the same model from the measured hand pose (the
    glove alone has no absolute reference, so both estimates get the Liberty wrist sensor). Returns
    tip_err_mm_imu_only_p95 / _p50, tip_err_mm_fused_p95 / _p50, drift_mm_imu_only_end and drift_mm_fused_end
    (mean error over the last second), imu_only_over_10mm_s (first time the 1 s mean IMU-only error passes 10 mm,
    or None), ik_ms_p50 / ik_ms_p99 (wall time of `FingerIK.solve`, all five fingers, per frame) and
    frame_ms_p50 / frame_ms_p99 (the whole `on_liberty` handler), frames, bridged_frames."""
    motion = session_motion(seconds, seed)
    emu = GloveEmulator(motion, GloveParams(), seed=seed + 1)
    m = shared_model()
    fus = FusionIK(FusionParams(), m)
    ik_solve = fus.ik.solve
    ik_times = []

    def timed(*a, **k):
        t0 = time.perf_counter()
        out = ik_solve(*a, **k)
        ik_times.append(time.perf_counter() - t0)
        return out

    fus.ik.solve = timed
    frame_times, err_f, err_i, tt = [], [], [], []
    q_imu_tips = fus.ik.tips
    for stream, msg in emu.frames():
        if stream == "imu":
            fus.on_imu(msg)
            continue
        t0 = time.perf_counter()
        out = fus.on_liberty(msg)
        frame_times.append(time.perf_counter() - t0)
        if out is None:
            continue
        i = int(round((msg.header.stamp_ns - emu.t0_ns) * 1e-9 * emu.params.tracker_rate))
        valid = np.asarray(msg.valid)[1:] != 0
        true = emu.true_tips(i)[:, :3, 3]
        fused = out[1][1].positions
        p_imu, _ = q_imu_tips(fus.q_imu[7:])
        imu = p_imu @ fus.T_tx_hand[:3, :3].T + fus.T_tx_hand[:3, 3]
        err_f.append(np.where(valid, np.linalg.norm(fused - true, axis=1), np.nan))
        err_i.append(np.linalg.norm(imu - true, axis=1))
        tt.append(motion.t[i])
    err_f, err_i, tt = np.array(err_f) * 1e3, np.array(err_i) * 1e3, np.array(tt)
    last = tt >= tt[-1] - 1.0
    win = np.convolve(np.nanmean(err_i, axis=1), np.ones(240) / 240, mode="valid")
    over = np.nonzero(win > 10.0)[0]
    ik = np.array(ik_times) * 1e3
    fr = np.array(frame_times) * 1e3
    return {
        "seconds": float(seconds), "seed": int(seed), "frames": int(len(tt)),
        "tip_err_mm_imu_only_p50": float(np.nanpercentile(err_i, 50)),
        "tip_err_mm_imu_only_p95": float(np.nanpercentile(err_i, 95)),
        "tip_err_mm_fused_p50": float(np.nanpercentile(err_f, 50)),
        "tip_err_mm_fused_p95": float(np.nanpercentile(err_f, 95)),
        "drift_mm_imu_only_end": float(np.nanmean(err_i[last])),
        "drift_mm_fused_end": float(np.nanmean(err_f[last])),
        "imu_only_over_10mm_s": float(tt[over[0] + 239]) if len(over) else None,
        "ik_ms_p50": float(np.percentile(ik, 50)), "ik_ms_p99": float(np.percentile(ik, 99)),
        "frame_ms_p50": float(np.percentile(fr, 50)), "frame_ms_p99": float(np.percentile(fr, 99)),
        "bridged_frames": int(fus.bridged_frames),
    }


def summarize_teach(rows: list) -> dict:
    """Per-method figures from `bench_teach`'s per-subject rows (teach_time_s [s], user_len_m [m], in_hole,
    replay_in_hole): means over the successful demonstrations (all of them if none succeeded), std, the same over
    all, the success rates (``success_rate``: direct replays that put the sample in the hole over all the
    demonstrations), the demonstrations the robot stopped in, and the wall time a demonstration took."""
    ok = [r for r in rows if r["in_hole"]]
    use = ok or rows
    rep = [r["replay_in_hole"] for r in ok if "replay_in_hole" in r]
    tt = np.array([r["teach_time_s"] for r in use])
    out = {"teach_time_s": float(tt.mean()), "teach_time_s_std": float(tt.std()),
           "user_len_m": float(np.mean([r["user_len_m"] for r in use])),
           "teach_time_s_all": float(np.mean([r["teach_time_s"] for r in rows])),
           "user_len_m_all": float(np.mean([r["user_len_m"] for r in rows])),
           "demo_success_rate": len(ok) / len(rows),
           "replay_success_rate": (float(np.mean(rep)) if rep else None),
           # direct replay over every demonstration (a demonstration that failed is a failed replay)
           "success_rate": (float(np.sum(rep)) / len(rows)) if any("replay_in_hole" in r for r in rows) else None,
           "stopped_demos": int(sum(bool(r.get("reason")) for r in rows)), "n": len(rows)}
    if all("wall_s" in r and "cpu_s" in r for r in rows):
        out["teach_wall_s_mean"] = float(np.mean([r["wall_s"] for r in rows]))
        out["teach_wall_s_max"] = float(np.max([r["wall_s"] for r in rows]))
        out["teach_cpu_s_mean"] = float(np.mean([r["cpu_s"] for r in rows]))
    return out


def bench_teach(subjects: int = 5, seed: int = 0, methods: tuple = ("kinesthetic", "teleoperation", "pendant"),
                replay_demos: bool = True, cell_seed: int = 0) -> dict:
    """Each of ``subjects`` synthetic subjects (`operator.SUBJECTS`, cycled with new seeds beyond five) teaches
    the task with each method on the sim (`teaching.teach_once`, the default cell,
    seed ``cell_seed``); successful demonstrations (the sample ended in the hole) are replayed directly
    (`teaching.replay`, the sample placed anew within the tray's tolerance).

    Per method (`summarize_teach`): teach_time_s and user_len_m over the successful demonstrations (as Table I
    counts only those), their _all versions over every one, demo_success_rate, replay_success_rate (over the
    successful demonstrations; None if none), success_rate (over all), n, teach_wall_s_mean / _max,
    teach_cpu_s_mean; plus
    per_subject rows (with sim_s, wall_s, cpu_s, replay_wall_s), the wall time (wall_s), this process's CPU time
    (cpu_s) and the 1-min load average at
    the start and the end (load_1min) with the CPU count."""
    from sim.cell import build_cell

    from .operator import SUBJECTS
    from .teaching import replay, teach_once

    if isinstance(methods, str):  # from the command line: --methods kinesthetic,pendant
        methods = tuple(m.strip() for m in methods.split(",") if m.strip())
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    load0 = os.getloadavg()[0]
    cell = build_cell(seed=cell_seed)
    out: dict = {"subjects": int(subjects), "seed": int(seed), "methods": {}, "per_subject": []}
    for method in methods:
        rows = []
        for k in range(subjects):
            sj = SUBJECTS[k % len(SUBJECTS)]
            s = seed * 1000 + k
            t0, c0 = time.perf_counter(), time.process_time()
            r = teach_once(cell, method, sj, seed=s)
            row = {"method": method, "subject": sj.name, "seed": s, "teach_time_s": r.demo.teach_time_s,
                   "user_len_m": r.demo.object_path_length, "in_hole": r.in_hole, "reason": r.reason,
                   "sim_s": r.sim_time_s, "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
            if replay_demos and r.in_hole:
                t1 = time.perf_counter()
                rp = replay(cell, r.demo, seed=s + 1)
                row["replay_in_hole"] = rp["in_hole"]
                row["replay_reason"] = rp["reason"]
                row["replay_wall_s"] = time.perf_counter() - t1
            rows.append(row)
        out["methods"][method] = summarize_teach(rows)
        out["per_subject"] += rows
    out["wall_s"] = time.perf_counter() - t_wall
    out["cpu_s"] = time.process_time() - t_cpu  # this process's CPU time: what the wall time is on an idle core
    out["load_1min"] = [float(load0), float(os.getloadavg()[0])]  # the machine's load at the start and the end
    out["cpus"] = os.cpu_count()
    return out
