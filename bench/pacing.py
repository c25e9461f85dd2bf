"""``pbd bench pace``: the cell pipeline paced, on an idle machine and with every core busy, and what pacing costs.

Each run launches ``pipelines/cell.yaml`` (sim_robot paced by depth_camera, recorder, no rerun) for ``seconds`` of
wall time after every node is alive, then reads the recording: rates in sim time from the stamps, gaps from the
sequence numbers. Wall time is read here only to report figures.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CELL = Path(__file__).resolve().parents[1] / "pipelines" / "cell.yaml"


class CpuBurners:
    """``n`` busy-looping processes (default: one per core) for as long as the ``with`` block runs: a loaded
    machine, started and stopped by whoever needs it (each ended by its own pid)."""

    def __init__(self, n: int | None = None):
        self.n = n or os.cpu_count() or 2
        self.procs: list[subprocess.Popen] = []

    def __enter__(self):
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True:\n    pass\n"], stdin=subprocess.DEVNULL,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                      for _ in range(self.n)]
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait(10)


def _hz(stamps: list[int]) -> float:
    span = (stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else 0.0
    return (len(stamps) - 1) / span if span > 0 else 0.0


def run_cell(seconds: float, paced: bool = True, sets: list[str] | None = None) -> dict:
    """One run of the cell pipeline for ``seconds`` of wall time once alive: depth_hz_sim, joint_states_hz_sim,
    rtf (the sim's sim time over wall time), paced_dropped (states the camera dropped, plus times the sim stopped
    waiting for it), gaps (missing sequence numbers on any recorded stream), frames, wall_s."""
    from pbd import pipeline as pl
    from pbd.launcher import Launcher
    from pbd.mcap_io import read_messages

    p = pl.load(str(CELL), overrides=sets)
    if not paced:
        p.pacing = None
    with tempfile.TemporaryDirectory(prefix="pbd-bench-pace-") as tmp:
        la = Launcher(p, record_dir=str(Path(tmp) / "run"), switches={"rerun": None}, quiet=True)
        try:
            la.start()
            if not la.wait_alive():
                raise RuntimeError("the cell pipeline did not come alive")
            t0 = time.monotonic()
            la.run(seconds)
            wall = time.monotonic() - t0
        finally:
            if la.router is not None:
                la.stop()
        figs = la.run_figures()
        stamps: dict[str, list[int]] = {}
        seqs: dict[str, list[int]] = {}
        for m in read_messages(Path(tmp) / "run" / "run.mcap"):
            stamps.setdefault(m.key, []).append(m.publish_time_ns)
            seqs.setdefault(m.key, []).append(m.seq)
    gaps = sum(int(np.sum(np.maximum(np.diff(s) - 1, 0))) for s in seqs.values() if len(s) > 1)
    cam = figs["rates"].get("depth_camera", {}).get("streams", {}).get("in:state", {})
    sim = figs["rates"].get("sim_robot", {})
    depth = stamps.get("pbd/cell/depth_camera/depth", [])
    return {
        "depth_hz_sim": round(_hz(depth), 3),
        "joint_states_hz_sim": round(_hz(stamps.get("pbd/cell/sim_robot/joint_states", [])), 3),
        "rtf": sim.get("rtf", 0.0),
        "paced_dropped": int(cam.get("dropped", 0)) + (figs["run"]["notes"].count("dropped") if paced else 0),
        "gaps": gaps,
        "frames": len(depth),
        "wall_s": round(wall, 3),
        "degraded": figs["run"]["degraded"],
    }


def bench_pace(seconds: float = 10.0) -> dict:
    """``pbd bench pace --seconds S``: the paced cell idle and with a CPU burner per core, the unpaced cell idle,
    and ``pacing_cost`` = 1 - rtf(paced, idle) / rtf(unpaced, idle) (0: pacing costs nothing when the machine
    keeps up; ``machine_keeps_up`` says whether it did: the unpaced camera reached 95 % of its 30 Hz). Each run's figures are those of :func:`run_cell`; ``cpus`` and ``load_before`` (1-minute load
    average when the bench started) say what machine and load the figures were taken under."""
    out = {"cpus": os.cpu_count(), "load_before": round(os.getloadavg()[0], 2), "seconds": seconds}
    out["paced_idle"] = run_cell(seconds, paced=True)
    out["unpaced_idle"] = run_cell(seconds, paced=False)
    with CpuBurners():
        out["paced_busy"] = run_cell(seconds, paced=True)
    a, b = out["paced_idle"]["rtf"], out["unpaced_idle"]["rtf"]
    out["pacing_cost"] = round(1.0 - a / b, 4) if b > 0 else None
    # pacing_cost is the price of pacing only where the unpaced camera keeps its 30 Hz of sim time; below that
    # it is the slowdown the machine forces (unpaced, those frames are dropped instead)
    out["machine_keeps_up"] = bool(out["unpaced_idle"]["depth_hz_sim"] >= 0.95 * 30.0)
    return out
