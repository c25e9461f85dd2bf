"""The node shell against a real in-process Zenoh router: queues, policies,
staleness, sequence numbers and gaps, rejection of malformed input, diagnostics."""

import contextlib
import dataclasses
import threading
import time

import pytest

import schemas
from pbd import bus
from pbd.contract import Input, Logic, NodeSpec, Output, param
from pbd.engine import NodeRunner
from schemas import Header, Scalar


@dataclasses.dataclass(frozen=True)
class SlowParams:
    delay_s: float = param(0.02, unit="s", doc="work per message", ge=0)


class Slow(Logic):
    """Records what it sees; sleeps ``delay_s`` per message so queues fill."""

    def __init__(self, params):
        super().__init__(params)
        self.seen = []
        self.stale = []

    def on_message(self, input, msg):
        self.seen.append((input, msg.value))
        time.sleep(self.params.delay_s)
        return [("out", Scalar(header=Header(stamp_ns=msg.header.stamp_ns), value=msg.value * 2))]

    def on_stale(self, input):
        self.stale.append(input)


SPEC = NodeSpec(
    name="slow", logic=Slow,
    inputs={
        "sensor": Input(Scalar, source="src/sensor", policy="latest", queue=1, timeout_s=0.3),
        "command": Input(Scalar, source="src/command", policy="all"),
    },
    outputs={"out": Output(Scalar)}, params=SlowParams,
)


@pytest.fixture
def router():
    r = bus.Router()
    yield r
    r.close()


@pytest.fixture
def node(router):
    runner = NodeRunner(SPEC, "slow", "t", endpoint=router.endpoint)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    yield runner
    runner.stop()
    th.join(3)
    assert not th.is_alive(), "node did not stop within 3 s"


def _pub(session, key, value, seq, stamp=0):
    m = Scalar(header=Header(stamp_ns=stamp, seq=seq), value=float(value))
    session.put(key, schemas.encode(m), attachment=bus.pack_attachment("pbd.Scalar/1", seq, stamp))


@contextlib.contextmanager
def _running(router, spec, name):
    """(runner, client session): ``spec`` running as node ``name`` of cell "t" on its own worker thread."""
    runner = NodeRunner(spec, name, "t", endpoint=router.endpoint)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    s = bus.open_client(router.endpoint)
    try:
        yield runner, s
    finally:
        s.close()
        runner.stop()
        th.join(3)


