"""The in-process executor: a pipeline's nodes run in one thread, paced, deterministic, with no bus and no clock.

``pbd launch`` runs each node as its own process over Zenoh; :class:`InProcRun` runs the same node logic (the
classes :mod:`pbd.engine` runs, built by ``NodeSpec.make_logic`` with the pipeline's parameters and one shared cell)
wired by the same source resolution (``bus.resolve_source``, zenoh's key-expression intersection), with the
semantics of a paced run (DESIGN rule 10) taken to the limit: every node is paced.

One step (:meth:`InProcRun.step`):

1. the clock node ticks (the pipeline's ``paced.clock``, else its one ticking node without inputs, else the one
   the caller names with ``clock=``): sim time moves to the newest stamp it published (or one tick period on);
2. everything published is delivered before the sim moves on: in passes over the nodes (pipeline order), each
   node takes what is queued for it, merged in publish order; an ``all`` input gets every message, a ``latest``
   input only the newest ``queue`` messages of each stream that arrived since it last took them (the others are
   counted as dropped); what the handlers publish is queued in turn, until nothing is left;
3. other nodes' tick handlers run at their ``tick_hz`` in sim time (< 0: once per clock tick), then their
   outputs are delivered;
4. an input with a ``timeout_s`` that heard nothing for that long in sim time gets ``on_stale`` once (until a
   message comes again).

Time is only the stamps of the messages, so two runs with one seed publish the same messages in the same order
(figures nodes measure in wall time, such as a planner's planning time, differ). A node's handler that raises is
logged and counted (as the engine does); :class:`pbd.contract.FatalError` ends the run.

Records: every published message goes to ``on_record(key, stamp_ns, msg)`` and, with ``record=RUN_DIR``, to the
pipeline's recorder logic (a sink whose spec switch is ``record``: the same MCAP writer and metadata a process run
writes; log time = sim time). Other sinks (the rerun mirror) are left out. Messages are shared between nodes, not
copied: a node must not change a message it received.

    run = InProcRun("pipelines/cell.yaml", overrides=["sim_robot.seed=1"], record="recordings/x")
    run.run_for(2.0)                       # s of sim time
    run.inject("operator/command", cmd)    # publish as if from outside (pbd/<cell>/operator/command)
    run.run_until(lambda r: ..., max_sim_s=120)
    run.close()
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import time
from typing import Any, Callable, Iterable

import schemas
from schemas import Header

from . import bus
from .contract import FatalError, OutputError, RawSample, RunContext
from .mcap_io import key_matches
from .pipeline import Pipeline, load

log = logging.getLogger("pbd.inproc")

Record = Callable[[str, int, Any], None]


class InProcError(RuntimeError):
    """The pipeline cannot run in process (no clock node), or a node ended the run (FatalError)."""


@dataclasses.dataclass
class _In:
    """One input of one node: its key expression, policy, queue, staleness."""

    name: str
    key: str
    policy: str
    keep: int
    timeout_ns: int
    wildcard: bool
    handler: Callable
    last_ns: int = 0
    stale: bool = False
    received: int = 0
    dropped: int = 0
    handled: int = 0


class _Node:
    def __init__(self, name: str, spec, logic, inputs: list[_In], tick_ns: int | None):
        self.name, self.spec, self.logic, self.inputs = name, spec, logic, inputs
        self.tick_ns = tick_ns  # None: no ticks; 0: every clock tick; > 0: period in sim time
        self.next_tick_ns: int | None = None
        self.queue: list = []  # (gseq, input, key, msg)
        self.latest: dict[tuple[str, str], int] = collections.Counter()  # queued per (input, key) of latest inputs
        self.own_prefix = ""
        self.seq: dict[str, int] = collections.Counter()
        self.errors = 0
        self.defects = 0
        self.busy_s = 0.0  # wall time in its handlers (where a run's time goes)
        self.cpu_s = 0.0  # CPU time of this thread in them (holds on a loaded machine, where wall time stretches)
        self.calls = 0


def _tick_ns(spec, params) -> int | None:
    hz = getattr(params, "tick_hz", spec.tick_hz)
    if not hz:
        return None
    return 0 if hz < 0 else max(1, int(round(1e9 / hz)))


class InProcRun:
    """A pipeline run in this process (see the module docstring).

    ``pipeline``: a path or a loaded :class:`pbd.pipeline.Pipeline`; ``overrides``: ``node.param=value`` as
    ``pbd launch --set``; ``skip``: nodes left out (their inputs stay unfed, their outputs unpublished);
    ``record``: a run folder for the pipeline's recorder (None: no MCAP); ``on_record``: a callable given every
    published message ``(key, stamp_ns, msg)``; ``clock``: the clock node (default: see the module docstring).
    """

    def __init__(self, pipeline: str | Pipeline, overrides: Iterable[str] = (), skip: Iterable[str] = (),
                 record: str | os.PathLike | None = None, on_record: Record | None = None, clock: str | None = None):
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.p = pipeline if isinstance(pipeline, Pipeline) else load(str(pipeline), overrides=list(overrides))
        if isinstance(pipeline, Pipeline) and overrides:
            raise ValueError("overrides apply to a pipeline path; a loaded Pipeline has its values already")
        self.cell_name = self.p.cell
        self.on_record = on_record
        self.now_ns = 0
        self.started = False
        self.ticks = 0
        self.fatal: str = ""
        self._gseq = 0
        self._subs: dict[str, list[tuple[_Node, _In]]] = {}
        self._extra_seq: dict[str, int] = collections.Counter()
        self._recorder = None
        self.clock = None
        self._clock_stamp = -1
        self.wall_s = {"build": 0.0, "run": 0.0, "record": 0.0}
        t0 = time.perf_counter()
        skip = set(skip)
        unknown = skip - set(self.p.nodes)
        if unknown:
            raise ValueError(f"skip names nodes not in {self.p.path}: {sorted(unknown)}")
        params_json = json.dumps({k: dataclasses.asdict(v.spec.make_params(v.params)) for k, v in self.p.nodes.items()},
                                 default=str)
        cell = None
        if any(c.spec.needs_cell is True or (c.spec.needs_cell and self.p.cell_section is not None)
               for k, c in self.p.nodes.items() if k not in skip):
            from .contract import build_cell

            cell = build_cell(self.p.cell_section if self.p.cell_section is not None else self.p.cell)
        self.cell = cell
        self.nodes: dict[str, _Node] = {}
        for name, cfg in self.p.nodes.items():
            spec = cfg.spec
            if name in skip:
                continue
            if spec.sink:
                if spec.switch == "record" and record is not None:
                    self._recorder = self._make_recorder(cfg, str(record), params_json)
                continue  # the rerun mirror and other sinks: not in process
            params = spec.make_params(cfg.params, f"node '{name}': ")
            logic = spec.make_logic(params, cell=cell if spec.needs_cell else None, node_name=name,
                                    cell_name=self.cell_name,
                                    run=RunContext(pipeline=self.p.name, pipeline_yaml=self.p.text,
                                                   params_json=params_json))
            ins = []
            for iname, ispec in spec.inputs.items():
                src = cfg.inputs.get(iname, ispec.source)
                if not src:
                    continue
                key = bus.resolve_source(self.cell_name, src)
                ins.append(_In(iname, key, ispec.policy, ispec.queue, int(round(ispec.timeout_s * 1e9)),
                               "*" in key, logic.handler(iname)))
            n = _Node(name, spec, logic, ins, _tick_ns(spec, params))
            n.own_prefix = f"pbd/{self.cell_name}/{name}/"
            self.nodes[name] = n
        self.clock = self._find_clock(clock)
        self._order = [n for n in self.nodes.values()]
        self._tickers = [n for n in self._order if n.tick_ns is not None and n is not self.clock]
        self._stale_inputs = [(n, i) for n in self._order for i in n.inputs if i.timeout_ns > 0]
        self.wall_s["build"] = time.perf_counter() - t0

    # ------------------------------------------------------------ set-up
    def _find_clock(self, name: str | None) -> _Node:
        if name is None and self.p.pacing is not None:
            name = self.p.pacing.clock
        if name is None:
            sources = [n for n in self.nodes.values() if n.tick_ns is not None and not n.inputs]
            if len(sources) == 1:
                name = sources[0].name
        if name is None or name not in self.nodes:
            raise InProcError(f"{self.p.path}: no clock node to run in process (name one: clock=...; the "
                              f"pipeline's paced.clock, or its one ticking node without inputs)")
        n = self.nodes[name]
        if n.tick_ns is None:
            raise InProcError(f"{self.p.path}: clock node {name!r} does not tick")
        return n

    def _make_recorder(self, cfg, run_dir: str, params_json: str):
        from .pipeline import repo_root
        from .runs import git_revision

        run = RunContext(run_dir=os.path.abspath(run_dir), pipeline=self.p.name, pipeline_yaml=self.p.text,
                         git_rev=git_revision(repo_root()), params_json=params_json)
        return cfg.spec.make_logic(cfg.params, node_name=cfg.name, cell_name=self.cell_name, run=run)

    def _subscribers(self, key: str) -> list[tuple[_Node, _In]]:
        subs = self._subs.get(key)
        if subs is None:
            subs = self._subs[key] = [(n, i) for n in self._order for i in n.inputs
                                      if not (i.wildcard and key.startswith(n.own_prefix)) and key_matches(i.key, key)]
        return subs

    # ------------------------------------------------------------ publishing and delivery
    def _publish(self, node: _Node | None, key: str, msg, stream: str = "") -> None:
        hdr = getattr(msg, "header", None)
        seqs = node.seq if node is not None else self._extra_seq
        s = seqs[key] = seqs[key] + 1
        stamp = 0
        if isinstance(hdr, Header):
            hdr.seq = s
            stamp = hdr.stamp_ns
            if node is self.clock and stamp > self._clock_stamp:
                self._clock_stamp = stamp
        if self.on_record is not None:
            self.on_record(key, stamp, msg)
        if self._recorder is not None:
            t = time.perf_counter()
            sample = RawSample(key, schemas.encode(msg), schemas.type_name(type(msg)), s, stamp, self.now_ns)
            self._recorder.handle("streams", sample)
            self.wall_s["record"] += time.perf_counter() - t
        self._gseq += 1
        g = self._gseq
        for n, i in self._subscribers(key):
            i.received += 1
            if i.policy == "latest":
                k = (i.name, key)
                c = n.latest[k]
                if c >= i.keep:  # that stream's oldest queued message of this input gives way
                    for j, it in enumerate(n.queue):
                        if it[1] is i and it[2] == key:
                            del n.queue[j]
                            break
                    i.dropped += 1
                else:
                    n.latest[k] = c + 1
            n.queue.append((g, i, key, msg))

    def _emit(self, node: _Node, out) -> None:
        for oname, m in out or ():
            o = node.spec.outputs.get(oname) if isinstance(oname, str) else None
            if o is None or not isinstance(m, o.schema):
                from .contract import output_error

                node.defects += 1
                log.error("DEFECT in %s: %s", node.name, output_error(node.spec, oname, m, node_name=node.name))
                continue
            self._publish(node, f"pbd/{self.cell_name}/{node.name}/{oname}", m, oname)

    def _call(self, node: _Node, fn, *args) -> None:
        t, c = time.perf_counter(), time.thread_time()
        try:
            out = fn(*args)
            if out:
                self._emit(node, out)
        except FatalError as e:
            self.fatal = f"{node.name}: {e}"
            raise InProcError(f"node {node.name} ended the run: {e}") from e
        except OutputError as e:
            node.defects += 1
            log.error("DEFECT in %s: %s", node.name, e)
        except Exception:
            node.errors += 1
            log.exception("handler of %s failed (%d errors so far)", node.name, node.errors)
        node.busy_s += time.perf_counter() - t
        node.cpu_s += time.thread_time() - c
        node.calls += 1

    def _drain(self) -> None:
        """Deliver everything queued, and what that publishes, until nothing is left."""
        busy = True
        while busy:
            busy = False
            for n in self._order:
                if not n.queue:
                    continue
                busy = True
                items, n.queue = n.queue, []
                n.latest.clear()
                for _g, i, _key, msg in items:
                    i.last_ns = self.now_ns
                    if i.stale:
                        i.stale = False
                    i.handled += 1
                    self._call(n, i.handler, msg)

    # ------------------------------------------------------------ the step
    def step(self) -> int:
        """One clock tick and everything it causes; returns the sim time (ns)."""
        t0 = time.perf_counter()
        c = self.clock
        self._clock_stamp = -1
        self._call(c, c.logic.on_tick)
        newest = self._clock_stamp
        self.ticks += 1
        if newest > self.now_ns:
            self.now_ns = newest
        elif newest < 0 and c.tick_ns:  # it published no stamp: one period on
            self.now_ns += c.tick_ns
        if not self.started:
            self.started = True
            for n, i in self._stale_inputs:
                i.last_ns = self.now_ns
            for n in self._tickers:
                n.next_tick_ns = self.now_ns + (n.tick_ns or 0)
        self._drain()
        for n in self._tickers:
            if n.tick_ns == 0:
                self._call(n, n.logic.on_tick)
                continue
            fired = 0
            while n.next_tick_ns <= self.now_ns and fired < 100:
                self._call(n, n.logic.on_tick)
                n.next_tick_ns += n.tick_ns
                fired += 1
            if fired == 100:
                n.next_tick_ns = self.now_ns + n.tick_ns
        self._drain()
        for n, i in self._stale_inputs:
            if not i.stale and self.now_ns - i.last_ns > i.timeout_ns:
                i.stale = True
                self._call(n, n.logic.on_stale, i.name)
        self._drain()
        self.wall_s["run"] += time.perf_counter() - t0
        return self.now_ns

    def inject(self, where: str, msg) -> None:
        """Publish ``msg`` from outside the pipeline: ``where`` is ``node/stream`` (under this cell) or a full
        key ``pbd/<cell>/...``; delivered at once. Stamp it yourself (``header(run.now_ns)``)."""
        key = where if where.startswith("pbd/") else bus.key(self.cell_name, *where.split("/", 1))
        self._publish(None, key, msg)
        self._drain()

    def run_for(self, sim_s: float) -> int:
        """Step until ``sim_s`` more seconds of sim time have passed (from 0 before the first step)."""
        end = self.now_ns + int(round(sim_s * 1e9))
        while self.now_ns < end:
            self.step()
        return self.now_ns

    def run_until(self, done: Callable[["InProcRun"], bool], max_sim_s: float) -> bool:
        """Step until ``done(self)`` (checked after every step) or ``max_sim_s`` more seconds of sim time; True
        if ``done``."""
        if not self.started:
            self.step()
        end = self.now_ns + int(round(max_sim_s * 1e9))
        while self.now_ns < end:
            if done(self):
                return True
            self.step()
        return bool(done(self))

    def logic(self, node: str):
        """The logic instance of ``node`` (to inspect its state)."""
        return self.nodes[node].logic

    def close(self) -> dict:
        """Close every node (their ``close`` outputs delivered), then the recorder; returns :meth:`figures`."""
        for n in self._order:
            try:
                self._call(n, n.logic.close)
            except InProcError:
                pass
        self._drain()
        if self._recorder is not None:
            rec, self._recorder = self._recorder, None
            rec.handle_close()
        return self.figures()

    def figures(self) -> dict:
        """Where the time went: wall s (``busy_s``) and this thread's CPU s (``cpu_s``) per node's handlers and in
        total, sim s, ticks, drops, errors."""
        sim_s = self.now_ns * 1e-9
        run = self.wall_s["run"]
        return {"sim_s": sim_s, "ticks": self.ticks, "wall_s": dict(self.wall_s),
                "rtf": sim_s / run if run > 0 else 0.0,
                "nodes": {n.name: {"busy_s": round(n.busy_s, 4), "cpu_s": round(n.cpu_s, 4), "calls": n.calls,
                                   "errors": n.errors,
                                   "defects": n.defects,
                                   "dropped": {i.name: i.dropped for i in n.inputs if i.dropped}}
                          for n in self._order},
                "fatal": self.fatal}


__all__ = ["InProcRun", "InProcError"]
