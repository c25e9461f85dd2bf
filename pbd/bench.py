"""``pbd bench ...``: benchmarks that print JSON figures (never timed asserts).

``bus``: one-way latency (p50/p99, us) and throughput (msgs/s, MB/s) for 256 B
and 1 MiB payloads through the launcher's router on loopback, for pbd nodes
(the publish path of the node runtime in this process -> a pbd node process)
and for raw zenoh-python publishers/subscribers in the same run; plus the
recorder's sustained MCAP write rate. Latency is measured with the system-wide
CLOCK_REALTIME, shared by processes on one host. Throughput rounds alternate
pbd and raw and are compared pairwise; ``pbd_vs_raw_throughput`` is the median
of the pairs. Every process here, raw ones included, opens its sessions through
``pbd.bus`` and so runs with the same allocator set-up (``bus.tune_malloc``;
``PBD_MALLOC_TUNE=0`` measures glibc's defaults).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

import schemas
from schemas import Bytes, Header, Log

from . import bus
from .contract import Input, Logic, NodeSpec, Output
from .engine import NodeRunner


# ---------------------------------------------------------------- pbd sink node

class _Sink(Logic):
    """Collects one-way latencies (frame_id "lat") and arrival times (frame_id
    "thr"); on frame_id "end" publishes the figures as JSON in a Log."""

    def __init__(self, params):
        super().__init__(params)
        self.reset()

    def reset(self):
        self.lat, self.t_first, self.t_last, self.n, self.nbytes = [], None, None, 0, 0

    def on_data(self, msg):
        now = time.time_ns()  # benchmark only: wall clock is the measurement
        kind = msg.header.frame_id
        if kind == "lat":
            self.lat.append((now - msg.sent_wall_ns) / 1e3)
        elif kind == "thr":
            self.t_first = self.t_first or now
            self.t_last = now
            self.n += 1
            self.nbytes += len(msg.data)
        elif kind == "end":
            out = _figures(self.lat, self.n, self.nbytes, self.t_first, self.t_last)
            self.reset()
            return [("result", Log(header=Header(stamp_ns=msg.header.stamp_ns), node="bench_sink", text=json.dumps(out)))]


SINK = NodeSpec(
    name="bench_sink", logic=_Sink,
    inputs={"data": Input(Bytes, source="bench_source/data", policy="all")},
    outputs={"result": Output(Log)},
)
SOURCE = NodeSpec(name="bench_source", logic=Logic, outputs={"data": Output(Bytes, express=False)})


def _figures(lat, n, nbytes, t_first, t_last):
    out = {}
    if lat:
        a = np.asarray(lat)
        out["p50_us"] = round(float(np.percentile(a, 50)), 1)
        out["p99_us"] = round(float(np.percentile(a, 99)), 1)
    if n > 1 and t_last > t_first:
        dt = (t_last - t_first) / 1e9
        out["msgs_per_s"] = round((n - 1) / dt, 1)
        out["mb_per_s"] = round(nbytes * (n - 1) / n / dt / 1e6, 1)
        out["received"] = n
    return out


# ---------------------------------------------------------------- raw zenoh sink process

_RAW_SINK = r"""
import sys, time, json, threading, zenoh
sys.path.insert(0, sys.argv[2])
from pbd import bus
s = bus.open_client(sys.argv[1])
lat, st = [], {"n": 0, "b": 0, "t0": None, "t1": None}
done = threading.Event()
pub = s.declare_publisher("bench/raw/result")
def cb(sample):
    now = time.time_ns()
    p = sample.payload.to_bytes()
    kind, sent = p[0], int.from_bytes(p[1:9], "little")
    if kind == 1:
        lat.append((now - sent) / 1e3)
    elif kind == 2:
        st["t0"] = st["t0"] or now; st["t1"] = now; st["n"] += 1; st["b"] += len(p)
    elif kind == 3:
        from pbd.bench import _figures
        pub.put(json.dumps(_figures(lat, st["n"], st["b"], st["t0"], st["t1"])))
        lat.clear(); st.update(n=0, b=0, t0=None, t1=None)
    elif kind == 4:
        done.set()
