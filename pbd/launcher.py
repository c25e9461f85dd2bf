"""``pbd launch``: a router on loopback and every node as its own OS process.

The launcher opens an in-process Zenoh router listening on 127.0.0.1 only
(multicast scouting off; a free port unless the pipeline names one), starts
each node with ``python -m pbd.engine``, prefixes its log lines with its name,
waits for its liveliness token, applies its restart policy, and on Ctrl-C or
SIGTERM stops producers first and sinks (``NodeSpec.sink``) last: SIGTERM,
then SIGKILL after the node's stop timeout. Children die with the launcher
(PR_SET_PDEATHSIG), so nothing is orphaned even by ``kill -9`` of the launcher.

The launcher knows no node type: a node gets the run context items its spec lists (``NodeSpec.run_context``),
and ``switches`` (``pbd launch --no-record``, ``--rerun MODE``) reach the nodes whose spec names the switch.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time

from . import bus, engine
from .contract import RunContext
from .pipeline import NodeConfig, Pipeline

try:  # resolved here, at import: after fork() in a threaded parent the child must not dlopen
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):
    _prctl = None


def _set_pdeathsig():  # runs in the child between fork and exec
    if _prctl is not None:
        _prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the launcher


class _Child:
    def __init__(self, cfg: NodeConfig):
        self.cfg = cfg
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.started_at = 0.0
        self.alive_seen = False
        self.restart_at: float | None = None
        self.done = False  # exited for good
        self.failed = False
        self.reader: threading.Thread | None = None


class Launcher:
    def __init__(self, pipeline: Pipeline, record_dir: str | None = None, switches: dict | None = None,
                 replay: str | None = None, replace: list[str] | None = None, out=None, quiet: bool = False):
        """``record_dir``: the run folder (default: a new one under recordings/<pipeline>/). ``switches``:
        switch -> value; a node whose spec's ``switch`` is set to None is left out of the run, a string
        value reaches it as ``self.run.switch``."""
        self.p = pipeline
        self.out = out or sys.stdout
        self.quiet = quiet
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.alive: set[str] = set()
        self.rates: dict[str, object] = {}  # node -> its latest pbd.RateReport
        self.exit_code = 0
        self.reason = ""
        switches = dict(switches or {})
        nodes = {k: v for k, v in pipeline.nodes.items()
                 if not (v.spec.switch in switches and switches[v.spec.switch] is None)}
        self.replace = list(replace or [])
        for r in self.replace:
            if r not in nodes:
                raise ValueError(f"--replace names node {r!r}, which is not in {pipeline.path}")
            del nodes[r]
        self.replay_path = replay
        from .pipeline import repo_root
        from .runs import git_revision, resolve_run_dir

        # the run folder is made only when a node writes into it (it declares run_dir in its run context)
        self._writes_files = any("run_dir" in n.spec.run_context for n in nodes.values())
        # one run folder for all sinks; a new one (never an existing run) unless --record names it
        self.run_dir = str(resolve_run_dir(record_dir or "", pipeline.name, create=self._writes_files))
        run = RunContext(
            run_dir=self.run_dir, pipeline=pipeline.name, pipeline_yaml=pipeline.text,
            git_rev=git_revision(repo_root()),
            # every node's parameters as the run used them: defaults resolved, --set applied
            params_json=json.dumps({k: dataclasses.asdict(v.spec.make_params(v.params))
                                    for k, v in pipeline.nodes.items()}, default=str))
        self.runs = {}  # each node: the items its spec lists, and nothing else
        for k, v in nodes.items():
            mine = dataclasses.replace(run, switch=switches.get(v.spec.switch) or "")
            self.runs[k] = {i: getattr(mine, i) for i in v.spec.run_context}
        self.children = {k: _Child(v) for k, v in nodes.items()}
        self.router: bus.Router | None = None
        self._replayer = None

    # ---------------------------------------------------------------- output
    def say(self, text: str):
        if not self.quiet:
            print(f"[pbd] {text}", file=self.out, flush=True)

    def _pump(self, child: _Child, stream):
        name = child.cfg.name
        for line in iter(stream.readline, b""):
            if not self.quiet:
                self.out.write(f"[{name}] {line.decode(errors='replace').rstrip()}\n")
                self.out.flush()
        stream.close()

    # ---------------------------------------------------------------- processes
    def node_config(self, name: str) -> dict:
        """What node ``name``'s process is told (``$PBD_NODE_CONFIG``, read by :func:`pbd.engine.main`)."""
        cfg = self.children[name].cfg
        return {"type": cfg.type, "name": cfg.name, "cell": self.p.cell, "cell_section": self.p.cell_section,
                "params": cfg.params, "inputs": cfg.inputs, "run": self.runs[name], "pace": self._pace_role(name)}

    def _spawn(self, child: _Child):
        cfg = child.cfg
        env = dict(os.environ)
        env[bus.ROUTER_ENV] = self.router.endpoint
        env[bus.CELL_ENV] = self.p.cell
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("MUJOCO_GL", "egl")
        env[engine.CONFIG_ENV] = json.dumps(self.node_config(cfg.name))
        from .pipeline import repo_root

        root = repo_root()
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        child.proc = subprocess.Popen([sys.executable, "-m", "pbd.engine"], env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                      preexec_fn=_set_pdeathsig)
        child.started_at = time.monotonic()
        child.alive_seen = False
        child.restart_at = None
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc.stdout), daemon=True)
        child.reader.start()
        self.say(f"started {cfg.name} ({cfg.type}) pid {child.proc.pid}")

    def _pace_role(self, name: str) -> dict | None:
        """What node ``name`` does for pacing: the clock gets the whole PaceConfig, a paced node the inputs it
        acknowledges (pbd/pacing.py); None for the others."""
        from .pipeline import paced_inputs

        pc = self.p.pacing
        if pc is None:
            return None
        if name == pc.clock:
            # only the paced nodes this launch runs (--replace, --only leave some out): never wait for absent ones
            run = {n: tuple(u for u in ups if u == pc.clock or u in self.children)
                   for n, ups in pc.nodes.items() if n in self.children}
            if not run:
                return None
            return {"role": "clock", **pc.to_json(), "nodes": {n: list(u) for n, u in run.items()}}
        if name in pc.nodes:
            return {"role": "paced", "clock": pc.clock, "inputs": paced_inputs(self.p, name)}
        return None

    def _on_liveliness(self, sample):
        import zenoh

        k = str(sample.key_expr)
        parts = k.split("/")
        if len(parts) != 4 or parts[3] != "alive":
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(parts[2])
            else:
                self.alive.discard(parts[2])

    def _on_rates(self, sample):
        import schemas

        try:
            r = schemas.decode(sample.payload.to_bytes(), schemas.RateReport)
        except schemas.SchemaError:
            return
        with self._lock:
            self.rates[r.node] = r

    def run_figures(self) -> dict:
        """The run's honest rates (``summary.json`` keys ``run`` and ``rates``): per node its streams' declared
        and achieved rates in sim and wall time, the clock's real-time factor, and whether the run fell short."""
        with self._lock:
            reports = dict(self.rates)
        rates = {n: {"rtf": round(r.rtf, 4), "sim_s": round(r.sim_s, 3), "wall_s": round(r.wall_s, 3),
                     "degraded": r.degraded, "notes": r.notes,
                     "streams": {f"{x.direction}:{x.name}": {
                         "declared_hz": x.declared_hz, "sim_hz": round(x.sim_hz, 3), "wall_hz": round(x.wall_hz, 3),
                         "count": x.count, "dropped": x.dropped, "paced": x.paced, "short": x.short}
                         for x in r.streams}}
                 for n, r in sorted(reports.items())}
        clock = self.p.pacing.clock if self.p.pacing is not None else None
        rtf_src = reports.get(clock) or next((reports[n] for n in sorted(reports) if reports[n].sim_s > 0), None)
        notes = [f"{n}: {r.notes}" for n, r in sorted(reports.items()) if r.degraded and r.notes]
        run = {"rtf": round(rtf_src.rtf, 4) if rtf_src else 0.0, "clock": clock,
               "paced": sorted(self.p.pacing.nodes) if self.p.pacing is not None else [],
               "degraded": any(r.degraded for r in reports.values()), "notes": "; ".join(notes)}
        return {"run": run, "rates": rates}

    def _write_figures(self):
        from pathlib import Path

        from .recorder import write_summary

        figs = self.run_figures()
        run = figs["run"]
        self.say(f"rtf {run['rtf']:.3f}" + (f"; run DEGRADED: {run['notes']}" if run["degraded"] else ""))
        d = Path(self.run_dir) if self.run_dir else None
        if d is not None and d.is_dir() and self.rates:
            write_summary(d / "summary.json", "run", run)
            write_summary(d / "summary.json", "rates", figs["rates"])

    def start(self):
        self.router = bus.Router(port=self.p.port, extra_listen=self.p.extra_listen)
        self.say(f"router listening on {self.router.endpoint} (cell '{self.p.cell}')")
        self._live_sub = self.router.session.liveliness().declare_subscriber(
            f"pbd/{self.p.cell}/*/alive", self._on_liveliness, history=True)
        self._rates_sub = self.router.session.declare_subscriber(f"pbd/{self.p.cell}/*/rates", self._on_rates)
        # sinks first, and alive (subscribed) before anything else starts, so they see every first message
        sinks = [c for c in self.children.values() if c.cfg.spec.sink]
        for c in sinks:
            self._spawn(c)
        if sinks:
            self.wait_alive(names=[c.cfg.name for c in sinks])
        if self._stop.is_set():  # Ctrl-C / SIGTERM while the sinks started: never start the producers
            self.say("stop requested while the sinks started: not starting the other nodes")
            return
        for c in self.children.values():
            if not c.cfg.spec.sink:
                self._spawn(c)

    def wait_alive(self, timeout: float | None = None, names: list[str] | None = None) -> bool:
        """Block until every started node (or those in ``names``) holds its liveliness token."""
        kids = [c for c in self.children.values() if names is None or c.cfg.name in names]
        if not kids:
            return True
        deadline = time.monotonic() + (timeout or max(c.cfg.startup_timeout_s for c in kids))
        while time.monotonic() < deadline and not self._stop.is_set():
            self._supervise()
            with self._lock:
                if all(c.cfg.name in self.alive or c.done for c in kids):
                    return not any(c.failed for c in kids)
            time.sleep(0.02)
        return False

    def _supervise(self):
        now = time.monotonic()
        for c in self.children.values():
            if c.done:
                continue
            if c.proc is None:
                if c.restart_at is not None and now >= c.restart_at and not self._stop.is_set():
                    self._spawn(c)
                continue
            with self._lock:
                if c.cfg.name in self.alive and not c.alive_seen:
                    c.alive_seen = True
                    self.say(f"{c.cfg.name} is alive ({now - c.started_at:.1f} s)")
            rc = c.proc.poll()
            if rc is None:
                if not c.alive_seen and now - c.started_at > c.cfg.startup_timeout_s:
                    self.say(f"{c.cfg.name} did not come alive within {c.cfg.startup_timeout_s:.0f} s: killing it")
                    self._kill(c)
                    rc = c.proc.wait()
                else:
                    continue
            c.proc = None
            with self._lock:
                self.alive.discard(c.cfg.name)
            if self._stop.is_set():
                c.done = True
                continue
            why = f"exit code {rc}" if rc >= 0 else f"killed by {signal.Signals(-rc).name}"
            if rc == 0:
                self.say(f"{c.cfg.name} finished ({why})")
                c.done = True
                continue
            if c.cfg.restart == "on-failure" and c.restarts < c.cfg.max_restarts:
                delay = min(c.cfg.backoff_s * (2 ** c.restarts), c.cfg.max_backoff_s)
                c.restarts += 1
                c.restart_at = now + delay
                self.say(f"{c.cfg.name} failed ({why}); restart {c.restarts}/{c.cfg.max_restarts} in {delay:.2f} s")
                continue
            c.done = c.failed = True
            if c.cfg.restart == "on-failure":
                self.say(f"{c.cfg.name} failed ({why}) after {c.restarts} restarts: giving up")
            else:
                self.say(f"{c.cfg.name} failed ({why}); restart policy is never")
            if c.cfg.required:
                self.exit_code = 1
                self.reason = f"required node {c.cfg.name} failed ({why})"
                self._stop.set()

    def _kill(self, c: _Child, sig=signal.SIGKILL):
        if c.proc is not None and c.proc.poll() is None:
            try:
                os.killpg(c.proc.pid, sig)
            except ProcessLookupError:
                pass

    def _fail(self, reason: str):
        self.exit_code = 1
        self.reason = f"{self.reason}; {reason}" if self.reason else reason

    def request_stop(self, reason: str = ""):
        if reason and not self.reason:
            self.reason = reason
        self._stop.set()

    def run(self, duration: float | None = None) -> int:
        """Supervise until stopped (signal, duration, or a required node failing)."""
        end = time.monotonic() + duration if duration is not None else None  # 0 s: stop at once
        if self.replay_path:
            self._start_replay()
        while not self._stop.is_set():
            self._supervise()
            if end is not None and time.monotonic() >= end:
                self.request_stop(f"duration {duration:g} s elapsed")
                break
            if self.children and all(c.done for c in self.children.values()):
                self.request_stop("all nodes finished")
                break
            self._stop.wait(0.1)
        self.stop()
        return self.exit_code

    def _start_replay(self):
        from .replay import Replayer

        topics = [f"pbd/*/{n}/**" for n in self.replace] if self.replace else None
        self._replayer = Replayer(self.router.session, self.replay_path, topics=topics, cell=self.p.cell)
        self._replayer.start()
        self.say(f"replaying {self.replay_path} for {', '.join(self.replace) or 'all streams'}")

    def stop(self):
        self._stop.set()
        if self._replayer is not None:
            self._replayer.stop()
        # the pacing clock first: a paced node that stopped before it would read, to its gate, as a node lost
        # (a degraded run and a drop, at every stop)
        clock = self.p.pacing.clock if self.p.pacing is not None else None
        waves = [[c for c in self.children.values() if c.cfg.name == clock],
                 [c for c in self.children.values() if not c.cfg.spec.sink and c.cfg.name != clock],
                 [c for c in self.children.values() if c.cfg.spec.sink]]
        waves = [w for w in waves if w]
        for wave in waves:
            for c in wave:
                self._kill(c, signal.SIGTERM)
            deadline = time.monotonic() + max([c.cfg.stop_timeout_s for c in wave] or [0])
            for c in wave:
                if c.proc is None:
                    continue
                try:
                    rc = c.proc.wait(max(0.0, deadline - time.monotonic()))
                    if rc not in (0, -signal.SIGTERM) and c.cfg.required:
                        self._fail(f"required node {c.cfg.name} failed while stopping (exit code {rc})")
                except subprocess.TimeoutExpired:
                    self.say(f"{c.cfg.name} did not stop within {c.cfg.stop_timeout_s:g} s: SIGKILL")
                    self._kill(c)
                    c.proc.wait()
                    if c.cfg.required:
                        self._fail(f"required node {c.cfg.name} had to be killed on stop")
                if c.reader is not None:
                    c.reader.join(1.0)
                c.proc = None
                c.done = True
        try:
            self._live_sub.undeclare()
            self._rates_sub.undeclare()
        except Exception:
            pass
        try:
            self._write_figures()
        except Exception as e:  # the figures must not turn a clean stop into a failure
            self.say(f"cannot write the run's rates: {e}")
        if self.router is not None:
            self.router.close()
            self.router = None
        self._finalize_recording()
        if self.exit_code:
            self.say(f"pipeline failed: {self.reason}")
        else:
            self.say(f"stopped: {self.reason or 'requested'}")


    def _finalize_recording(self):
        """Every part of the run readable by the standard mcap reader, summary.json over all parts
        (a recorder that was killed and not restarted left a part without summary)."""
        if not self._writes_files or not os.path.isdir(self.run_dir):
            return
        from .recorder import finalize_run

        try:
            r = finalize_run(self.run_dir)
        except Exception as e:  # noqa: BLE001 -- say it, fail the run: the recording is not whole
            self._fail(f"cannot finalise the recording in {self.run_dir}: {type(e).__name__}: {e}")
            return
        for x in (r or {}).get("recovered", []):
            self.say(f"finalised {x.get('path')}: " + (x["error"] if "error" in x else
                     f"{x['messages']} messages kept, summary and indexes written (its recorder was killed)"))


def launch(pipeline: Pipeline, duration: float | None = None, **kw) -> int:
    """Run a pipeline in the foreground until Ctrl-C/SIGTERM, ``duration`` or failure."""
    la = Launcher(pipeline, **kw)

    def on_signal(signum, frame):
        la.request_stop(f"{signal.Signals(signum).name} received")

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        la.start()
        if not la.wait_alive() and not la._stop.is_set():
            la.say("not every node came alive in time")
        code = la.run(duration)
    finally:
        if la.router is not None:
            la.stop()
        for s, h in old.items():
            signal.signal(s, h)
    return code
