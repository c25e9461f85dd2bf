"""The engine: binds a :class:`pbd.contract.NodeSpec` to Zenoh and runs its logic (``python -m pbd.engine``).

The contract a node author writes against is :mod:`pbd.contract`; this module is the runtime behind it.
:class:`NodeRunner` handles every input on one thread: each input in the order it was published, and queued
messages of different inputs in the order they reached the router (its arrival stamp). Each input has a queue
size and policy (``latest`` keeps the newest ``queue`` messages of each stream the input matches and drops older
ones, for sensor streams; ``all`` never drops, for commands: once a batch from zenoh, or ``NodeRunner.ALL_QUEUE``
messages, wait on it, the input holds zenoh back rather than buffer without bound) and an optional staleness
timeout (s) after which ``on_stale`` is called once until the input recovers. Every published sample carries a
per-stream sequence number (in its header and attachment) so any receiver can count gaps. Each node holds a
liveliness token and publishes ``diagnostics`` once a second; malformed messages are dropped, counted and
logged, and the node keeps running. A handler that returns an output the node does not have (or a message of
the wrong type) is a defect: logged as such with the node, the output and the outputs it has, and counted
apart from ordinary handler errors.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import signal
import struct
import sys
import threading
import time
import traceback
from typing import Callable

import numpy as np

import schemas
from schemas import Diagnostics, Header, Log, SchemaError, StreamStats

from . import bus
from .contract import FatalError, NodeSpec, OutputError, RawSample, output_error
from .seqacct import SeqTracker
from .pacing import AckState, PaceConfig, PaceGate, ack_key

log = logging.getLogger("pbd.engine")

_encode = schemas.encode
_ATT_V1 = bus.ATT_V1


# ---------------------------------------------------------------- the shell

_zenoh = bus._zenoh


def _concrete_key(key_expr: str) -> str:
    """A key that ``key_expr`` matches (wildcard chunks become ``_wake``): where the bell rings."""
    return "/".join("_wake" if c in ("*", "**") else c.replace("$*", "") or "_wake" for c in key_expr.split("/"))


class _Closed(Exception):
    """An input's channel is closed: its subscriber was undeclared (the node is stopping)."""


class _Bell:
    """Wakes a worker that waits in its input channel's ``recv``: a DELETE sample on the input's key, sent to
    this session only (never the network; ingest drops DELETEs). Its thread rings at the armed deadline (a
    tick, the stale check or diagnostics is due); ``ring_now`` rings from that thread at once (stop, which may
    run in a signal handler on the worker itself, must not block on the worker's own full channel)."""

    def __init__(self, session, key: str):
        zenoh = _zenoh()
        self._ring = lambda: session.delete(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._cv = threading.Condition()
        self._deadline: float | None = None  # monotonic s; None: disarmed
        self._sleeping_until = float("inf")
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="bell")
        self._thread.start()

    def arm(self, deadline: float):
        with self._cv:
            self._deadline = deadline
            if deadline < self._sleeping_until:  # the thread would sleep past it: have it plan again
                self._cv.notify()

    def disarm(self):
        self._deadline = None

    def ring_now(self):
        self.arm(0.0)

    def close(self):
        with self._cv:
            self._closed = True
            self._cv.notify()

    def _run(self):
        mono = time.monotonic
        with self._cv:
            while not self._closed:
                d = self._deadline
                now = mono()
                if d is not None and now >= d:
                    self._deadline = None
                    self._sleeping_until = float("inf")
                    try:
                        self._ring()  # may wait while the channel is full: the worker is draining it
                    except Exception:
                        return  # session closed
                    continue
                self._sleeping_until = d if d is not None else float("inf")
                self._cv.wait(None if d is None else d - now)


class RateMeter:
    """Messages per second of sim time (from their stamps) and of wall time, since the first or since sim time
    last went backwards (a restarted sim starts the count over)."""

    __slots__ = ("n", "first_ns", "last_ns", "first_wall", "last_wall")

    def __init__(self):
        self.n = 0
        self.first_ns = self.last_ns = 0
        self.first_wall = self.last_wall = 0.0

    def add(self, stamp_ns: int, wall: float) -> None:
        if self.n == 0 or stamp_ns < self.last_ns:
            self.n, self.first_ns, self.first_wall = 0, stamp_ns, wall
        self.n += 1
        self.last_ns, self.last_wall = stamp_ns, wall

    def sim_hz(self) -> float:
        span = (self.last_ns - self.first_ns) * 1e-9
        return (self.n - 1) / span if self.n > 1 and span > 0 else 0.0

    def wall_hz(self) -> float:
        span = self.last_wall - self.first_wall
        return (self.n - 1) / span if self.n > 1 and span > 0 else 0.0


def _declared_hz(spec, params) -> float:
    """An output's declared rate in sim time: ``Output(rate=...)`` a number (Hz), a parameter's name, or a
    function of the params; 0 when none is declared or it does not apply."""
    r = getattr(spec, "rate", None)
    try:
        v = r(params) if callable(r) else getattr(params, r) if isinstance(r, str) else r
        return float(v) if v and v > 0 else 0.0
    except Exception:
        return 0.0