sub = s.declare_subscriber("bench/raw/data", cb)
tok = s.liveliness().declare_token("bench/raw/alive")
done.wait(120)
tok.undeclare(); sub.undeclare(); pub.undeclare(); s.close()
"""


class _Waiter:
    def __init__(self):
        self.cv = threading.Condition()
        self.items = []

    def put(self, x):
        with self.cv:
            self.items.append(x)
            self.cv.notify_all()

    def get(self, timeout=30.0):
        with self.cv:
            if not self.cv.wait_for(lambda: self.items, timeout):
                raise TimeoutError("benchmark sink did not answer")
            return self.items.pop(0)


def _wait_token(session, key, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(session.liveliness().get(key, timeout=1.0)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no liveliness token {key}")


LAT_ROUNDS = 3  # latency rounds per payload size (the latency messages are split over them)
THR_ROUNDS = 7  # throughput rounds per payload size, each pbd then raw


def _median_round(rounds: list[dict]) -> dict:
    """Per figure, the median over the rounds that have it (latency percentiles and throughput alike)."""
    keys = set().union(*rounds)
    return {k: round(float(np.median([r[k] for r in rounds if k in r])), 1) for k in sorted(keys)}


def _schedule(size):
    """(latency messages, latency rate Hz, throughput messages) for a payload size."""
    return (2000, 1000.0, 50000) if size <= 4096 else (200, 50.0, 300)


def bench_bus(seconds: float = 3.0) -> dict:
    from .pipeline import repo_root

    router = bus.Router()
    env = dict(os.environ, PBD_ROUTER=router.endpoint, PYTHONPATH=repo_root())
    procs = []
    res = {"router": "in-process, 127.0.0.1 loopback",
           "codec": "compiled" if schemas.core.ccodec_in_use() else "python"}  # schemas/_ccodec.c or Python alone
    try:
        # --- pbd: the runtime's publish path here, a pbd node process as the sink
        env_node = dict(env, PBD_NODE_CONFIG=json.dumps({"type": "pbd.bench:SINK", "name": "bench_sink",
                                                         "cell": "bench", "params": {}, "inputs": {}}))
        procs.append(subprocess.Popen([sys.executable, "-m", "pbd.engine"], env=env_node, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        procs.append(subprocess.Popen([sys.executable, "-c", _RAW_SINK, router.endpoint, repo_root()], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        src = NodeRunner(SOURCE, "bench_source", "bench", endpoint=router.endpoint)
        results = _Waiter()
        sub = src.session.declare_subscriber("pbd/bench/bench_sink/result",
                                             lambda s: results.put(schemas.decode(s.payload.to_bytes()).text))
        raw_results = _Waiter()
        raw_sub = src.session.declare_subscriber("bench/raw/result", lambda s: raw_results.put(s.payload.to_bytes()))
        _wait_token(src.session, "pbd/bench/bench_sink/alive")
        _wait_token(src.session, "bench/raw/alive")
        import zenoh

        raw_pub = src.session.declare_publisher("bench/raw/data", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
        for size, label in ((256, "256B"), (1 << 20, "1MiB")):
            n_lat, hz, n_thr = _schedule(size)
            payload = os.urandom(size)
            rounds = {"pbd": [], "raw_zenoh": []}
            ratios = []

            def pbd_lat():
                for i in range(n_lat // LAT_ROUNDS):
                    src.publish("data", Bytes(header=Header(frame_id="lat"), data=payload, sent_wall_ns=time.time_ns()))
                    time.sleep(1.0 / hz)

            def pbd_thr():
                for i in range(n_thr):
                    src.publish("data", Bytes(header=Header(frame_id="thr"), data=payload, sent_wall_ns=0))

            def raw_lat():
                for i in range(n_lat // LAT_ROUNDS):
                    raw_pub.put(b"\x01" + time.time_ns().to_bytes(8, "little") + payload[9:])
                    time.sleep(1.0 / hz)

            def raw_thr():
                for i in range(n_thr):
                    raw_pub.put(b"\x02" + bytes(8) + payload[9:])

            def pbd_round(send):
                send()
                src.publish("data", Bytes(header=Header(frame_id="end")))
                return json.loads(results.get(60))

            def raw_round(send):
                send()
                raw_pub.put(b"\x03" + bytes(8))
                return json.loads(raw_results.get(60))

            # Latency and throughput rounds alternate pbd and raw, so both see the same machine; throughput is
            # compared pairwise (each pbd round with the raw round next to it), which cancels most of this
            # machine's drift. Figures are medians over the rounds; the ratio is the median of the pairs.
            for _ in range(LAT_ROUNDS):
                rounds["pbd"].append(pbd_round(pbd_lat))
                rounds["raw_zenoh"].append(raw_round(raw_lat))
            for _ in range(THR_ROUNDS):
                a, b = pbd_round(pbd_thr), raw_round(raw_thr)
                rounds["pbd"].append(a)
                rounds["raw_zenoh"].append(b)
                ratios.append(a.get("msgs_per_s", 0) / max(b.get("msgs_per_s", 1), 1e-9))
            figs = {k: _median_round(v) for k, v in rounds.items()}
            res[label] = {**figs, "pbd_vs_raw_throughput": round(float(np.median(ratios)), 3),
                          "pbd_vs_raw_throughput_rounds": [round(r, 3) for r in ratios]}
        raw_pub.put(b"\x04")
        sub.undeclare()
        raw_sub.undeclare()
        raw_pub.undeclare()
        src.shutdown()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
        router.close()
    from .recorder import bench_writer

    w = bench_writer(seconds=seconds)
    res["recorder_mb_per_s"] = w.get("recorder_mb_per_s")
    res["recorder"] = w
    return res


def bench_recorder_live(pipeline: str = "pipelines/cell.yaml", seconds: float = 10.0) -> dict:
    """Run a real pipeline (default: the simulated cell with its 30 Hz 848x480 depth camera) with the recorder
    and the rerun mirror, then read what the recorder wrote: per-stream counts and gaps, MB/s."""
    import tempfile

    from . import pipeline as pl
    from .launcher import Launcher
    from .mcap_io import info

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


def run(what: str, seconds: float = 3.0) -> dict:
    if what == "bus":
        return bench_bus(seconds)
    if what == "recorder":
        from .recorder import bench_writer

        out = bench_writer(seconds=seconds)
        out["live"] = bench_recorder_live(seconds=max(seconds, 5.0))
        return out
    if what == "sim":
        from sim.bench import bench_sim

        return bench_sim(seconds)
    if what == "camera":
        from sim.bench import bench_cell_camera
        from sim.camera import bench_camera

        out = bench_camera(seconds)
        out.update(bench_cell_camera(min(seconds, 2.0)))
        return out
    raise ValueError(what)