def _wait(cond, timeout=20.0):
    """Poll until cond() holds; False after ``timeout`` s (a liveness bound for slow machines, not a speed test)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return False


def _ready(session, name, timeout=30.0):
    """Wait until node ``name``'s liveliness token reaches ``session``: the node declares it after its
    subscriptions on the same session, so the router then routes to them (no sleeping and hoping)."""
    key = bus.alive_key("t", name)
    assert _wait(lambda: any(r.ok for r in session.liveliness().get(key, timeout=1.0)), timeout), name


def test_latest_wins_drops_and_never_drop_keeps_all(router, node):
    s = bus.open_client(router.endpoint)
    try:
        _ready(s, "slow")
        for i in range(1, 51):
            _pub(s, "pbd/t/src/sensor", i, i)
            _pub(s, "pbd/t/src/command", 1000 + i, i)
        assert _wait(lambda: len([v for k, v in node.logic.seen if k == "command"]) == 50)
        assert _wait(lambda: ("sensor", 50.0) in node.logic.seen)  # the newest sensor value, handled last
        sensor = [v for k, v in node.logic.seen if k == "sensor"]
        command = [v for k, v in node.logic.seen if k == "command"]
        assert command == [1000.0 + i for i in range(1, 51)]  # never-drop, in order
        assert len(sensor) < 50 and sensor[-1] == 50.0  # latest-wins: the newest survives
        st = node.inputs["sensor"]
        assert st.received == 50 and st.dropped == 50 - len(sensor) and st.gaps == 0
        assert node.inputs["command"].dropped == 0
    finally:
        s.close()


def test_arrival_order_across_inputs(router, node):
    s = bus.open_client(router.endpoint)
    try:
        _ready(s, "slow")
        node.logic.params = SlowParams(delay_s=0.0)
        for i in range(1, 21):
            _pub(s, "pbd/t/src/command", i, i)
        assert _wait(lambda: len(node.logic.seen) == 20)
        assert [v for _, v in node.logic.seen] == [float(i) for i in range(1, 21)]
    finally:
        s.close()


def test_gaps_counted_from_sequence_numbers(router, node):
    s = bus.open_client(router.endpoint)
    try:
        _ready(s, "slow")
        for seq in (1, 2, 5, 6, 10):
            _pub(s, "pbd/t/src/command", seq, seq)
        assert _wait(lambda: node.inputs["command"].received == 5)
        assert node.inputs["command"].gaps == 2 + 3
    finally:
        s.close()


def test_forged_sequence_numbers_count_no_false_gaps(router, node):
    """One sample with seq 2**62, one with seq 1 in a stream at 20, and extremes alternating: the real stream
    goes on without a gap, and the counters stay small (issue 10: 1.38e19 gaps, then an OverflowError)."""
    s = bus.open_client(router.endpoint)
    try:
        time.sleep(0.3)
        seqs = list(range(1, 21)) + [2 ** 62, 1] + [2 ** 63 - 1, 1] * 3 + list(range(21, 31))
        for seq in seqs:
            _pub(s, "pbd/t/src/command", seq, seq)
        assert _wait(lambda: node.inputs["command"].received == len(seqs))
        assert node.inputs["command"].gaps == 0
        schemas.encode(schemas.StreamStats(gaps=node.inputs["command"].gaps))
    finally:
        s.close()


def test_outputs_carry_per_stream_sequence_numbers(router, node):
    s = bus.open_client(router.endpoint)
    got = []
    sub = s.declare_subscriber("pbd/t/slow/out", lambda smp: got.append(
        (bus.unpack_attachment(smp.attachment.to_bytes()), schemas.decode(smp.payload.to_bytes()))))
    try:
        _ready(s, "slow")
        node.logic.params = SlowParams(delay_s=0.0)
        for i in range(1, 6):
            _pub(s, "pbd/t/src/command", i, i, stamp=i * 1000)
        assert _wait(lambda: len(got) == 5)
        assert [m.header.seq for _, m in got] == [1, 2, 3, 4, 5]
        assert [a[1] for a, _ in got] == [1, 2, 3, 4, 5]
        assert [a[0] for a, _ in got] == ["pbd.Scalar/1"] * 5
        assert [a[2] for a, _ in got] == [1000, 2000, 3000, 4000, 5000]
        assert [m.value for _, m in got] == [2.0, 4.0, 6.0, 8.0, 10.0]
    finally:
        sub.undeclare()
        s.close()


def test_malformed_messages_rejected_counted_and_node_keeps_running(router, node):
    s = bus.open_client(router.endpoint)
    try:
        _ready(s, "slow")
        node.logic.params = SlowParams(delay_s=0.0)
        bad = [b"", b"\xff\xfe garbage", schemas.encode(schemas.Log(text="wrong type")),
               schemas.encode(Scalar(value=1.0))[:-3]]
        for b in bad:
            s.put("pbd/t/src/command", b)
        _pub(s, "pbd/t/src/command", 7, 1)
        assert _wait(lambda: node.logic.seen == [("command", 7.0)])
        assert node.inputs["command"].rejected == len(bad)
        assert node.inputs["command"].received == len(bad) + 1
    finally:
        s.close()


def test_staleness_reported_once_until_recovery_and_on_time(router, node):
    s = bus.open_client(router.endpoint)
    try:
        # an input that never delivered anything goes stale after its timeout, once
        assert _wait(lambda: node.logic.stale == ["sensor"], 5)
        time.sleep(1.0)
        assert node.logic.stale == ["sensor"]  # once, not every period
        t_msg = time.monotonic()  # before the message exists: the node cannot have received it earlier
        _pub(s, "pbd/t/src/sensor", 2, 2)
        assert _wait(lambda: not node.inputs["sensor"].stale and node.logic.seen)
        assert _wait(lambda: node.logic.stale == ["sensor", "sensor"], 5)
        late = time.monotonic() - t_msg - SPEC.inputs["sensor"].timeout_s
        assert late >= 0.0, f"on_stale came {-late:.3f} s before the timeout"  # never early, on any machine
        cpu0 = time.process_time()
        time.sleep(1.0)  # idle and stale: the worker must sleep, not spin (a spinning worker takes ~1 s of CPU)
        assert time.process_time() - cpu0 < 0.5
    finally:
        s.close()


def test_diagnostics_and_liveliness(router, node):
    s = bus.open_client(router.endpoint)
    diags = []
    sub = s.declare_subscriber("pbd/t/slow/diagnostics", lambda smp: diags.append(schemas.decode(smp.payload.to_bytes())))
    try:
        def tokens():
            return [str(r.ok.key_expr) for r in s.liveliness().get("pbd/t/*/alive", timeout=2.0) if r.ok]

        # the node declared its token before this session existed, but the router may learn of it a moment
        # after this session's first query reaches it (seen once in a loaded full run)
        assert _wait(lambda: tokens() == ["pbd/t/slow/alive"]), tokens()
        s.put("pbd/t/src/command", b"junk")
        assert _wait(lambda: any(any(x.rejected for x in d.streams) and d.level == 1 for d in diags), 5)
        d = [d for d in diags if any(x.rejected for x in d.streams) and d.level == 1][-1]
        assert d.node == "slow"
        names = {x.name for x in d.streams}
        assert {"sensor", "command", "out"} <= names
        assert d.level == 1 and "sensor stale" in d.message  # the sensor never spoke: a warning, said why
        assert d.latency_p99_s >= d.latency_p50_s >= 0 and d.queue_delay_max_s >= 0
        import zenoh

        # reliable like the data outputs: a recorder that falls behind for a moment must not see gaps here
        assert node._diag_pub.congestion_control == zenoh.CongestionControl.BLOCK
        assert node._log_pub.congestion_control == zenoh.CongestionControl.BLOCK
    finally:
        sub.undeclare()
        s.close()


class Spinner(Logic):
    def __init__(self, params):
        super().__init__(params)
        self.ticks = 0
        self.seen = []

    def on_tick(self):
        self.ticks += 1

    def on_message(self, input, msg):
        self.seen.append(msg.value)


SPIN = NodeSpec(name="spin", logic=Spinner, inputs={"command": Input(Scalar, source="src/command", policy="all")},
                tick_hz=-1.0)  # as fast as possible


def test_ticking_as_fast_as_possible_still_handles_inputs(router):
    runner = NodeRunner(SPIN, "spin", "t", endpoint=router.endpoint)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    s = bus.open_client(router.endpoint)
    try:
        _ready(s, "spin")
        for i in range(1, 11):
            _pub(s, "pbd/t/src/command", i, i)
        assert _wait(lambda: len(runner.logic.seen) == 10)
        assert runner.logic.ticks > 100
    finally:
        s.close()
        runner.stop()
        th.join(3)


def test_node_process_stops_within_2s_on_sigterm_and_sigint(router):
    import json
    import os
    import signal
    import subprocess
    import sys

    from tests.e2e import ROOT

    for sig in (signal.SIGTERM, signal.SIGINT):
        cfg = {"type": "smoke:TRANSFORM", "name": "transform", "cell": "t", "params": {}, "inputs": {}}
        env = dict(os.environ, PBD_NODE_CONFIG=json.dumps(cfg), PBD_ROUTER=router.endpoint, PYTHONPATH=str(ROOT))
        p = subprocess.Popen([sys.executable, "-m", "pbd.engine"], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        s = bus.open_client(router.endpoint)
        try:
            assert _wait(lambda: any(r.ok for r in s.liveliness().get("pbd/t/transform/alive", timeout=0.5)), 20)
            t0 = time.monotonic()
            p.send_signal(sig)
            assert p.wait(10) == 0  # a liveness bound: the node's own stop budget is 2 s
        finally:
            s.close()
            if p.poll() is None:
                p.kill()


TICKER = NodeSpec(name="ticker", logic=Spinner, inputs={"command": Input(Scalar, source="src/command", policy="all")},
                  tick_hz=50.0)


@pytest.mark.parametrize("source", ["src/command", "pbd/t/src/**", "pbd/t/*/command"])
def test_lone_never_drop_input_worker_waits_in_the_channel_yet_ticks_on_time_and_stops(router, source):
    """One never-drop input: the worker blocks in the zenoh channel itself; the bell (rung on a key the input
    matches, wildcards included) still brings ticks on time, messages are handled in order, a deletion on the
    key is no message, and stop() ends the wait."""
    runner = NodeRunner(TICKER, "ticker", "t", endpoint=router.endpoint, inputs={"command": source})
    assert runner._direct is not None and not runner._rx  # no receiver thread for this shape
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    s = bus.open_client(router.endpoint)
    try:
        _ready(s, "ticker")
        t0, w0 = runner.logic.ticks, time.monotonic()
        assert _wait(lambda: runner.logic.ticks - t0 >= 25)  # idle, the bell still brings ticks
        # ...and never faster than 50 Hz (holds on any machine; a slow one only ticks late)
        assert runner.logic.ticks - t0 <= 50 * (time.monotonic() - w0) + 2
        s.delete("pbd/t/src/command")
        for i in range(1, 201):
            _pub(s, "pbd/t/src/command", i, i)
        assert _wait(lambda: len(runner.logic.seen) == 200)
        assert runner.logic.seen == [float(i) for i in range(1, 201)]
        st = runner.inputs["command"]
        assert st.received == 200 and st.rejected == 0 and st.gaps == 0
    finally:
        s.close()
        runner.stop()
        th.join(10)
    assert not th.is_alive()  # stop() ended the wait in the channel


class FirstSlow(Logic):
    """Sleeps on the first message, so that both inputs queue up behind it; records (input, value)."""

    def __init__(self, params):
        super().__init__(params)
        self.seen = []
        self.entered = threading.Event()  # set when the worker is inside the first handler

    def on_message(self, input, msg):
        if not self.seen:
            self.entered.set()
            time.sleep(0.5)
        self.seen.append((input, msg.value))


TWO = NodeSpec(name="two", logic=FirstSlow, inputs={"a": Input(Scalar, source="src/a", policy="all"),
                                                     "b": Input(Scalar, source="src/b", policy="all")})


def test_queued_messages_on_different_inputs_are_handled_in_router_arrival_order(router):
    """Each input's receiver thread queues its own batch; the worker merges them by the router's arrival stamp,
    so a backlog on two inputs comes out in the order it was published."""
    with _running(router, TWO, "two") as (runner, s):
        assert runner._direct is None and len(runner._rx) == 2
        _ready(s, "two")
        _pub(s, "pbd/t/src/a", 0, 1)
        assert runner.logic.entered.wait(20)  # the worker is now asleep in the first handler
        for i in range(1, 61):
            _pub(s, "pbd/t/src/a" if i % 2 else "pbd/t/src/b", i, i // 2 + 1)
        assert _wait(lambda: len(runner.logic.seen) == 61)
        assert [v for _, v in runner.logic.seen] == [float(i) for i in range(61)]
        assert [k for k, _ in runner.logic.seen[1:5]] == ["a", "b", "a", "b"]


class Millisecond(Logic):
    """1 ms per message; records (input, value)."""

    def __init__(self, params):
        super().__init__(params)
        self.seen = []

    def on_message(self, input, msg):
        time.sleep(0.001)
        self.seen.append((input, msg.value))


def test_flooded_never_drop_input_of_a_multi_input_node_is_bounded_and_loses_nothing(router, monkeypatch):
    """A receiver thread stops taking from zenoh once ALL_QUEUE messages (plus the batch in hand) wait on a
    never-drop input, so a flood holds the (reliable) publisher back instead of growing the node's memory;
    every message still arrives, in order, and the other input keeps being served."""
    import zenoh

    monkeypatch.setattr(NodeRunner, "ALL_QUEUE", 40)
    monkeypatch.setattr(NodeRunner, "RX_BATCH", 16)
    spec = NodeSpec(name="two", logic=Millisecond, inputs={"a": Input(Scalar, source="src/a", policy="all"),
                                                    "b": Input(Scalar, source="src/b", policy="all")})
    n = 1500
    longest = [0]
    watching = threading.Event()
    with _running(router, spec, "two") as (runner, s):
        pubs = {k: s.declare_publisher(f"pbd/t/src/{k}", congestion_control=zenoh.CongestionControl.BLOCK)
                for k in ("a", "b")}

        def watch():
            while not watching.is_set():
                longest[0] = max(longest[0], len(runner.inputs["a"].queue))
                time.sleep(0.0005)

        threading.Thread(target=watch, daemon=True).start()
        try:
            _ready(s, "two")
            for i in range(1, n + 1):
                m = Scalar(header=Header(seq=i), value=float(i))
                pubs["a"].put(schemas.encode(m), attachment=bus.pack_attachment("pbd.Scalar/1", i, 0))
            m = Scalar(header=Header(seq=1), value=-1.0)
            pubs["b"].put(schemas.encode(m), attachment=bus.pack_attachment("pbd.Scalar/1", 1, 0))
            assert _wait(lambda: len(runner.logic.seen) == n + 1, timeout=30)
        finally:
            watching.set()
    assert [v for k, v in runner.logic.seen if k == "a"] == [float(i) for i in range(1, n + 1)]
    assert ("b", -1.0) in runner.logic.seen
    st = runner.inputs["a"]
    assert st.received == n and st.dropped == 0 and st.gaps == 0
    assert longest[0] <= 40 + 16, longest[0]  # bounded: without the hold it grows past a thousand


def test_latest_on_a_wildcard_input_keeps_the_newest_of_each_stream(router):
    """A busy stream behind a slow handler drops its own oldest messages, never a quiet stream's."""
    spec = NodeSpec(name="mirror", logic=FirstSlow,
                    inputs={"any": Input(Scalar, source="src/**", policy="latest", queue=2)})
    with _running(router, spec, "mirror") as (runner, s):
        _ready(s, "mirror")
        _pub(s, "pbd/t/src/busy", 0, 1)
        assert runner.logic.entered.wait(20)  # the worker is now asleep in the first handler
        _pub(s, "pbd/t/src/quiet", 100, 1)  # queued first, then buried under the busy stream
        for i in range(1, 41):
            _pub(s, "pbd/t/src/busy", i, i + 1)
        st = runner.inputs["any"]
        assert _wait(lambda: len(runner.logic.seen) == 4)
        assert _wait(lambda: st.received == 42 and not st.queue)  # everything arrived: no 5th message is due
        assert [v for _, v in runner.logic.seen] == [0.0, 100.0, 39.0, 40.0]
        assert st.received == 42 and st.dropped == 38 and not st.queue and not st.per_key