class _InputState:
    def __init__(self, name: str, spec: Input, key: str):
        self.name, self.spec, self.key = name, spec, key
        self.wildcard = "*" in key  # may match several streams, the node's own among them
        # latest: the newest `queue` messages of each stream; an input of one stream is a bounded deque, a
        # wildcard input keeps a count per stream (so a busy stream never pushes out a quiet one's messages)
        self.per_key: dict[str, int] | None = {} if spec.policy == "latest" and self.wildcard else None
        maxlen = spec.queue if spec.policy == "latest" and self.per_key is None else None
        self.queue: collections.deque = collections.deque(maxlen=maxlen)
        self.received = self.dropped = self.rejected = self.gaps = 0
        self.seqs = SeqTracker(count_first=False)  # gaps per stream, robust to forged numbers
        self.left_at_stop = 0  # `latest` samples still queued when the node stopped (not handled, not dropped)
        self.last_arrival = time.monotonic()
        self.stale = False
        self.decode = schemas.decoder(spec.schema) if spec.schema is not None else None  # None: raw samples
        self.handle: Callable = None  # see NodeRunner._make_handle
        self.rate = RateMeter()  # handled messages, by their stamps


class _OutputState:
    def __init__(self, name, spec, key, publisher):
        self.name, self.spec, self.key, self.publisher = name, spec, key, publisher
        self.seq = 0
        self.type = schemas.type_name(spec.schema)
        # per-output constants of the publish path
        self.schema = spec.schema
        self.put = publisher.put
        self.type_bytes = self.type.encode()
        self.encode = schemas.encoder(spec.schema)
        self.has_header = any(f == "header" for f, _ in spec.schema.__msg_fields__)
        self.pack_att = struct.Struct(bus.ATT_HEAD.format + f"{len(self.type_bytes)}s").pack  # head + type name
        self.rate = RateMeter()


