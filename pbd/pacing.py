"""Pacing: sim time that never outruns the nodes a pipeline names as paced (DESIGN.md rule 10).

No Zenoh here: the engine feeds these objects what arrives on the bus and asks them what to do, so the protocol
is tested on its own (tests/test_pacing.py).

The protocol
------------
* The clock node (the sim) publishes as usual. Its outputs that paced nodes read are its *paced streams*.
* Each paced node acknowledges, after its handler has returned (outputs published), the newest stamp among
  the input messages it has handled (it never goes back: see :class:`AckState`): a small ``pbd.Ack`` on ``pbd/<cell>/<node>/pace/ack`` (``handled_ns``), sent by
  the engine, never by node logic, at most one per handled batch. It also carries ``out_ns``, the stamp of the
  newest message the node published, so that a paced node reading another paced node (camera -> perception)
  is waited for too.
* Before a tick that moves sim time on from t, the clock asks :meth:`PaceGate.ready`: every live paced node
  must have acknowledged the newest message it is due that is stamped at or before ``t - lag`` (``lag`` = one
  control period, the sim time of one tick). So a frame due at sim time s is handled by its paced consumers
  before the sim moves past s + one control period, and the consumers work while the sim steps the next tick.
  "Due to node P" means: the newest stamp published by P's upstreams (the clock's paced streams, or another
  paced node's ``out_ns``), after P joined.
* When the machine keeps up the acknowledgement is there before the next tick is due: pacing costs one small
  message per handled input and a dictionary lookup per tick. When it does not, the tick waits (the engine
  sleeps on its condition variable until an ack arrives), so sim time runs slower than real time: ``rtf`` is
  an upper bound, and the clock does not burst to catch up afterwards.
* A paced node whose liveliness token goes, or which leaves the clock waiting for ``timeout_s`` of wall time
  (``start_timeout_s`` for its first message, which may build a renderer), is dropped from the wait set: the
  gate says so (:meth:`PaceGate.events`, :attr:`PaceGate.dropped`), the clock's diagnostics warn and the run is
  marked degraded. A node that was never alive is waited for at most ``start_timeout_s`` from the gate's start.
  When a dropped node comes back (liveliness again, or a fresh ack after silence) it rejoins: it is due only
  what is published from then on, and pacing resumes.
* The clock publishes a paced stream's message only after the gate let its tick go, so a paced `latest` input
  of one slot never drops, while its node is in the wait set, a stream the clock publishes at most every other
  tick (the camera's scene state; the test of that in tests/test_pacing.py replays a loaded machine event by
  event). Of a stream published every tick (the sim's clock and joint states) the node may find two samples
  waiting, as the gate waits for the one a control period old only: a `latest` input of one slot keeps the
  newer (counted as a drop, as an unpaced input's), a never-drop input handles both.
* Stamps that go back (the sim restarted) are handled on both sides: an ack stamped later than anything the
  gate published is from a previous run of the clock and is ignored; an :class:`AckState` whose input stamps
  go back starts over.

Wall time enters only as the liveness timeout, passed in as ``now`` (monotonic seconds) by the engine.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

__all__ = ["AckState", "PaceConfig", "PaceGate", "PacedNode", "ack_key", "ACK_STREAM"]

ACK_STREAM = "pace/ack"


def ack_key(cell: str, node: str) -> str:
    """The key a paced node acknowledges on: ``pbd/<cell>/<node>/pace/ack``."""
    return f"pbd/{cell}/{node}/{ACK_STREAM}"


@dataclass(frozen=True)
class PaceConfig:
    """What the launcher tells the clock node: ``nodes`` maps each paced node to its upstreams (the clock's own
    name, or other paced nodes), ``streams`` are the clock's outputs the paced nodes read, ``timeout_s`` the
    wall time a paced node may leave the clock waiting (or take to come alive) before it is dropped, ``lag_s``
    the sim-time slack (None: one tick of the clock, learned from its stamps), ``start_timeout_s`` how long the
    clock waits, before its first tick, for a paced node to come alive."""

    clock: str
    nodes: dict[str, tuple[str, ...]]
    streams: tuple[str, ...] = ()
    timeout_s: float = 5.0
    lag_s: float | None = None
    start_timeout_s: float = 60.0
    reads: dict[str, tuple[str, ...]] = field(default_factory=dict)  # node -> the clock's streams it reads (none
    # listed: all of them). A node is due only the stamps of what it reads: a camera reading the scene state at
    # 60 Hz is not due the 250 Hz joint_states a teacher reads

    def __post_init__(self):
        if not self.timeout_s > 0 or not self.start_timeout_s > 0:
            raise ValueError(f"pacing timeout_s and start_timeout_s must be > 0 s, got {self.timeout_s!r}, "
                             f"{self.start_timeout_s!r}")
        if self.lag_s is not None and not self.lag_s >= 0:
            raise ValueError(f"pacing lag_s must be >= 0 s, got {self.lag_s!r}")
        for n, ups in self.nodes.items():
            if n == self.clock:
                raise ValueError(f"the clock node {n!r} cannot be paced by itself")
            for u in ups:
                if u != self.clock and u not in self.nodes:
                    raise ValueError(f"paced node {n!r} reads {u!r}, which is neither the clock nor paced")

    def to_json(self) -> dict:
        return {"clock": self.clock, "nodes": {k: list(v) for k, v in self.nodes.items()},
                "streams": list(self.streams), "timeout_s": self.timeout_s, "lag_s": self.lag_s,
                "start_timeout_s": self.start_timeout_s, "reads": {k: list(v) for k, v in self.reads.items()}}

    @classmethod
    def from_json(cls, d: dict) -> "PaceConfig":
        return cls(clock=d["clock"], nodes={k: tuple(v) for k, v in d["nodes"].items()},
                   streams=tuple(d.get("streams", ())), timeout_s=float(d.get("timeout_s", 5.0)),
                   lag_s=d.get("lag_s"), start_timeout_s=float(d.get("start_timeout_s", 60.0)),
                   reads={k: tuple(v) for k, v in d.get("reads", {}).items()})


@dataclass
class PacedNode:
    """The gate's view of one paced node."""

    name: str
    upstreams: tuple[str, ...]
    live: bool = False
    ever_alive: bool = False
    acked_ns: int = -1  # newest stamp it handled (this run of the clock)
    out_ns: int = -1  # newest stamp it published
    joined_ns: int = -1  # it is due only what was published after this stamp
    dropped_reason: str = ""
    last_reason: str = ""  # why it was last dropped (kept after it rejoins)
    drops: int = 0
    wait_s: float = 0.0  # wall time the clock waited with this node among those it waited for
    outs: deque = field(default_factory=lambda: deque(maxlen=64))  # its published stamps, for downstream nodes


