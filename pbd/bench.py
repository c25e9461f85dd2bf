"""``pbd bench ...``: benchmarks that print JSON figures (never timed asserts).

``bus``: one-way latency (p50/p99, us) and throughput (msgs/s, MB/s) for 256 B
and 1 MiB payloads through the launcher's router on loopback, for pbd nodes
(the publish path of the node runtime in this process -> a pbd node process)
and for raw zenoh-python publishers/subscribers in the same run (the raw sink is
:func:`raw_sink`, run as ``python -m pbd.bench raw-sink``). Latency is measured with the system-wide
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

def raw_sink(endpoint: str) -> None:
    """The raw zenoh-python sink of the bus benchmark (``python -m pbd.bench raw-sink ENDPOINT``): counts and
    timestamps what arrives on ``bench/raw/data``; kind byte 1 latency, 2 throughput, 3 report, 4 quit."""
    s = bus.open_client(endpoint)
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
            st["t0"] = st["t0"] or now
            st["t1"] = now
            st["n"] += 1
            st["b"] += len(p)
        elif kind == 3:
            pub.put(json.dumps(_figures(lat, st["n"], st["b"], st["t0"], st["t1"])))
            lat.clear()
            st.update(n=0, b=0, t0=None, t1=None)
        elif kind == 4:
            done.set()

    sub = s.declare_subscriber("bench/raw/data", cb)
    tok = s.liveliness().declare_token("bench/raw/alive")
    done.wait(120)
    tok.undeclare()
    sub.undeclare()
    pub.undeclare()
    s.close()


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
        procs.append(subprocess.Popen([sys.executable, "-m", "pbd.bench", "raw-sink", router.endpoint], env=env,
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
    return res


RUNTIME = {"bus": bench_bus}  # the runtime's own; node packages register the rest (pbd.contract.add_bench)


def run(what: str, seconds: float = 3.0) -> dict:
    """``pbd bench WHAT``: a benchmark of the runtime, or one a node package registered."""
    import importlib

    from .contract import benches, import_node_packages

    if what in RUNTIME:
        return RUNTIME[what](seconds)
    import_node_packages()
    target = benches().get(what)
    if target is None:
        raise ValueError(f"no benchmark {what!r} (known: {', '.join(sorted({*RUNTIME, *benches()}))})")
    mod, _, fn = target.partition(":")
    return getattr(importlib.import_module(mod), fn)(seconds)


if __name__ == "__main__":  # python -m pbd.bench raw-sink ENDPOINT: the bus benchmark's raw zenoh sink
    if sys.argv[1:2] == ["raw-sink"]:
        raw_sink(sys.argv[2])