class NodeRunner:
    """Runs one node's logic on the bus. ``run()`` blocks until ``stop()``."""

    DIAG_PERIOD_S = 1.0
    DRAIN_S = 0.8  # on stop, at most this long handing queued never-drop messages to the logic
    RX_CHANNEL = 256  # samples zenoh may hold per input before the worker or receiver takes them (then it waits)
    RX_BATCH = 256  # samples a receiver thread takes per wake-up
    ALL_QUEUE = 1024  # messages a never-drop input queues (beyond one batch) before its receiver holds zenoh back

    def __init__(self, spec: NodeSpec, name: str, cell: str, params: dict | None = None,
                 inputs: dict[str, str] | None = None, endpoint: str | None = None, cell_section=None,
                 run: dict | None = None, pace: dict | None = None):
        """``cell``: the cell's name (keys ``pbd/<cell>/...``); ``cell_section``: the pipeline's ``cell:``
        section, from which the logic's cell is built when the spec needs it; ``run``: the run context items
        the spec lists (:class:`pbd.contract.RunContext`). ``pace`` (from the launcher):
        ``{"role": "clock", **PaceConfig}`` for the node whose ticks advance sim time, ``{"role": "paced",
        "inputs": [...]}`` for a node it must not outrun (pbd/pacing.py), None for the others."""
        import zenoh

        self.spec, self.name, self.cell = spec, name, cell
        self.params = spec.make_params(params, f"node '{name}': ")
        tick = getattr(self.params, "tick_hz", spec.tick_hz)
        # tick_hz > 0: that rate; < 0: as fast as possible (inputs still interleave); 0: no ticks
        self.tick_period = 1.0 / tick if tick and tick > 0 else (0.0 if tick and tick < 0 else None)
        self._stop = threading.Event()
        self._lock = threading.Lock()  # guards the input queues and counters; `with self._lock` is cheaper
        self._cv = threading.Condition(self._lock)  # than `with self._cv` on the per-message paths
        self._waiting = False
        self._room = threading.Condition(self._lock)  # a full never-drop queue's receiver waits here
        self._room_waiters = 0
        self._latencies: list[float] = []
        self._queue_delays: list[float] = []
        self._ticks_skipped = 0
        self._handler_errors = 0
        self._defects = 0
        self._reject_log_t = 0.0
        self._error_log_t = 0.0
        self.session = bus.open_client(endpoint)
        self._diag_seq = 0
        self._log_seq = 0
        self._last_stamp = 0
        self.inputs: dict[str, _InputState] = {}
        self._subs = []
        self._rx: list[threading.Thread] = []
        self._direct = None  # (input, pull) when the worker reads its one input's channel itself
        self._bell = None
        wiring = dict(inputs or {})
        for iname, ispec in spec.inputs.items():
            source = wiring.pop(iname, ispec.source)
            if source:  # else: optional input left unwired
                self.inputs[iname] = _InputState(iname, ispec, bus.resolve_source(cell, source))
        if wiring:
            raise KeyError(f"node {name}: unknown input(s) {sorted(wiring)}")
        # A wildcard input drops the node's own samples (see admit), so they are never delivered to it: a
        # worker reading its own full channel would otherwise wait on itself whenever it publishes.
        wild = [zenoh.KeyExpr(st.key) for st in self.inputs.values() if st.wildcard]

        def dest(k):
            return zenoh.Locality.REMOTE if any(w.intersects(k) for w in wild) else None

        self.outputs: dict[str, _OutputState] = {}
        for oname, ospec in spec.outputs.items():
            k = bus.key(cell, name, oname)
            pub = self.session.declare_publisher(
                k,
                congestion_control=zenoh.CongestionControl.BLOCK if ospec.reliable else zenoh.CongestionControl.DROP,
                express=ospec.express, allowed_destination=dest(k),
            )
            self.outputs[oname] = _OutputState(oname, ospec, k, pub)
        # diagnostics and log are reliable too: dropped under congestion (zenoh's default), they showed up as
        # gaps in the recorder when it fell behind for a moment
        block = zenoh.CongestionControl.BLOCK
        k = bus.key(cell, name, "diagnostics")
        self._diag_pub = self.session.declare_publisher(k, congestion_control=block, allowed_destination=dest(k))
        k = bus.key(cell, name, "log")
        self._log_pub = self.session.declare_publisher(k, congestion_control=block, allowed_destination=dest(k))
        k = bus.key(cell, name, "rates")
        self._rates_pub = self.session.declare_publisher(k, congestion_control=block, allowed_destination=dest(k))
        lone = len(self.inputs) == 1 and next(iter(self.inputs.values())).spec.policy == "all"
        for st in self.inputs.values():
            sub = self.session.declare_subscriber(st.key, zenoh.handlers.FifoChannel(self.RX_CHANNEL))
            self._subs.append(sub)
            # the Handler, not the Subscriber: undeclaring a Subscriber that a thread is blocked on fails
            admit, enqueue = self._make_ingest(st, hold=not lone)
            if lone:
                self._direct = (st, self._make_pull(sub.handler, admit, enqueue), enqueue)
                self._bell = _Bell(self.session, _concrete_key(st.key))
            else:
                self._rx.append(threading.Thread(target=self._make_receiver(sub.handler, admit, enqueue),
                                                 daemon=True, name=f"rx:{st.name}"))
        self._input_list = list(self.inputs.values())
        self.logic = spec.make_logic(self.params, cell=cell_section if cell_section is not None else cell,
                                     node_name=name, cell_name=cell, run=run)
        self._setup_pacing(pace)
        for st in self._input_list:
            st.handle = self._make_handle(st)
        for t in self._rx:
            t.start()
        # last: "alive" means subscribed, logic built, ready to handle messages
        self._alive = self.session.liveliness().declare_token(bus.alive_key(cell, name))
        self._log_handler = _BusLogHandler(self)
        logging.getLogger().addHandler(self._log_handler)
        self.t0 = time.monotonic()

    # -- pacing (pbd/pacing.py): the clock waits for acks; a paced node sends them
    def _setup_pacing(self, pace: dict | None):
        import zenoh

        self.pace_gate: PaceGate | None = None
        self._pace_ack: AckState | None = None
        self._pace_streams: frozenset = frozenset()
        self._pace_subs = []
        self._pace_inputs: frozenset = frozenset()
        self._stamp_now = 0  # stamp of the message published last (the clock's sim time after a tick)
        role = (pace or {}).get("role")
        if role == "paced":
            self._pace_ack = AckState()
            self._pace_inputs = frozenset(pace.get("inputs") or self.inputs)
            self._ack_pub = self.session.declare_publisher(ack_key(self.cell, self.name), express=True,
                                                           congestion_control=zenoh.CongestionControl.BLOCK)
        elif role == "clock":
            cfg = PaceConfig.from_json(pace)
            self.pace_gate = gate = PaceGate(cfg, time.monotonic())
            self._pace_streams = frozenset(cfg.streams)
            ack_type = schemas.decoder(schemas.Ack)

            def on_ack(sample):
                try:
                    a = ack_type(sample.payload.to_bytes())
                except SchemaError:
                    return
                gate.on_ack(a.node, a.handled_ns, a.out_ns, time.monotonic())
                self._wake()

            def on_alive(sample):
                parts = str(sample.key_expr).split("/")
                if len(parts) == 4 and parts[3] == "alive" and parts[2] in gate.nodes:
                    gate.on_alive(parts[2], sample.kind == zenoh.SampleKind.PUT, time.monotonic())
                    self._wake()

            self._pace_subs = [
                self.session.declare_subscriber(f"pbd/{self.cell}/*/pace/ack", on_ack),
                self.session.liveliness().declare_subscriber(f"pbd/{self.cell}/*/alive", on_alive, history=True),
            ]

    def _wake(self):
        """Wake the worker (an ack or a liveliness change may let a paced tick go ahead)."""
        if self._bell is not None:
            self._bell.ring_now()
        with self._cv:
            self._cv.notify_all()

    def _send_ack(self):
        a = self._pace_ack.due()
        if a is not None:
            m = schemas.Ack(header=Header(stamp_ns=max(a[0], 0)), node=self.name, handled_ns=a[0], out_ns=a[1])
            self._ack_pub.put(schemas.encode(m), attachment=bus.pack_attachment("pbd.Ack/1", 0, max(a[0], 0)))

    def _pace_events(self):
        for level, _node, text in self.pace_gate.events():
            (log.warning if level == "warning" else log.info)("%s", text)

    # -- from zenoh to the input queues
    #
    # Zenoh pushes each input's samples into a FIFO channel without taking the GIL. They are taken from there
    # in batches, so that under load the GIL changes hands once per batch rather than once per sample:
    # - a node with one never-drop input (a sink, a command follower) has its worker read the channel itself:
    #   it handles what is there and, when idle, blocks in ``recv`` (GIL released) until a sample comes or the
    #   bell rings (a tick or diagnostics is due, or stop). A full channel holds zenoh back: never-drop inputs
    #   get backpressure, not unbounded memory;
    # - other nodes have a receiver thread per input that blocks in ``recv``, then queues whatever else is
    #   there in one go and wakes the worker; it keeps draining while the logic is busy, so ``latest`` inputs
    #   drop the oldest rather than hold zenoh back.
    # The worker decodes.

    def _make_ingest(self, st: _InputState, hold: bool) -> tuple[Callable, Callable]:
        """``(admit, enqueue)`` for one input. ``admit(samples) -> items``: the messages among the samples
        (sequence gaps counted), as queue items ``(order, key, payload, meta, t_recv, wall_ns)``.
        ``enqueue(items) -> n``: count them, queue them (with the input's drop policy) and wake a waiting
        worker; with ``hold`` (a receiver thread), a never-drop input's enqueue then waits while ALL_QUEUE
        or more of its messages are queued, which holds zenoh back. Called by one thread per input (its
        receiver, or the worker in direct mode)."""
        own_prefix = f"pbd/{self.cell}/{self.name}/"
        wildcard = st.wildcard  # then each sample's own key (several streams), never the node's own
        fixed_key = st.key
        unpack = bus.unpack_attachment
        unpack_head, head_len, att_v1 = bus.ATT_HEAD.unpack_from, bus.ATT_HEAD.size, bus.ATT_V1
        raw = st.spec.schema is None  # only raw inputs hand the attachment's fields to the logic
        delete = _zenoh().SampleKind.DELETE  # the bell; pbd never publishes deletions
        # Across inputs the worker goes by router arrival time (the router's HLC stamp), so that messages that
        # wait in different queues are handled in the order they reached the router; one input needs no key.
        ordered = len(self.spec.inputs) > 1
        lock, cv, room, stop_set = self._lock, self._cv, self._room, self._stop.is_set
        queue, maxlen, seq_step, per_key, keep = st.queue, st.queue.maxlen, st.seqs.step, st.per_key, st.spec.queue
        cap = self.ALL_QUEUE if hold and maxlen is None else None
        monotonic, time_ns = time.monotonic, time.time_ns

        def admit(batch) -> list:
            items = []
            t = monotonic()
            for sample in batch:
                if wildcard:
                    k = str(sample.key_expr)
                    if k.startswith(own_prefix):
                        continue  # never consume our own outputs (or the bell) through a wildcard
                else:
                    k = fixed_key
                att = sample.attachment
                meta = seq = None
                if att is not None:
                    ab = att.to_bytes()
                    if raw:
                        meta = unpack(ab)
                        if meta is not None:
                            seq = meta[1]
                    elif len(ab) >= head_len and ab[0] == att_v1:
                        seq = unpack_head(ab)[1]
                elif sample.kind == delete:
                    continue
                if seq is not None:  # only this thread touches the tracker and gaps
                    st.gaps += seq_step(k, seq)
                if ordered:
                    ts = sample.timestamp
                    order = ts.get_time_as_ntp64().as_nanos() if ts is not None else time_ns()
                else:
                    order = 0
                items.append((order, k, sample.payload.to_bytes(), meta, t, time_ns() if raw else 0))
            return items

        def enqueue(items) -> int:
            if not items:
                return 0
            with lock:
                st.received += len(items)
                if maxlen is not None:
                    st.dropped += max(0, len(queue) + len(items) - maxlen)
                st.last_arrival = items[-1][4]
                if per_key is None:
                    queue.extend(items)
                else:  # latest per stream
                    for it in items:
                        k = it[1]
                        n = per_key.get(k, 0)
                        if n >= keep:  # drop that stream's oldest: near the front when it is the busy one
                            for i, q in enumerate(queue):
                                if q[1] == k:
                                    del queue[i]
                                    break
                            st.dropped += 1
                        else:
                            per_key[k] = n + 1
                        queue.append(it)
                if self._waiting:
                    self._waiting = False  # one wake-up is enough
                    cv.notify()
                while cap is not None and len(queue) >= cap and not stop_set():
                    self._room_waiters += 1
                    room.wait(0.2)  # the worker notifies as it takes from a never-drop queue
                    self._room_waiters -= 1
            return len(items)

        return admit, enqueue

    def _make_pull(self, handler, admit, enqueue) -> Callable:
        """``pull(block) -> items``: admit what the channel holds (at most RX_BATCH); with ``block``, first
        wait for one sample. Raises ``_Closed`` once the subscriber is gone (after queueing what it took)."""
        recv, try_recv, batch_max = handler.recv, handler.try_recv, self.RX_BATCH

        def pull(block: bool) -> list:
            batch = []
            try:
                if block:
                    batch.append(recv())  # GIL released; returns early when the bell rings
                for _ in range(batch_max - len(batch)):
                    s = try_recv()
                    if s is None:
                        break
                    batch.append(s)
            except Exception:
                enqueue(admit(batch))
                raise _Closed() from None
            return admit(batch) if batch else []

        return pull

    def _make_receiver(self, handler, admit, enqueue) -> Callable:
        """The loop of an input's receiver thread (see above); it ends when the subscriber is undeclared."""
        pull = self._make_pull(handler, admit, enqueue)

        def loop():
            try:
                while True:
                    enqueue(pull(True))
            except _Closed:
                return

        return loop

    # -- worker thread
    def _next_item(self, policy: str | None = None):
        """The input whose head arrived first (of inputs with ``policy``, if given) and that head."""
        if len(self._input_list) == 1:  # the common single-input node: no scan
            st = self._input_list[0]
            if st.queue and (policy is None or st.spec.policy == policy):
                return st, self._pop(st)
            return None
        best = None
        head = 0
        for st in self._input_list:
            q = st.queue
            if q and (policy is None or st.spec.policy == policy) and (best is None or q[0][0] < head):
                best, head = st, q[0][0]
        if best is None:
            return None
        if self._room_waiters and best.spec.policy == "all":
            self._room.notify_all()
        return best, self._pop(best)

    @staticmethod
    def _pop(st):
        it = st.queue.popleft()
        if st.per_key is not None:
            k = it[1]
            n = st.per_key[k] - 1
            if n:
                st.per_key[k] = n
            else:
                del st.per_key[k]
        return it

    def run(self):
        mono = time.monotonic
        inf = float("inf")
        next_tick = mono() + self.tick_period if self.tick_period is not None else inf
        next_diag = mono() + self.DIAG_PERIOD_S
        next_stale_check = 0.0 if any(st.spec.timeout_s > 0 for st in self._input_list) else inf
        lock, stop_set = self._lock, self._stop.is_set
        next_item = self._next_item
        if self._direct is not None:  # the worker reads its one never-drop input's channel itself
            lone, pull, enqueue = self._direct
            lone_q = lone.queue  # no lock: only this thread touches it (bounded queues need one, to count drops)
        else:
            lone = pull = enqueue = lone_q = None
        gate = self.pace_gate
        paced_wait = False  # the last due tick waits for the paced nodes
        try:
            while not stop_set():
                now = mono()
                ticked = False
                if now >= next_tick and gate is not None:
                    paced_wait = not gate.ready(self._stamp_now, now)
                    self._pace_events()
                if now >= next_tick and not paced_wait:
                    if gate is not None and next_tick < now - self.tick_period:
                        next_tick = now  # resumed after waiting for paced nodes: rtf is an upper bound, no burst
                    self._call(self.logic.on_tick)
                    if gate is not None:
                        gate.ticked(self._stamp_now)
                    ticked = True
                    next_tick += self.tick_period
                    if next_tick < now - self.spec.tick_catch_up_s:  # too far behind: skip, don't burst
                        self._ticks_skipped += 1
                        next_tick = now + self.tick_period
                if now >= next_stale_check:
                    self._check_stale(now)
                    next_stale_check = now + 0.01
                if now >= next_diag:
                    self._publish_diagnostics(now)
                    next_diag = now + self.DIAG_PERIOD_S
                # handle what is queued, in arrival order, until a tick, stale check or diagnostics is due
                due = min(mono() + 0.01 if paced_wait else next_tick, next_diag, next_stale_check)
                while lone is not None:  # whole batches straight from the channel
                    if lone_q:  # what a batch cut short, the wait below or a closing channel left queued
                        items = list(lone_q)
                        lone_q.clear()
                    else:
                        items = pull(False)
                        if not items:
                            break
                        lone.received += len(items)
                        lone.last_arrival = items[-1][4]
                    if lone.stale:
                        lone.stale = False
                        log.info("input %s recovered", lone.name)
                    n, t = lone.handle(items, due)
                    if n < len(items):
                        lone_q.extend(items[n:])
                    if t >= due or stop_set():
                        break
                while lone is None:
                    with lock:
                        item = next_item()
                    if item is None:
                        break
                    st, it = item
                    if st.stale:
                        st.stale = False
                        log.info("input %s recovered", st.name)
                    if st.handle([it], due)[1] >= due or stop_set():
                        break
                if ticked:
                    continue  # ticks and inputs interleave; never wait right after a tick
                now = mono()
                tick_at = now + 0.01 if paced_wait else next_tick  # an ack wakes us; 10 ms for the timeouts
                timeout = min(tick_at, next_diag, max(self._next_stale_deadline(now), next_stale_check)) - now
                if pull is not None:
                    if lone.queue or stop_set():
                        continue
                    self._bell.arm(now + max(0.0, min(timeout, 0.5)))
                    enqueue(pull(True))  # a sample, or the bell
                    self._bell.disarm()
                    continue
                with lock:
                    if any(st.queue for st in self._input_list):
                        continue
                    self._waiting = True
                    self._cv.wait(max(0.0, min(timeout, 0.5)))
                    self._waiting = False
        except _Closed:
            pass  # shut down under us
        try:
            self._drain(time.monotonic() + self.DRAIN_S)
            try:
                self._publish_diagnostics(time.monotonic())  # the final figures, while the sinks still run
            except Exception:
                pass
            out = self.logic.close()  # a failing close (file not finished) must fail the process
            for oname, msg in out or []:
                self.publish(oname, msg)
        finally:
            self.shutdown()

    def _drain(self, deadline: float):
        """On stop: hand what is still queued on never-drop inputs to the logic (bounded in time)."""
        _, pull, enqueue = self._direct if self._direct is not None else (None, None, None)
        inf = float("inf")
        while time.monotonic() < deadline:
            with self._lock:
                item = self._next_item("all")
            if item is None:
                try:
                    if pull is not None and enqueue(pull(False)):  # what zenoh still holds for us
                        continue
                except _Closed:
                    pass
                break
            st, it = item
            st.handle([it], inf)
        with self._lock:
            for st in self.inputs.values():
                if st.queue:
                    if st.spec.policy == "all":
                        st.dropped += len(st.queue)
                        log.error("stopping: %d queued messages on never-drop input %s not handled within %.1f s",
                                  len(st.queue), st.name, self.DRAIN_S)
                    else:  # the newest samples of a `latest` input, left when the node stopped: not a drop of
                        st.left_at_stop += len(st.queue)  # the run (a paced sim publishes one ahead of the ack)
                    st.queue.clear()
                    if st.per_key is not None:
                        st.per_key.clear()

    def _make_handle(self, st: _InputState) -> Callable:
        """``handle(items, due) -> (n, t)``: decode queue items of input ``st`` (a list) and hand them to the
        logic in order, publishing what it returns, until one ends at or after ``due`` (monotonic s) or stop
        is set; the first ``n`` items were handled (and set to None), the last ending at ``t``. Per message, the handling time (decode included)
        and the time it waited since it was taken from zenoh go to the diagnostics; a message that fails to
        decode is counted, logged (rate-limited) and dropped; a handler that raises is counted and logged."""
        name, dec, mono, stop_set = st.name, st.decode, time.monotonic, self._stop.is_set
        on_message, publish = self.logic.handler(name), self.publish  # on_<input>(msg), else on_message
        ack = self._pace_ack if name in self._pace_inputs else None
        rate = st.rate.add
        has_header = st.spec.schema is not None and any(f == "header" for f, _ in st.spec.schema.__msg_fields__)

        def handle(items, due):
            lat, waited = self._latencies.append, self._queue_delays.append  # lists renewed by diagnostics
            t = mono()
            n = 0
            for n in range(1, len(items) + 1):
                _, k, payload, meta, t_recv, wall_ns = items[n - 1]
                items[n - 1] = None  # a handled message's bytes go back to the allocator now (MiB messages)
                waited(t - t_recv)
                if dec is None:
                    msg = RawSample(k, payload, meta[0] if meta else None, meta[1] if meta else None,
                                    meta[2] if meta else None, wall_ns)
                else:
                    try:
                        msg = dec(payload)
                    except SchemaError as e:
                        with self._lock:
                            st.rejected += 1
                        self._log_reject(st, k, e)
                        t = mono()
                        if t >= due or stop_set():
                            break
                        continue
                try:
                    out = on_message(msg)
                    if out:
                        for oname, m in out:
                            publish(oname, m)
                except FatalError:
                    raise
                except Exception as e:
                    self._handler_failed(on_message, e)
                t1 = mono()
                stamp = meta[2] if meta else msg.header.stamp_ns if has_header else None
                if stamp is not None:
                    rate(stamp, t1)
                    if ack is not None:  # handled (even if the handler failed: a paced sim must not hang on it)
                        ack.handled(stamp, name)
                        # the clock waits for this ack before it publishes more: time spent in the handler
                        # is not the input going quiet (a first frame that builds a renderer took seconds)
                        st.last_arrival = max(st.last_arrival, t1)
                lat(t1 - t)
                t = t1
                if t >= due or stop_set():
                    break
            if ack is not None:
                self._send_ack()
            return n, t

        return handle

    def _next_stale_deadline(self, now):
        d = float("inf")
        for st in self.inputs.values():
            if st.spec.timeout_s > 0 and not st.stale:
                d = min(d, st.last_arrival + st.spec.timeout_s)
        return d

    def _check_stale(self, now):
        for st in self.inputs.values():
            if st.spec.timeout_s > 0 and not st.stale and now - st.last_arrival > st.spec.timeout_s:
                st.stale = True
                log.warning("input %s stale: nothing on %s for %.2f s", st.name, st.key, now - st.last_arrival)
                self._call(self.logic.on_stale, st.name)

    def _log_reject(self, st, k, err):
        now = time.monotonic()
        if now - self._reject_log_t > 1.0:  # rate-limited, the counters keep the totals
            self._reject_log_t = now
            log.warning("rejected message on %s (%s): %s [%d rejected so far]", st.name, k, err, st.rejected)

    def _call(self, fn, *args):
        """Call a handler (tick, stale, close) and publish what it returns; its time goes to the diagnostics
        (messages go through an input's ``handle``)."""
        t = time.monotonic()
        try:
            out = fn(*args)
            if out:
                for oname, msg in out:
                    self.publish(oname, msg)
        except FatalError:
            raise
        except Exception as e:
            self._handler_failed(fn, e)
        self._latencies.append(time.monotonic() - t)

    def _handler_failed(self, fn, err: Exception):
        if isinstance(err, OutputError):  # not a bad message: a bug in the node
            self._defect(err)
            return
        self._handler_errors += 1
        now = time.monotonic()
        if now - self._error_log_t > 1.0:  # rate-limited; diagnostics carry the count
            self._error_log_t = now
            log.error("handler %s failed (%d errors so far):\n%s", getattr(fn, "__name__", fn),
                      self._handler_errors, traceback.format_exc())

    def _defect(self, err: OutputError):
        """A handler returned what the spec does not allow: a bug in the node, not a bad message."""
        self._defects += 1
        log.error("DEFECT (%d so far): %s", self._defects, err)

    def publish(self, output: str, msg):
        o = self.outputs.get(output) if isinstance(output, str) else None
        if o is None:
            raise output_error(self.spec, output, msg, node_name=self.name)
        if type(msg) is o.schema:
            enc = o.encode
        elif isinstance(msg, o.schema):
            enc = _encode
        else:
            raise output_error(self.spec, output, msg, node_name=self.name)
        o.seq = seq = o.seq + 1
        stamp = 0
        if o.has_header:
            hdr = msg.header
            if type(hdr) is Header or isinstance(hdr, Header):
                hdr.seq = seq
                stamp = hdr.stamp_ns
                if stamp > self._last_stamp:
                    self._last_stamp = stamp
                self._stamp_now = stamp
                o.rate.add(stamp, time.monotonic())
        if self.pace_gate is not None and output in self._pace_streams:
            self.pace_gate.published(stamp, output)  # before the put: its ack may come back before put() returns
        elif self._pace_ack is not None:
            self._pace_ack.published(stamp)
        o.put(enc(msg), attachment=o.pack_att(_ATT_V1, seq, stamp, o.type_bytes))  # = bus.pack_attachment(...)

    def _publish_diagnostics(self, now):
        lat = np.array(self._latencies) if self._latencies else np.zeros(1)
        qd = np.array(self._queue_delays) if self._queue_delays else np.zeros(1)
        self._latencies, self._queue_delays = [], []
        streams, level, notes = [], 0, []
        if self._ticks_skipped:
            level, notes = 1, notes + [f"{self._ticks_skipped} late ticks skipped"]
        with self._lock:
            for st in self.inputs.values():
                streams.append(StreamStats(name=st.name, key=st.key, received=st.received, dropped=st.dropped,
                                           rejected=st.rejected, gaps=st.gaps, stale=st.stale, queued=len(st.queue)))
                if st.stale:
                    level, notes = max(level, 1), notes + [f"{st.name} stale"]
        for o in self.outputs.values():
            streams.append(StreamStats(name=o.name, direction="out", key=o.key, published=o.seq))
        if self._handler_errors:
            level, notes = 2, notes + [f"{self._handler_errors} handler errors"]
        if self._defects:
            level, notes = 2, notes + [f"{self._defects} output defects"]
        if self.pace_gate is not None:
            ps = self.pace_gate.summary()
            by = sorted(((v, k) for k, v in ps["wait_s_by_node"].items() if v >= 0.0005), reverse=True)
            notes.append(f"paced: {ps['waits']} waits, {ps['wait_s']:.3f} s"
                         + (" (" + ", ".join(f"{k} {v:.3f} s" for v, k in by) + ")" if by else ""))
            if ps["dropped_now"]:
                notes.append("not waiting for " + ", ".join(f"{k} ({v})" for k, v in ps["dropped_now"].items()))
            if ps["degraded"]:
                level = max(level, 1)
                notes.append("run degraded")
        self._diag_seq += 1
        d = Diagnostics(header=Header(stamp_ns=self._last_stamp, seq=self._diag_seq, frame_id=""),
                        node=self.name, level=level, message="; ".join(notes), uptime_s=now - self.t0,
                        streams=streams, latency_p50_s=float(np.percentile(lat, 50)),
                        latency_p99_s=float(np.percentile(lat, 99)), latency_max_s=float(lat.max()),
                        queue_delay_p99_s=float(np.percentile(qd, 99)), queue_delay_max_s=float(qd.max()),
                        ticks_skipped=self._ticks_skipped)
        self._diag_pub.put(schemas.encode(d), attachment=bus.pack_attachment(schemas.type_name(Diagnostics), self._diag_seq,
                                                                              self._last_stamp))
        r = self.rate_report(now)
        self._rates_pub.put(schemas.encode(r), attachment=bus.pack_attachment("pbd.RateReport/1", self._diag_seq,
                                                                              self._last_stamp))

    #: an unpaced input that dropped more than this fraction of what it received is flagged short
    DROP_THRESHOLD = 0.05

    def rate_report(self, now: float) -> schemas.RateReport:
        """Declared and achieved rates (sim time, wall time) of every stream, the node's rtf, shortfalls."""
        paced_node = self._pace_ack is not None
        streams, notes, lo, hi, w0, w1 = [], [], None, None, None, None
        for o in self.outputs.values():
            m = o.rate
            declared = _declared_hz(o.spec, self.params)
            paced = paced_node or o.name in self._pace_streams
            sim_hz = m.sim_hz()
            short = bool(paced and declared > 0 and m.n > 1 and sim_hz < 0.95 * declared)
            if short:
                notes.append(f"{o.name}: {sim_hz:.1f} Hz of sim time, declared {declared:g}")
            streams.append(schemas.StreamRate(name=o.name, direction="out", key=o.key, declared_hz=declared,
                                              sim_hz=sim_hz, wall_hz=m.wall_hz(), count=o.seq, paced=paced,
                                              short=short))
            if m.n:
                lo, hi = min(lo, m.first_ns) if lo is not None else m.first_ns, max(hi or 0, m.last_ns)
                w0 = min(w0, m.first_wall) if w0 is not None else m.first_wall
                w1 = max(w1 or 0.0, m.last_wall)
        with self._lock:
            for st in self.inputs.values():
                m = st.rate
                paced = st.name in self._pace_inputs
                frac = st.dropped / st.received if st.received else 0.0
                # a paced never-drop input must not drop at all; a `latest` one keeps the newest by design (the
                # clock may publish a stream of every tick once more before the gate waits: pbd/pacing.py), so
                # its drops are counted as an unpaced input's are
                short = bool(st.dropped > 0 if paced and st.spec.policy == "all" else frac > self.DROP_THRESHOLD)
                if short:
                    notes.append(f"{st.name}: dropped {st.dropped} of {st.received}")
                streams.append(schemas.StreamRate(name=st.name, direction="in", key=st.key, sim_hz=m.sim_hz(),
                                                  wall_hz=m.wall_hz(), count=st.received, dropped=st.dropped,
                                                  paced=paced, short=short))
        sim_s = (hi - lo) * 1e-9 if lo is not None else 0.0
        wall_s = (w1 - w0) if w0 is not None else 0.0
        degraded = bool(self.pace_gate is not None and self.pace_gate.degraded)
        if degraded:
            notes.append("pacing: " + self.pace_gate.drop_notes())
        return schemas.RateReport(header=Header(stamp_ns=self._last_stamp), node=self.name, sim_s=sim_s,
                                  wall_s=wall_s, rtf=sim_s / wall_s if wall_s > 0 else 0.0, streams=streams,
                                  degraded=degraded or any(x.short for x in streams), notes="; ".join(notes))

    def publish_log(self, level: int, text: str):
        self._log_seq += 1
        m = Log(header=Header(stamp_ns=self._last_stamp, seq=self._log_seq), node=self.name, level=level, text=text)
        try:
            self._log_pub.put(schemas.encode(m), attachment=bus.pack_attachment("pbd.Log/1", self._log_seq,
                                                                                 self._last_stamp))
        except Exception:
            pass

    def stop(self):
        """Ask the worker to stop (any thread, or a signal handler)."""
        self._stop.set()
        if self._bell is not None:
            self._bell.ring_now()
        with self._cv:
            self._cv.notify_all()

    def shutdown(self):
        logging.getLogger().removeHandler(self._log_handler)
        for s in getattr(self, "_pace_subs", ()):
            try:
                s.undeclare()
            except Exception:
                pass
        for s in self._subs:
            try:
                s.undeclare()  # closes the input's channel: its receiver thread returns
            except Exception:
                pass
        for t in self._rx:
            if t.is_alive() and t is not threading.current_thread():
                t.join(1.0)
        if self._bell is not None:
            self._bell.close()
        try:
            self._alive.undeclare()
        except Exception:
            pass
        try:
            self.session.close()
        except Exception:
            pass