class PaceGate:
    """The clock's side: may the sim step on? Thread-safe (acks and liveliness arrive on zenoh's threads)."""

    def __init__(self, cfg: PaceConfig, now: float):
        self.cfg = cfg
        self.timeout_s = cfg.timeout_s
        self._lag_ns = None if cfg.lag_s is None else int(round(cfg.lag_s * 1e9))
        self._last_tick_ns: int | None = None
        self._lock = threading.Lock()
        self.nodes = {n: PacedNode(n, ups) for n, ups in cfg.nodes.items()}
        self._pubs: deque = deque(maxlen=256)  # stamps of the clock's paced publications, increasing
        self._pubs_by: dict[str, deque] = {}  # the same per stream (when the clock names it)
        self._published_max = -1
        self._t_start = now
        self._blocked_since: float | None = None
        self._blocked_on: list[PacedNode] = []  # whom the last blocked attempt waited for
        self._blocked_at = 0.0  # and when
        self._events: list[tuple[str, str, str]] = []
        self.waits = 0  # ticks that had to wait
        self.wait_s = 0.0  # wall time spent waiting
        self.ignored_acks = 0  # acks from a previous run of the clock
        self.degraded = False

    # -- what the engine feeds in
    def published(self, stamp_ns: int, stream: str | None = None) -> None:
        """The clock published a message on a paced stream (``stream``: its name, None: not said), stamped
        ``stamp_ns``."""
        with self._lock:
            if self._pubs and stamp_ns < self._pubs[-1]:  # restarted within this gate: start the record over
                self._pubs.clear()
                for q in self._pubs_by.values():
                    q.clear()
            if not self._pubs or stamp_ns > self._pubs[-1]:
                self._pubs.append(stamp_ns)
            if stream is not None:
                q = self._pubs_by.setdefault(stream, deque(maxlen=256))
                if not q or stamp_ns > q[-1]:
                    q.append(stamp_ns)
            self._published_max = max(self._published_max, stamp_ns)

    def ticked(self, stamp_ns: int) -> None:
        """The clock ticked to sim time ``stamp_ns``: one control period is learned from consecutive ticks."""
        with self._lock:
            if self._last_tick_ns is not None and self.cfg.lag_s is None and stamp_ns > self._last_tick_ns:
                self._lag_ns = stamp_ns - self._last_tick_ns
            self._last_tick_ns = stamp_ns

    def on_ack(self, node: str, handled_ns: int, out_ns: int, now: float) -> None:
        """A paced node acknowledged: it has handled everything up to ``handled_ns`` and published up to
        ``out_ns``."""
        with self._lock:
            p = self.nodes.get(node)
            if p is None:
                return
            if handled_ns > self._published_max and handled_ns > self._upstream_max(p):
                self.ignored_acks += 1  # from the future: the clock restarted since
                return
            p.acked_ns = handled_ns
            if out_ns > p.out_ns or (p.outs and out_ns < p.outs[-1]):
                if p.outs and out_ns < p.outs[-1]:
                    p.outs.clear()
                p.outs.append(out_ns)
            p.out_ns = out_ns
            if not p.live and p.dropped_reason.startswith("silent") and p.ever_alive:
                self._join(p, f"{node} acknowledges again: pacing resumes")

    def on_alive(self, node: str, alive: bool, now: float) -> None:
        """Liveliness of a paced node appeared (``alive``) or went."""
        with self._lock:
            p = self.nodes.get(node)
            if p is None:
                return
            if alive:
                p.ever_alive = True
                if not p.live:
                    self._join(p, f"{node} is alive: paced" + (" again, pacing resumes" if p.drops else ""))
            elif p.live:
                self._drop(p, "liveliness lost")

    # -- what the engine asks
    def lag_ns(self) -> int:
        return self._lag_ns or 0

    def ready(self, t_ns: int, now: float) -> bool:
        """May the clock tick on from sim time ``t_ns``? Drops nodes whose timeout passed (then True for them).
        Counts the waits: call it once per attempt, and :meth:`resumed` when a blocked tick goes ahead."""
        with self._lock:
            for p in self._blocked_on:  # the wall time since the last attempt goes to whom it waited for
                p.wait_s += max(0.0, now - self._blocked_at)
            waiting = self._waiting_for(t_ns, now)
            if waiting:
                if self._blocked_since is None:
                    self._blocked_since = now
                    self.waits += 1
                else:
                    # silent too long: timeout_s, or start_timeout_s before its first ack (its first message
                    # may build a renderer); one that never came alive has start_timeout_s from the start
                    blocked = now - self._blocked_since
                    silent = [p for p in waiting if p.live and blocked > (
                        self.timeout_s if p.acked_ns >= 0 or p.drops else self.cfg.start_timeout_s)]
                    for p in silent:
                        self._drop(p, f"silent: no acknowledgement for {blocked:.1f} s")
                    if silent:
                        waiting = self._waiting_for(t_ns, now)
            if not waiting and self._blocked_since is not None:
                self.wait_s += now - self._blocked_since
                self._blocked_since = None
            self._blocked_on, self._blocked_at = waiting, now
            return not waiting

    def waiting_for(self, t_ns: int, now: float) -> list[str]:
        """Names of the paced nodes the clock would wait for at sim time ``t_ns``."""
        with self._lock:
            return [p.name for p in self._waiting_for(t_ns, now)]

    def events(self) -> list[tuple[str, str, str]]:
        """(level "info"/"warning", node, text) since the last call: joins, drops, resumptions."""
        with self._lock:
            ev, self._events = self._events, []
            return ev

    @property
    def dropped(self) -> dict[str, str]:
        """Paced nodes now out of the wait set, with the reason."""
        with self._lock:
            return {p.name: p.dropped_reason for p in self.nodes.values() if not p.live and p.dropped_reason}

    def drop_notes(self) -> str:
        """Every paced node dropped so far: how often, why (last), and whether it is back."""
        with self._lock:
            return "; ".join(f"{p.name} dropped {p.drops}x (last: {p.last_reason}; "
                             f"{'back' if p.live else 'still out'})" for p in self.nodes.values() if p.drops)

    def summary(self) -> dict:
        """JSON figures: waits, wall time waited (``wait_s_by_node``: the wall time each node was among those
        waited for; several at once each get it), drops per node, degraded."""
        with self._lock:
            return {"paced": sorted(self.nodes), "waits": self.waits, "wait_s": round(self.wait_s, 6),
                    "wait_s_by_node": {p.name: round(p.wait_s, 6) for p in self.nodes.values()},
                    "drops": {p.name: p.drops for p in self.nodes.values()},
                    "dropped_now": {p.name: p.dropped_reason for p in self.nodes.values()
                                    if not p.live and p.dropped_reason},
                    "ignored_acks": self.ignored_acks, "degraded": self.degraded,
                    "lag_ns": self._lag_ns or 0}

    # -- internals (lock held)
    def _upstream_max(self, p: PacedNode) -> int:
        m = -1
        for u in p.upstreams:
            if u != self.cfg.clock and u in self.nodes and self.nodes[u].outs:
                m = max(m, max(self.nodes[u].outs))
        return m

    def _due(self, p: PacedNode, limit_ns: int) -> int:
        """The newest stamp due to ``p`` at or before ``limit_ns`` and after it joined; -1 if none."""
        due = -1
        for u in p.upstreams:
            if u == self.cfg.clock:
                reads = self.cfg.reads.get(p.name)
                lists = [self._pubs_by.get(r, ()) for r in reads] if reads and self._pubs_by else [self._pubs]
            else:
                lists = [self.nodes[u].outs if u in self.nodes else ()]
            for stamps in lists:
                for s in reversed(stamps):
                    if s <= limit_ns:
                        if s > p.joined_ns:
                            due = max(due, s)
                        break
        return due

    def _waiting_for(self, t_ns: int, now: float) -> list[PacedNode]:
        limit = t_ns - (self._lag_ns or 0)
        out = []
        for p in self.nodes.values():
            if not p.live:
                if not p.ever_alive and not p.dropped_reason:
                    if now - self._t_start <= self.cfg.start_timeout_s:
                        out.append(p)  # not up yet: the sim does not start without it...
                    else:  # ...for long
                        self._drop(p, f"never came alive within {self.cfg.start_timeout_s:g} s")
                continue
            due = self._due(p, limit)
            if due >= 0 and p.acked_ns < due:
                out.append(p)
        return out

    def _join(self, p: PacedNode, text: str) -> None:
        p.live = True
        # due only what is published from now on (a restarted node never saw the rest)
        p.joined_ns = max([self._pubs[-1]] if self._pubs else [-1]) if p.drops or p.dropped_reason else -1
        p.acked_ns = max(p.acked_ns, p.joined_ns) if p.joined_ns >= 0 else p.acked_ns
        p.dropped_reason = ""
        self._events.append(("info", p.name, text))

    def _drop(self, p: PacedNode, reason: str) -> None:
        p.live = False
        p.dropped_reason = p.last_reason = reason
        p.drops += 1
        self.degraded = True
        self._events.append(("warning", p.name, f"pacing: stopped waiting for {p.name} ({reason}); run degraded"))


