"""Benchmarks of recording: the MCAP writer alone on the cell's target load, and a live cell run recorded.

``bench_writer`` chose the recorder's defaults (compression, chunk size); ``bench_recorder_live`` runs a real
pipeline (default: the simulated cell, its 30 Hz 848x480 depth camera) and reads back what the recorder wrote.
Wall time is read here only to report figures.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import schemas
from pbd.mcap_io import MiB, McapRunWriter
from pbd.recorder import DEFAULT_CHUNK_BYTES, DEFAULT_COMPRESSION
from schemas import Header


def synthetic_depth(rng: np.random.Generator, h: int = 480, w: int = 848, unit_m: float = 0.001) -> np.ndarray:
    """A depth frame (uint16 counts of ``unit_m``) with the statistics that matter for compression:
    a tilted table plane and a box (0.65 .. 1.4 m), D435-like noise sigma = 3.7e-3 * z^2 m, an
    invalid band on the left and 5 % invalid 8x8 patches."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    z = 0.8 + 0.6 * yy / h
    z[h // 3: 2 * h // 3, w // 4: w // 2] = 0.65 + 2e-4 * xx[h // 3: 2 * h // 3, w // 4: w // 2]
    z = z + 3.7e-3 * z * z * rng.standard_normal((h, w), dtype=np.float32)
    d = np.round(z / unit_m).astype(np.uint16)
    d[:, : w // 20] = 0
    holes = rng.random((h // 8 + 1, w // 8 + 1)) < 0.05
    d[np.repeat(np.repeat(holes, 8, 0), 8, 1)[:h, :w]] = 0
    return d


def _bench_payloads(rng, n_frames: int = 12):
    """Encoded messages of one 1/30 s period of the target load, ``n_frames`` distinct variants."""
    from schemas import DepthImage, JointState, PointCloud, TrackerFrame

    fx = 430.0
    periods = []
    for i in range(n_frames):
        d = synthetic_depth(rng)
        stamp = int(i * 1e9 / 30)
        v, u = np.nonzero(d)
        pick = rng.choice(len(v), 100_000, replace=False)
        z = d[v[pick], u[pick]].astype(np.float32) * 1e-3
        pts = np.stack([(u[pick] - 423.5) * z / fx, (v[pick] - 239.5) * z / fx, z], axis=1).astype(np.float32)
        small = []
        for j in range(17):  # joint_states at 500 Hz
            js = JointState(header=Header(stamp_ns=stamp + j * 2_000_000, seq=17 * i + j, frame_id="base"),
                            name=[f"joint{k}" for k in range(7)], position=rng.standard_normal(7),
                            velocity=rng.standard_normal(7), effort=rng.standard_normal(7))
            small.append(("pbd/bench/sim_robot/joint_states", js))
        for j in range(8):  # tracker at 240 Hz
            q = rng.standard_normal((6, 4))
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            tf = TrackerFrame(header=Header(stamp_ns=stamp + j * 4_166_667, seq=8 * i + j, frame_id="tx"),
                              sensor_names=[f"s{k}" for k in range(6)], positions=rng.standard_normal((6, 3)),
                              orientations=q)
            small.append(("pbd/bench/glove/liberty", tf))
        big = [("pbd/bench/depth_camera/depth", DepthImage(header=Header(stamp_ns=stamp, seq=i, frame_id="cam"), data=d)),
               ("pbd/bench/depth_camera/points", PointCloud(header=Header(stamp_ns=stamp, seq=i, frame_id="cam"), points=pts))]
        periods.append([(k, schemas.type_name(m), schemas.encode(m), m.header.stamp_ns) for k, m in big + small])
    return periods


def bench_writer(seconds: float = 3.0, compression: str = DEFAULT_COMPRESSION, chunk_size: int = DEFAULT_CHUNK_BYTES,
                 directory: str | os.PathLike | None = None, seed: int = 0) -> dict:
    """Sustained write rate of :class:`McapRunWriter` alone (no Zenoh) on the target load: per 1/30 s
    one 848x480 uint16 depth frame (814 KB, :func:`synthetic_depth`), one 100k-point float32 cloud
    (1.2 MB) back-projected from it, 17 JointState (500 Hz) and 8 TrackerFrame (240 Hz); 12 distinct
    frames cycled, so chunks never hold repeats. Writes for ``seconds`` (plus the final close) to
    a temporary folder (or ``directory``) with a flush every 0.5 s of simulated time as the node does.

    Returns ``recorder_mb_per_s`` (payload MB/s, 1 MB = 1e6 B), ``msgs_per_s``, ``required_mb_per_s``
    (the 30 Hz load), ``headroom`` (ratio of the two), ``file_ratio`` (file bytes / payload bytes),
    ``compression``, ``chunk_size``.
    """
    rng = np.random.default_rng(seed)
    periods = _bench_payloads(rng)
    period_bytes = sum(len(p) for _, _, p, _ in periods[0])
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        w = McapRunWriter(Path(tmp) / "run.mcap", {"pipeline": "bench"}, compression=compression, chunk_size=chunk_size)
        seq: dict[str, int] = {}
        n = nbytes = 0
        log_ns = 1_700_000_000_000_000_000
        i = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for key, tn, payload, stamp in periods[i % len(periods)]:
                s = seq[key] = seq.get(key, 0) + 1
                w.write(key, tn, payload, s, stamp, log_ns)
                n += 1
                nbytes += len(payload)
            log_ns += 33_333_333
            i += 1
            if i % 15 == 0:
                w.flush()
        w.close()
        dt = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in w.files)
    mbps = nbytes / dt / 1e6
    required = period_bytes * 30 / 1e6
    return {"recorder_mb_per_s": mbps, "msgs_per_s": n / dt, "required_mb_per_s": required,
            "headroom": mbps / required, "file_ratio": size / nbytes, "compression": compression,
            "chunk_size": chunk_size, "seconds": dt, "messages": n}


def bench_recorder_live(pipeline: str = "pipelines/cell.yaml", seconds: float = 10.0) -> dict:
    """Run a real pipeline (default: the simulated cell with its 30 Hz 848x480 depth camera) with the recorder
    and the rerun mirror, then read what the recorder wrote: per-stream counts and gaps, MB/s."""
    from pbd import pipeline as pl
    from pbd.launcher import Launcher
    from pbd.mcap_io import info

    p = pl.load(pipeline)
    with tempfile.TemporaryDirectory() as tmp:
        la = Launcher(p, record_dir=tmp, quiet=True)
        try:
            la.start()
            la.wait_alive()
            la.run(duration=seconds)
        finally:
            if la.router is not None:
                la.stop()
        with open(os.path.join(tmp, "summary.json")) as f:
            summary = json.load(f)
        d = info(os.path.join(tmp, "run.mcap"))  # every part of the run
        size = d["size_bytes"]
    rec = summary.get("recorder", {})
    streams = rec.get("streams", {})
    depth = {k: v for k, v in streams.items() if k.endswith("/depth")}
    return {
        "pipeline": pipeline, "seconds": seconds,
        "messages": d.get("message_count"),
        "gaps_total": sum(int(v.get("gaps", 0)) for v in streams.values()),
        "depth_frames": sum(int(v.get("count", 0)) for v in depth.values()),
        "depth_hz": round(sum(int(v.get("count", 0)) for v in depth.values()) / max(d.get("duration_s") or seconds, 1e-9), 1),
        "file_mb": round(size / 1e6, 1),
        "recorded_mb_per_s": round(size / 1e6 / max(d.get("duration_s") or seconds, 1e-9), 1),
    }


def bench_recorder(seconds: float = 3.0) -> dict:
    """``pbd bench recorder``: the writer alone, then a live cell run (``live``)."""
    out = bench_writer(seconds=seconds)
    out["live"] = bench_recorder_live(seconds=max(seconds, 5.0))
    return out


if __name__ == "__main__":  # python -m bench.recording: print the benchmark for each compression
    for comp in ("zstd", "lz4", "none"):
        for cs in (1 * MiB, 4 * MiB, 16 * MiB):
            r = bench_writer(3.0, comp, cs)
            print(f"{comp:5s} chunk {cs // MiB:2d} MiB: {r['recorder_mb_per_s']:7.1f} MB/s "
                  f"({r['msgs_per_s']:7.0f} msg/s, headroom x{r['headroom']:.1f}, file/payload {r['file_ratio']:.2f})")