class _BusLogHandler(logging.Handler):
    def __init__(self, runner: NodeRunner):
        super().__init__(logging.INFO)
        self.runner = runner

    def emit(self, record):
        if record.name.startswith("zenoh"):
            return
        self.runner.publish_log(record.levelno, self.format(record))


# ---------------------------------------------------------------- process entry

CONFIG_ENV = "PBD_NODE_CONFIG"


def main(argv=None):
    """Entry point of a node process: ``python -m pbd.engine`` with $PBD_NODE_CONFIG
    (JSON: type, name, cell, cell_section, params, inputs, run) set by the launcher."""
    from .pipeline import load_spec

    cfg = json.loads(os.environ[CONFIG_ENV])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    stop_requested = threading.Event()
    runner = None

    def on_signal(signum, frame):  # installed before the liveliness token exists: no window for a default kill
        stop_requested.set()
        if runner is not None:
            runner.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    spec = load_spec(cfg["type"])
    runner = NodeRunner(spec, cfg["name"], cfg["cell"], cfg.get("params"), cfg.get("inputs"),
                        cell_section=cfg.get("cell_section"), run=cfg.get("run"), pace=cfg.get("pace"))
    if stop_requested.is_set():
        runner.stop()
    try:
        runner.run()
    except FatalError as e:
        log.error("fatal: %s", e)
        runner.shutdown()
        sys.exit(1)
    sys.exit(0)


if __name__ == "__main__":
    # run the imported module's main, not this __main__ copy, so that its classes are the ones others import
    from pbd.engine import main as _main

    _main()