class AckState:
    """The paced node's side: what to acknowledge after a handled batch (the engine publishes it).

    ``handled_ns`` is the newest stamp handled on any paced input and ``out_ns`` the newest published: both only
    grow while the clock runs. A node with several paced inputs (fusion_ik: the robot's joint states and the
    glove's frames) handles them in arrival order, so a frame stamped a little before the joint state it follows
    is normal, not a restart: were the ack to go back with it, the clock would wait for a stamp the node has
    already handled, and nothing more would come to make it ack again (the sim holds until ``timeout_s``). The
    clock restarted when one input's own stamps go back (each input is handled in publish order)."""

    def __init__(self):
        self.handled_ns = -1
        self.out_ns = -1
        self._sent: tuple[int, int] | None = None
        self._last: dict = {}  # input -> its newest handled stamp
        self.restarts = 0  # times the input stamps went back (the clock restarted)

    def handled(self, stamp_ns: int, stream=None) -> None:
        """A message stamped ``stamp_ns`` on input ``stream`` (None: the node's only one) was handled (its outputs
        published)."""
        last = self._last.get(stream)
        if last is not None and stamp_ns < last:  # this input's stamps went back: the clock restarted
            self.restarts += 1
            self._last.clear()
            self.handled_ns = self.out_ns = -1
        self._last[stream] = stamp_ns
        self.handled_ns = max(self.handled_ns, stamp_ns)

    def published(self, stamp_ns: int) -> None:
        """The node published a message stamped ``stamp_ns``."""
        self.out_ns = max(self.out_ns, stamp_ns)

    def due(self) -> tuple[int, int] | None:
        """(handled_ns, out_ns) to send now, or None if nothing changed since the last one."""
        if self.handled_ns < 0:
            return None
        cur = (self.handled_ns, self.out_ns)
        if cur == self._sent:
            return None
        self._sent = cur
        return cur