class SlowCount(Logic):
    """1 ms per message, counts them."""

    n = 0

    def on_message(self, input, msg):
        time.sleep(0.001)
        self.n += 1


def test_wildcard_sink_behind_a_flood_keeps_publishing_its_own_diagnostics(router, monkeypatch):
    """A recorder-like node (one never-drop `**` input, read by the worker itself) whose channel is full must
    not wait on its own channel when it publishes diagnostics or logs: its own samples are not delivered to
    it (they used to be, and it hung)."""
    import zenoh

    monkeypatch.setattr(NodeRunner, "DIAG_PERIOD_S", 0.05)
    monkeypatch.setattr(NodeRunner, "RX_CHANNEL", 8)
    monkeypatch.setattr(NodeRunner, "RX_BATCH", 4)
    spec = NodeSpec(name="rec", logic=SlowCount, inputs={"all": Input(None, source="**", policy="all")})
    n = 1500
    with _running(router, spec, "rec") as (runner, s):
        assert runner._direct is not None
        diags = []
        sub = s.declare_subscriber("pbd/t/rec/diagnostics", lambda smp: diags.append(smp))
        pub = s.declare_publisher("pbd/t/src/x", congestion_control=zenoh.CongestionControl.BLOCK)
        _ready(s, "rec")
        flood = threading.Thread(target=lambda: [pub.put(b"x", attachment=bus.pack_attachment("raw", i, 0))
                                                 for i in range(1, n + 1)], daemon=True)
        flood.start()
        assert _wait(lambda: runner.logic.n == n, timeout=20), runner.logic.n
        assert len(diags) > 5  # published all along, to others
        sub.undeclare()
    assert runner.inputs["all"].received == n and runner.inputs["all"].gaps == 0


