"""Replay of recorded runs.

* :class:`Replayer` republishes recorded streams into a running cell with their
  original timing (log time), scaled by ``rate`` or as fast as possible, over
  a window, optionally looping. Recorded keys ``pbd/<rec_cell>/<node>/<stream>``
  are republished as ``pbd/<cell>/<node>/<stream>``; sequence numbers and sim
  stamps are kept, so receivers count gaps exactly as in the original run.
* :func:`run_through` is regression mode: it feeds a node's recorded inputs to
  a fresh instance of its logic (no Zenoh) and compares the outputs with the
  recorded ones within each output's declared tolerance.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import threading
import time

import schemas

from . import bus
from .mcap_io import key_matches, read_messages, read_metadata, resolve_files
from .seqacct import SeqTracker


def _remap(key: str, cell: str | None) -> str:
    if not cell:
        return key
    parts = key.split("/", 2)
    return f"pbd/{cell}/{parts[2]}" if len(parts) == 3 and parts[0] == "pbd" else key


def _topic_ok(key: str, topics: list[str] | None) -> bool:
    if not topics:
        return True
    return any(key_matches(t, key) or fnmatch.fnmatchcase(key, t) for t in topics)


class Replayer:
    """Republish ``path`` on ``session``. ``rate``: speed factor (1 = real time);
    ``max_rate``: no waiting; ``start_s``/``end_s``: window in seconds from the
    first message; ``loop``: start over at the end."""

    def __init__(self, session, path: str, topics: list[str] | None = None, rate: float = 1.0,
                 max_rate: bool = False, start_s: float | None = None, end_s: float | None = None,
                 loop: bool = False, cell: str | None = None):
        if rate <= 0:
            raise ValueError("rate must be > 0")
        self.session, self.path, self.topics = session, path, topics
        self.rate, self.max_rate, self.loop, self.cell = rate, max_rate, loop, cell
        self.start_s, self.end_s = start_s, end_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pubs: dict[str, object] = {}
        self.published = 0

    def _pub(self, key: str):
        p = self._pubs.get(key)
        if p is None:
            import zenoh

            p = self._pubs[key] = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        return p

    def run(self):
        t_first = None
        for rec in read_messages(self.path):
            t_first = rec[3]
            break
        if t_first is None:
            return
        lo = t_first + int((self.start_s or 0) * 1e9)
        hi = t_first + int(self.end_s * 1e9) if self.end_s is not None else None
        while not self._stop.is_set():
            wall0 = time.monotonic()
            for key, schema_name, payload, log_ns, pub_ns, seq in read_messages(self.path, start_ns=lo, end_ns=hi):
                if self._stop.is_set():
                    return
                if not _topic_ok(key, self.topics):
                    continue
                if not self.max_rate:
                    due = wall0 + (log_ns - lo) / 1e9 / self.rate
                    delay = due - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        return
                att = bus.pack_attachment(schema_name or "", seq, pub_ns)
                self._pub(_remap(key, self.cell)).put(payload, attachment=att)
                self.published += 1
            if not self.loop:
                return

    def start(self):
        self._thread = threading.Thread(target=self.run, name="replay", daemon=True)
        self._thread.start()

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._pubs.clear()


@dataclasses.dataclass
class ThroughReport:
    node: str
    inputs_fed: int = 0
    compared: int = 0
    diffs: list = dataclasses.field(default_factory=list)
    problems: list = dataclasses.field(default_factory=list)  # the recording itself: cut, outputs missing

    @property
    def ok(self) -> bool:
        return not self.diffs and not self.problems and self.compared > 0

    def text(self) -> str:
        head = f"{self.node}: fed {self.inputs_fed} inputs, compared {self.compared} outputs"
        if self.problems:
            return "\n".join([head + f": FAILED, the recording is incomplete ({len(self.problems)} problems)"]
                             + [f"  {p}" for p in self.problems]
                             + [f"  {d}" for d in self.diffs[:20]])
        if self.ok:
            return head + ": match"
        if not self.compared and not self.diffs:
            return head + ": nothing to compare (no recorded outputs)"
        lines = [head + f": {len(self.diffs)} mismatches"]
        lines += [f"  {d}" for d in self.diffs[:50]]
        if len(self.diffs) > 50:
            lines.append(f"  ... and {len(self.diffs) - 50} more")
        return "\n".join(lines)


def recording_problems(path) -> list[str]:
    """Why a recording cannot stand for its whole run: a file without summary (cut: ``pbd recover``
    makes it readable, not whole), a file recovered after a cut, a run whose recorder never wrote
    its closing ``pbd.stats`` record."""
    from .mcap_check import RECOVERED_RECORD
    from .mcap_io import info

    out = []
    d = info(path)
    for f in d["files"]:
        if not f["complete"]:
            out.append(f"{f['name']}: ends early (no summary: cut, or its recorder was killed)")
    files = resolve_files(path)
    metas = [read_metadata(f) for f in files]
    for f, m in zip(files, metas):
        if RECOVERED_RECORD in m:
            out.append(f"{f.name}: was recovered after a cut at byte {m[RECOVERED_RECORD].get('cut_at') or '?'}: "
                       "the recording ends early there")
    if metas and "pbd.stats" not in metas[-1] and "pbd" in metas[-1]:
        out.append(f"{files[-1].name}: no closing pbd.stats record: the recorder did not finish the run")
    return out


WALL_CLOCK_FIELDS = ("planning_time_s", "plan_time_s")
"""Message fields holding wall-clock figures (how long a computation took: `pbd.Path.planning_time_s`,
`pbd.ReplanResult.plan_time_s`): different on every run by design (logic reads the wall clock only to report such
figures), so `run_through` does not compare them, as it does not compare sequence numbers."""


def run_through(path: str, node: str, params: dict | None = None) -> ThroughReport:
    """Feed ``node``'s recorded inputs to a fresh instance of its logic and compare
    its outputs with the recorded ones (matched per stream by sim stamp and order);
    fresh outputs the run did not produce are mismatches too.

    A node without inputs (a source) has its ``on_tick`` called once per recorded
    output. A node with inputs is fed all of them in log-time order and its ticks
    are not replayed: regression mode is for input-driven logic (a node whose
    outputs come from ticks and inputs together, like the sim, is checked by its
    own tests). ``params`` override the recorded parameters (to test a change).
    """
    from . import pipeline as pl

    import json

    from .mcap_check import check_or_raise

    for f in resolve_files(path):
        check_or_raise(f)  # damage: McapDamaged names where
    meta = read_metadata(path).get("pbd", {})
    text = meta.get("pipeline_yaml")
    if not text:
        raise ValueError(f"{path}: no pipeline YAML in the recording's metadata")
    p = pl.load(f"{path}#pipeline", text=text)
    if node not in p.nodes:
        raise ValueError(f"{path}: node {node!r} is not in the recorded pipeline (nodes: {', '.join(p.nodes)})")
    cfg = p.nodes[node]
    spec = cfg.spec
    if spec.sink:
        raise ValueError(f"{node} is a sink ({cfg.type}: it writes files and has no outputs to compare); "
                         "--through takes a node whose outputs were recorded")
    vals = dict(cfg.params)
    try:  # the parameters the run actually used (the pipeline's, with --set overrides)
        vals.update(json.loads(meta.get("params") or "{}").get(node, {}))
    except (ValueError, AttributeError):
        pass
    vals.update(params or {})
    logic = spec.make_logic({k: v for k, v in vals.items() if k in spec.param_fields}, cell=p.cell_section,
                            node_name=node, cell_name=p.cell)
    in_keys = {}
    for iname, src in cfg.inputs.items():
        if src and spec.inputs[iname].schema is not None:
            in_keys[iname] = bus.resolve_source(p.cell, src)
    out_keys = {bus.key(p.cell, node, o): o for o in spec.outputs}
    report = ThroughReport(node)
    report.problems += recording_problems(path)
    fresh: dict[str, list] = {o: [] for o in spec.outputs}
    recorded: dict[str, list] = {o: [] for o in spec.outputs}

    def collect(res):
        for oname, msg in res or []:
            fresh[oname].append(msg)

    out_seqs: dict[str, list[int]] = {}
    for key, _schema, payload, _log, _pub, _seq in read_messages(path):
        if key in out_keys:
            recorded[out_keys[key]].append(schemas.decode(payload))
            out_seqs.setdefault(key, []).append(_seq)
            continue
        for iname, pattern in in_keys.items():
            if key_matches(pattern, key):
                try:
                    msg = schemas.decode(payload, spec.inputs[iname].schema)
                except schemas.SchemaError:
                    continue  # the live node rejected it too
                report.inputs_fed += 1
                collect(logic.handle(iname, msg))
    if not in_keys:
        first = next(iter(spec.outputs), None)
        for _ in range(len(recorded.get(first, []))):
            collect(logic.handle_tick())
    collect(logic.handle_close())

    for key, seqs in sorted(out_seqs.items()):  # the recorder missed some of the node's outputs
        tr = SeqTracker(count_first=False)
        missing = sum(tr.step(key, s_) for s_ in sorted(seqs))
        if missing:
            report.problems.append(f"{key}: {missing} of the node's outputs are missing from the recording "
                                   "(sequence gaps): the comparison would pass over them")
    stamp_of = lambda m: getattr(getattr(m, "header", None), "stamp_ns", 0)  # noqa: E731
    for oname, recs in recorded.items():
        tol = spec.outputs[oname].tolerance
        pool: dict[int, list] = {}
        for m in fresh[oname]:
            pool.setdefault(stamp_of(m), []).append(m)
        for r in recs:
            stamp = stamp_of(r)
            cands = pool.get(stamp)
            if not cands:
                report.diffs.append(f"{oname} @ {stamp} ns: recorded output has no fresh counterpart")
                continue
            m = cands.pop(0)
            report.compared += 1
            report.diffs += [f"{oname} @ {stamp} ns: {d}"
                             for d in schemas.fields_equal(r, m, atol=tol, skip=("seq",) + WALL_CLOCK_FIELDS)]
        if recs:  # fresh outputs the run did not produce (within the recorded span: the recorder saw that part)
            lo, hi = min(map(stamp_of, recs)), max(map(stamp_of, recs))
            extra = sorted(st for st, ms in pool.items() for _ in ms if lo <= st <= hi)
            report.diffs += [f"{oname} @ {st} ns: fresh output the recorded run did not produce" for st in extra]
    return report