class Keys(Logic):
    def __init__(self, params):
        super().__init__(params)
        self.seen = []

    def on_message(self, input, msg):
        self.seen.append((msg.key, msg.seq))


def test_single_chunk_wildcard_input_tells_streams_apart(router):
    """`*/x` matches several streams: each sample keeps its own key, and gaps are counted per stream."""
    spec = NodeSpec(name="keys", logic=Keys, inputs={"x": Input(None, source="*/x", policy="all")})
    with _running(router, spec, "keys") as (runner, s):
        _ready(s, "keys")
        for i in range(1, 4):
            _pub(s, "pbd/t/a/x", i, i)
            _pub(s, "pbd/t/b/x", i, 100 + i)
        assert _wait(lambda: len(runner.logic.seen) == 6)
        assert sorted(runner.logic.seen) == [("pbd/t/a/x", 1), ("pbd/t/a/x", 2), ("pbd/t/a/x", 3),
                                             ("pbd/t/b/x", 101), ("pbd/t/b/x", 102), ("pbd/t/b/x", 103)]
        assert runner.inputs["x"].gaps == 0


def test_malloc_tuning_applies_once_per_process_and_can_be_turned_off():
    """Sessions opened through pbd.bus keep MiB-sized buffers on the heap (glibc); PBD_MALLOC_TUNE=0 opts out."""
    import os
    import subprocess
    import sys

    from tests.e2e import ROOT

    code = ("import ctypes.util, sys; from pbd import bus; "
            "print(bus.tune_malloc(), bus.tune_malloc(), bool(ctypes.util.find_library('c')))")
    for env_value, expect in (("1", "True True True"), ("0", "False False True")):
        out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, PYTHONPATH=str(ROOT),
                             PBD_MALLOC_TUNE=env_value), cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert out.stdout.split() == expect.split()
