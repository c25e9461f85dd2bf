"""``pbd demo``: the whole task once, over processes, the README's main job (issue 14, item 4).

Launches ``pipelines/<method>.yaml`` (every node its own OS process over Zenoh, every stream recorded to
``run.mcap`` and mirrored to ``run.rrd``) and drives its master with ``pbd.TaskCommand``: ``teach`` with the
method (the master switches the demonstration node on, and sends the demonstration to the global planner as soon
as it arrives), then, once the skill is ``ready``, ``execute`` one cycle (the disk stops at a new angle; the
local replanner splices the tail to the observed hole; the Z; the release; the check). A live line per phase
follows the master's ``task_state``. When the master is done or has failed the pipeline is stopped, the run
evaluator (:mod:`nodes.evaluation`, the one reader of ground truth) reads the run back from its MCAP, and a table
gives the teaching time, the demonstrated and optimised path lengths, the local replanning time, the hole
estimation error against the truth and the insertion. Exit 0 only on a verified insertion: the master's check
AND the truth's (the sample in the hole).

Exit codes: 0 inserted; 1 the task failed (the phase and the master's reason, a node that died, a timeout, a run
the evaluator cannot confirm); 2 bad input (arguments, pipeline file); 130 interrupted (Ctrl-C: the master is
told to abort, which stops the robot in place, then every node is stopped, the recorder last).

The pure parts are tested without a bus: :class:`Script` (which command to send on which task state),
:func:`outcome` (exit code and message), :func:`table_rows` / :func:`report`. :func:`run` binds them to a
:class:`pbd.launcher.Launcher` and a console (rich).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import signal
import threading
import time
from pathlib import Path
from typing import Callable

import yaml

from schemas import Header, TaskCommand, TaskState

METHODS = {"teleop": "teleoperation", "kinesthetic": "kinesthetic", "pendant": "pendant"}
"""``pbd demo --method`` -> the master's teaching method (``TaskCommand.method``); the pipeline is
``pipelines/<key>.yaml``."""

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

# Table I of the paper (Gorjup et al.), per method: teaching time [s], user and optimised trajectory [m]; the
# reductions are the paper's text (20.3 % kinesthetic, 28.9 % teleoperation); local replanning "less than 0.1 s"
PAPER = {"kinesthetic": {"teach_time_s": 22.15, "user_len_m": 1.02, "opt_len_m": 0.81, "reduction_pct": 20.3},
         "teleoperation": {"teach_time_s": 49.75, "user_len_m": 1.21, "opt_len_m": 0.86, "reduction_pct": 28.9},
         "pendant": {"teach_time_s": 85.16}}
PAPER_REPLAN = "< 100"

PHASE_LABEL = {"starting": "starting the pipeline", "teaching": "teaching", "optimising": "optimising",
               "executing": "executing", "verifying": "aligning, releasing, verifying"}


class DemoError(ValueError):
    """Bad input to ``pbd demo`` (exit 2): one line naming what is wrong."""


@dataclasses.dataclass(frozen=True)
class DemoOptions:
    method: str = "teleop"
    seed: int | None = None  # None: the pipeline's seeds as written
    rerun: bool = True
    json: bool = False
    record: str = ""  # run folder ('' = recordings/<pipeline>/<UTC timestamp>)
    timeout_s: float = 900.0  # wall time from the first command to done / failed
    startup_timeout_s: float = 180.0  # wall time for every node to come alive
    sets: tuple[str, ...] = ()  # NODE.PARAM=VALUE, as pbd launch --set
    pipeline: str = ""  # '' = pipelines/<method>.yaml of the repository

    def __post_init__(self):
        if self.method not in METHODS:
            raise DemoError(f"--method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.seed is not None and self.seed < 0:
            raise DemoError(f"--seed must be >= 0, got {self.seed}")
        for name in ("timeout_s", "startup_timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise DemoError(f"--{name.removesuffix('_s').replace('_', '-')} must be > 0 s, got {v}")


# ================================================================ the command sequence (pure)

@dataclasses.dataclass
class Script:
    """What ``pbd demo`` tells the master, as a function of the master's ``task_state``:
    ``teach(method)`` first; when the skill is ``ready`` after the optimisation, ``execute`` one cycle; ``done``
    of that cycle ends it well, ``failed`` (or a refused command) ends it badly. ``phase`` is the phase the run
    is in (the master's ``TaskState.phase``; the one it failed in once ``failed``)."""

    method: str  # the master's method name (METHODS values)
    tag: str = "pbd-demo"  # TaskCommand.id, echoed in TaskState.command_id
    step: str = "teach"  # teach -> execute -> end
    phase: str = "teaching"
    ended: bool = False
    done: bool = False  # the master reported the insertion verified (state done)
    failure: str = ""  # the master's reason (state failed), or the refusal
    last: TaskState | None = None

    def first(self, stamp_ns: int = 0) -> TaskCommand:
        return TaskCommand(header=Header(stamp_ns=int(stamp_ns)), command="teach", method=self.method, id=self.tag)

    def on_state(self, st: TaskState) -> TaskCommand | None:
        """The master's state ``st``; returns the next command to send, if any (stamped with ``st``'s time: a
        command never moves the master's clock ahead of what it has seen)."""
        if self.ended:
            return None
        self.last = st
        if st.phase and st.phase not in ("finished", "idle"):
            self.phase = st.phase
        if st.state == "failed":
            self.ended, self.failure = True, st.reason or "no reason given"
            return None
        if st.state == st.previous and "refused" in st.reason and not st.detail:
            # the master said no to our command (busy, no skill, ...): it changed nothing
            self.ended, self.failure = True, st.reason
            return None
        if st.command_id != self.tag:
            return None  # not (yet) the run we started
        if self.step == "teach" and st.state == "ready" and st.previous == "optimise":
            self.step = "execute"
            self.phase = "executing"
            return TaskCommand(header=Header(stamp_ns=st.header.stamp_ns), command="execute", cycles=1, id=self.tag)
        if self.step == "execute" and st.state == "done":
            self.ended = self.done = True
        return None


# ================================================================ the result (pure)

@dataclasses.dataclass
class RunResult:
    """What a demo run came to, for :func:`outcome`."""

    script: Script
    interrupted: bool = False
    timed_out: float = 0.0  # the timeout that expired [s] (0: none)
    pipeline_failure: str = ""  # the launcher's reason (a required node died, or nodes did not come alive)
    figures: dict | None = None  # evaluate_run(...) of the run
    eval_error: str = ""
    run_dir: str = ""
    after_abort: TaskState | None = None  # the master's answer to pbd demo's abort (interrupt, timeout, failure)


def outcome(r: RunResult) -> tuple[int, str]:
    """``(exit code, one-line message)``: 0 only when the master verified the insertion AND the evaluator found
    the sample in the hole by the truth."""
    s, where = r.script, f"in the {r.script.phase} phase"
    last = s.last.reason if s.last is not None else "no task state from the master"
    if r.interrupted:
        return EXIT_INTERRUPTED, f"interrupted {where}: the robot was stopped and the pipeline shut down"
    if r.pipeline_failure and not s.ended:
        return EXIT_FAILED, f"failed {where}: {r.pipeline_failure}"
    if r.timed_out and not s.ended:
        return EXIT_FAILED, (f"failed {where}: no end within {r.timed_out:g} s of wall time (the master's last "
                             f"word: {last})")
    if not s.ended:
        return EXIT_FAILED, f"failed {where}: the run stopped before the master finished (last: {last})"
    if not s.done:
        return EXIT_FAILED, f"failed {where}: {s.failure}"
    if r.figures is None:
        return EXIT_FAILED, (f"the master verified the insertion but the run could not be evaluated: "
                             f"{r.eval_error or 'no figures'}")
    if not r.figures.get("success"):
        return EXIT_FAILED, ("the master verified the insertion but the truth does not confirm it (the sample is "
                             "not in the hole by the simulator's ground truth)")
    return EXIT_OK, f"verified insertion: {last}"


def _num(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, fmt)


def many_text(values, fmt: str = ".1f") -> str:
    """One figure per cycle or per answer (a list, or one number): the value, or the mean with the count and the
    maximum; "-" for none."""
    vals = values if isinstance(values, (list, tuple)) else [values]
    vals = [float(x) for x in vals if isinstance(x, (int, float)) and math.isfinite(x)]
    if not vals:
        return "-"
    if len(vals) == 1:
        return format(vals[0], fmt)
    return f"{format(sum(vals) / len(vals), fmt)} (mean of {len(vals)}, max {format(max(vals), fmt)})"


def table_rows(figures: dict | None, method: str) -> list[tuple[str, str, str]]:
    """``(quantity, this run, the paper's Table I)`` rows of the final table; ``method``: the master's name."""
    f, p = figures or {}, PAPER.get(method, {})
    ok = f.get("success")
    return [
        ("teaching time [s]", _num(f.get("teach_time_s"), ".1f"), _num(p.get("teach_time_s"), ".2f")),
        ("demonstrated path [m]", _num(f.get("user_len_m"), ".3f"), _num(p.get("user_len_m"), ".2f")),
        ("optimised path [m]", _num(f.get("opt_len_m"), ".3f"), _num(p.get("opt_len_m"), ".2f")),
        ("path reduction [%]", _num(f.get("reduction_pct"), ".1f"), _num(p.get("reduction_pct"), ".1f")),
        ("local replanning [ms]", many_text(f.get("replan_ms")), PAPER_REPLAN),
        ("hole estimation error [mm]", many_text(f.get("hole_err_mm"), ".2f"), "-"),
        ("insertion (master + truth)", "-" if ok is None else ("verified" if ok else "NOT verified"), "-"),
    ]


def report(r: RunResult, opts: DemoOptions, code: int, message: str, wall: dict) -> dict:
    """The JSON report (``--json``, and the ``demo`` section of the run's summary.json)."""
    s, d = r.script, Path(r.run_dir) if r.run_dir else None
    last = r.after_abort or s.last
    return {"method": opts.method, "seed": opts.seed, "exit_code": code, "message": message,
            "success": code == EXIT_OK, "phase": s.phase, "master_state": last.state if last else "",
            "master_reason": last.reason if last else "", "figures": r.figures, "eval_error": r.eval_error,
            "wall_s": wall, "run_dir": str(d) if d else "",
            "mcap": str(d / "run.mcap") if d else "", "rrd": str(d / "run.rrd") if d and opts.rerun else ""}


# ================================================================ the pipeline

def repo_pipeline(method: str) -> str:
    from pbd.pipeline import repo_root

    return os.path.join(repo_root(), "pipelines", f"{method}.yaml")


def pipeline_text(text: str, seed: int | None, path: str = "") -> str:
    """The pipeline's YAML with ``--seed`` applied: the cell's seed (the cell as taught: disk angle, sample
    heights) set to ``seed`` and every node parameter named ``seed`` (the synthetic operator's motion, the disk's
    later stops, ...) to ``seed + 1``, so the disk never stops where it was taught by accident of equal seeds.
    None: the text as it is."""
    if seed is None:
        return text
    raw = yaml.safe_load(text)
    if not isinstance(raw, dict) or not isinstance(raw.get("nodes"), dict):
        return text  # pbd.pipeline.load says what is wrong with it
    cell = raw.get("cell")
    if isinstance(cell, dict):
        cell["seed"] = int(seed)
    elif isinstance(cell, str) or cell is None:
        pass  # a cell named only: nothing seeded to set
    for n in raw["nodes"].values():
        if isinstance(n, dict) and isinstance(n.get("params"), dict) and "seed" in n["params"]:
            n["params"]["seed"] = int(seed) + 1
    return (f"# {os.path.basename(path) or 'pipeline'} as `pbd demo --seed {seed}` ran it: the cell seeded "
            f"{seed}, the nodes' seeds {seed + 1}\n" + yaml.safe_dump(raw, sort_keys=False))


def load_pipeline(opts: DemoOptions):
    """``(pipeline, master node, notes)``: the pipeline ``pbd demo`` runs (``opts.seed`` and ``opts.sets``
    applied), the name of its master, and warnings worth a line; DemoError when it is unusable."""
    from pbd.pipeline import PipelineError, load

    path = opts.pipeline or repo_pipeline(opts.method)
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise DemoError(f"{path}: cannot read the pipeline: {e.strerror}") from None
    try:
        text = pipeline_text(text, opts.seed, path)
    except yaml.YAMLError:
        pass  # load() reports where
    sets = list(opts.sets)
    if opts.seed is not None:  # nodes whose spec has a seed the pipeline file leaves at its default
        try:
            p0 = load(path, text=text, overrides=sets)
        except PipelineError as e:
            raise DemoError("\n".join(e.errors)) from None
        sets = [f"{n}.seed={opts.seed + 1}" for n, c in p0.nodes.items()
                if "seed" in c.spec.param_fields and "seed" not in c.params] + sets
    try:
        p = load(path, text=text, overrides=sets)
    except PipelineError as e:
        raise DemoError("\n".join(e.errors)) from None
    masters = [n for n, c in p.nodes.items() if c.type == "master"]
    sims = [n for n, c in p.nodes.items() if c.type == "sim_robot" and p.cell_section is not None
            and c.spec.make_params(c.params).seed == p.cell_section.get("seed", 0)]
    notes = [f"{n}.seed equals the cell's seed: the disk's first new angle is the one it was taught at "
             f"(--seed S seeds them apart)" for n in sims]
    if len(masters) != 1:
        raise DemoError(f"{path}: pbd demo needs exactly one node of type master, found {len(masters)} (a "
                        f"teaching-only pipeline?)")
    return p, masters[0], notes


def command_key(p, master: str) -> str:
    """The key ``pbd demo`` puts its commands on: the master's ``command`` input (a wildcard's ``*`` -> ``demo``)."""
    from pbd import bus

    src = p.nodes[master].inputs.get("command") or ""
    if not src:
        raise DemoError(f"{p.path}: node '{master}': its command input is not wired; pbd demo sends "
                        f"pbd.TaskCommand there (e.g. command: pbd/{p.cell}/*/command)")
    k = bus.resolve_source(p.cell, src)
    if "**" in k:
        raise DemoError(f"{p.path}: node '{master}': command input {src!r}: name one stream (a '*' is fine)")
    return k.replace("*", "demo")


# ================================================================ the view

class View:
    """The live lines: one per phase (rich) on a terminal, one plain line per master transition otherwise."""

    def __init__(self, console, method: str):
        self.c = console
        self.method = method
        self.live = console.is_terminal
        self.t0 = time.monotonic()
        self.phase = ""
        self.phase_wall: dict[str, float] = {}
        self._task = None
        self._progress = None
        if self.live:
            from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
            from rich.text import Text

            class Mark(SpinnerColumn):  # a spinner while the phase runs, then its mark (✓ or ✗)
                def render(self, task):
                    return Text.from_markup(task.fields.get("mark", "")) if task.finished else super().render(task)

            self._progress = Progress(Mark(), TextColumn("{task.description:<31}"),
                                      BarColumn(bar_width=18), TimeElapsedColumn(),
                                      TextColumn("{task.fields[info]}", markup=False), console=console,
                                      transient=False, refresh_per_second=8)
            self._progress.start()

    def enter(self, phase: str, info: str = "") -> None:
        if phase == self.phase:
            self.info(info)
            return
        self.close_phase()
        self.phase = phase
        self.phase_wall.setdefault(phase, 0.0)
        self._entered = time.monotonic()
        label = PHASE_LABEL.get(phase, phase) + (f" ({self.method})" if phase == "teaching" else "")
        if self.live:
            self._task = self._progress.add_task(label, total=None, info=_short(info), mark="")
        else:
            self._plain(f"{label}: {info}")

    def info(self, text: str) -> None:
        if self.live and self._task is not None:
            self._progress.update(self._task, info=_short(text))

    def transition(self, st: TaskState) -> None:
        sim = st.header.stamp_ns * 1e-9
        text = f"sim {sim:6.1f} s  {st.state}: {st.reason}"
        if st.phase in ("finished", "idle") or not st.phase:
            self.info(text)
            if not self.live:
                self._plain(text)
            return
        if st.phase != self.phase:
            self.enter(st.phase, text)
        else:
            self.info(text)
            if not self.live:
                self._plain("  " + text)

    def close_phase(self, ok: bool = True) -> None:
        if self.phase:
            self.phase_wall[self.phase] += time.monotonic() - self._entered
        if self.live and self._task is not None:
            t = self._task
            self._progress.update(t, total=1, completed=1, mark="[green]✓" if ok else "[red]✗")
            self._progress.stop_task(t)
        self._task = None
        self.phase = ""

    def stop(self, ok: bool = True) -> None:
        self.close_phase(ok)
        if self.live:
            self._progress.stop()

    def _plain(self, text: str) -> None:
        self.c.print(f"[demo] {time.monotonic() - self.t0:6.1f} s  {text}", markup=False, highlight=False,
                     soft_wrap=True)


def shown(path) -> str:
    """``path`` as a user reads it: relative to the working directory when it lies below it."""
    p = Path(path).absolute()
    try:
        return str(p.relative_to(Path.cwd()))
    except ValueError:
        return str(p)


def _short(text: str, n: int = 110) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[: n - 1] + "…"


# ================================================================ the run

def _evaluator():
    """The run evaluator and a reader of a run's MCAP that decodes only the streams the evaluator reads."""
    from nodes.evaluation import evaluate_run

    return evaluate_run, wanted_records


def wanted_records(path: str):
    """The records :func:`nodes.evaluation.evaluate_run` reads, ``(key, stamp_ns, msg)`` as
    :func:`nodes.evaluation.records_from_mcap` gives them, read through the MCAP's index by topic: only the
    wanted streams' chunks are read (a minute's run holds ~60 MB of depth images and clouds the evaluator never
    looks at: ~2 s instead of ~25 s on 2 loaded cores). A sample that does not decode is skipped, as there."""
    import schemas
    from nodes.evaluation import wanted
    from pbd.mcap_io import info, read_messages

    topics = sorted(e["topic"] for e in info(path)["streams"].values() if wanted(e["topic"]))
    for m in read_messages(path, topics=topics) if topics else ():
        try:
            msg = schemas.decode(m.payload)
        except schemas.SchemaError:
            continue
        hdr = getattr(msg, "header", None)
        yield m.key, int(hdr.stamp_ns if hdr is not None else m.publish_time_ns or 0), msg


def evaluate(run_dir: str, cell_section: dict | None, evaluator: Callable | None = None) -> tuple[dict | None, str]:
    """``(figures, '')`` of the run in ``run_dir`` by the run evaluator, or ``(None, why not)``."""
    mcap = Path(run_dir) / "run.mcap"
    if not mcap.exists():
        return None, f"no recording at {mcap}"
    try:
        evaluate_run, records_from_mcap = evaluator or _evaluator()
    except ImportError as e:
        return None, f"no run evaluator in this build ({e})"
    try:
        return evaluate_run(records_from_mcap(str(mcap)), cell_section), ""
    except Exception as e:  # noqa: BLE001 -- a run the evaluator cannot read is reported, never a traceback
        return None, f"{type(e).__name__}: {e}"


class _Bus:
    """The demo's hands on the bus: the master's task_state and the sim clock in, commands out."""

    def __init__(self, session, cell: str, master: str, cmd_key: str):
        from pbd import bus

        self.bus, self.session, self.cmd_key = bus, session, cmd_key
        self.states: queue.Queue = queue.Queue()
        self.sim_ns = 0
        self.seq = 0
        self.subs = [session.declare_subscriber(bus.key(cell, master, "task_state"), self._on_state),
                     session.declare_subscriber(bus.key(cell, "*", "clock"), self._on_clock)]

    def _on_state(self, smp):
        import schemas

        try:
            self.states.put(schemas.decode(smp.payload.to_bytes(), TaskState))
        except schemas.SchemaError:
            pass

    def _on_clock(self, smp):
        att = self.bus.unpack_attachment(smp.attachment.to_bytes() if smp.attachment is not None else None)
        if att is not None and att[2] > self.sim_ns:
            self.sim_ns = att[2]

    def send(self, cmd: TaskCommand) -> None:
        import schemas

        self.seq += 1
        self.session.put(self.cmd_key, schemas.encode(cmd),
                         attachment=self.bus.pack_attachment(schemas.type_name(TaskCommand), self.seq,
                                                             cmd.header.stamp_ns))

    def close(self):
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 -- the router may be closing
                pass


def run(opts: DemoOptions, console=None, evaluator: Callable | None = None) -> int:
    """``pbd demo``: see the module docstring. Returns the exit code."""
    from rich.console import Console

    out = console or Console(stderr=opts.json, highlight=False)
    p, master, notes = load_pipeline(opts)  # bad input: DemoError before anything starts or is written
    for n in notes:
        out.print(f"pbd demo: note: {n}", style="yellow", markup=False, soft_wrap=True)
    return _Run(opts, p, master, out, evaluator).run()


class _Run:
    """One ``pbd demo``: the launcher's supervision on a thread, the driver (:class:`Script`) on this one."""

    def __init__(self, opts: DemoOptions, p, master: str, out, evaluator):
        from pbd.launcher import Launcher
        from pbd.runs import resolve_run_dir

        self.opts, self.p, self.master, self.out, self.evaluator = opts, p, master, out, evaluator
        self.cmd_key = command_key(p, master)
        self.run_dir = resolve_run_dir(opts.record, p.name)
        mp = p.nodes[master].params
        if not mp.get("skill_file"):  # the taught skill lands in the run folder, for `pbd run SKILL --cycles N`
            mp["skill_file"] = str(self.run_dir / "skill.json")
        self.log = open(self.run_dir / "launch.log", "w", buffering=1)  # every node's lines, and the launcher's
        self.la = Launcher(p, record_dir=str(self.run_dir), switches={} if opts.rerun else {"rerun": None},
                           out=self.log)
        self.script = Script(METHODS[opts.method])
        self.result = RunResult(self.script, run_dir=str(self.run_dir))
        self.view = View(out, opts.method)
        self.wall: dict[str, float] = {}
        self.stop_asked = threading.Event()
        self.hands: _Bus | None = None
        self.thread = threading.Thread(target=self._supervise, name="pbd-demo-launcher", daemon=True)

    def _supervise(self):  # the launcher's start and supervision loop, beside the driver
        try:
            self.la.start()
            self.la.run()
        except BaseException as e:  # noqa: BLE001 -- reported as the pipeline's failure
            self.la.request_stop(f"the launcher failed: {type(e).__name__}: {e}")

    def _on_signal(self, signum, frame):
        self.result.interrupted = True
        self.stop_asked.set()

    def run(self) -> int:
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        t0 = time.monotonic()
        try:
            try:
                if self._start(t0):
                    self._drive()
            finally:
                self.view.stop(ok=self.script.done)
                self._stop()
                for s, h in old.items():  # from here a Ctrl-C interrupts (the evaluation) at once
                    signal.signal(s, h)
            if self.result.interrupted:
                code, message = outcome(self.result)
                self.out.print(f"pbd demo: {message}; the run so far: {shown(self.run_dir)}", style="red", markup=False,
                               soft_wrap=True)
                return code
            t = time.monotonic()
            with self.out.status("evaluating the run from its MCAP (truth included)"):
                self.result.figures, self.result.eval_error = evaluate(str(self.run_dir), self.p.cell_section,
                                                                       self.evaluator)
            self.wall["evaluate"] = time.monotonic() - t
            self.wall["total"] = time.monotonic() - t0
            return self._report()
        except KeyboardInterrupt:  # while evaluating
            self.out.print(f"pbd demo: interrupted; the run so far: {shown(self.run_dir)}", style="red", markup=False,
                           soft_wrap=True)
            return EXIT_INTERRUPTED
        finally:
            self.log.close()

    def _start(self, t0: float) -> bool:
        """Start every node; True once each is alive (the master subscribed) or has ended (a node the pipeline
        does not require); False (with the reason) when the pipeline failed, the wait timed out or Ctrl-C."""
        la, n = self.la, len(self.la.children)
        self.view.enter("starting", f"{n} processes, recording to {shown(self.run_dir)}")
        self.thread.start()
        deadline = t0 + self.opts.startup_timeout_s
        waiting = sorted(la.children)
        while not self.stop_asked.is_set() and not la._stop.is_set():
            with la._lock:
                alive = set(la.alive)
            waiting = [k for k, c in la.children.items() if k not in alive and not c.done]
            self.view.info(f"{n - len(waiting)}/{n} processes alive")
            if not waiting or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        self.wall["startup"] = time.monotonic() - t0
        if self.stop_asked.is_set():
            return False
        if la._stop.is_set() or not self.thread.is_alive():
            self.result.pipeline_failure = la.reason or "the pipeline stopped while starting"
            return False
        if waiting:
            log = shown(self.run_dir / "launch.log")
            self.result.pipeline_failure = (f"{', '.join(waiting)} not alive within "
                                            f"{self.opts.startup_timeout_s:g} s (see {log})")
            return False
        return True

    def _drive(self) -> None:
        """Teach, then execute, following the master's task_state, until it ends, Ctrl-C, the timeout or the
        pipeline failing; then, if the task did not end, abort (the master stops the robot in place)."""
        r, s, la = self.result, self.script, self.la
        h = self.hands = _Bus(la.router.session, self.p.cell, self.master, self.cmd_key)
        self.view.enter("teaching", f"teach by {s.method}")
        h.send(s.first(h.sim_ns))
        t1 = time.monotonic()
        while not (s.ended or self.stop_asked.is_set()):
            if la._stop.is_set():
                r.pipeline_failure = la.reason or "the pipeline stopped"
                break
            if time.monotonic() - t1 > self.opts.timeout_s:
                r.timed_out = self.opts.timeout_s
                break
            try:
                st = h.states.get(timeout=0.1)
            except queue.Empty:
                if s.last is None or s.last.state == "teach":  # the sim clock ticks on while the operator teaches
                    self.view.info(f"sim {h.sim_ns * 1e-9:6.1f} s  {s.last.reason if s.last else 'teach sent'}")
                continue
            cmd = s.on_state(st)
            self.view.transition(st)
            if cmd is not None:
                h.send(cmd)
        self.wall["task"] = time.monotonic() - t1
        if s.ended:
            time.sleep(1.0)  # the last samples (the robot at rest, the released sample) reach the recorder
            return
        why = "interrupted" if r.interrupted else "timeout" if r.timed_out else "pipeline failure"
        h.send(TaskCommand(header=Header(stamp_ns=h.sim_ns), command="abort", id=s.tag, reason=f"pbd demo: {why}"))
        end = time.monotonic() + 2.0
        while time.monotonic() < end:  # the master's answer: failed, the robot stopped in place
            try:
                st = h.states.get(timeout=0.1)
            except queue.Empty:
                continue
            self.view.transition(st)
            r.after_abort = st
            if st.state == "failed":
                break

    def _stop(self) -> None:
        """Every node stopped, producers first and the recorder last; the recording finalised."""
        if self.hands is not None:
            self.hands.close()
        t = time.monotonic()
        self.la.request_stop("pbd demo: " + ("interrupted" if self.result.interrupted else "finished"))
        if self.thread.is_alive():
            self.thread.join()
        if self.la.router is not None:
            self.la.stop()
        self.wall["stop"] = time.monotonic() - t

    def _report(self) -> int:
        from pbd.recorder import write_summary

        code, message = outcome(self.result)
        rep = report(self.result, self.opts, code, message, {k: round(v, 2) for k, v in self.wall.items()})
        rep["phases_wall_s"] = {k: round(v, 2) for k, v in self.view.phase_wall.items()}
        try:
            write_summary(self.run_dir / "summary.json", "demo", rep)
        except OSError as e:
            self.out.print(f"pbd demo: cannot write {self.run_dir / 'summary.json'}: {e}", markup=False)
        if self.opts.json:
            print(json.dumps(rep, indent=2, default=str))
        else:
            print_table(self.out, self.result, self.opts, self.wall, message, code)
        return code


def print_table(out, r: RunResult, opts: DemoOptions, wall: dict, message: str, code: int) -> None:
    from rich.markup import escape
    from rich.table import Table

    method = METHODS[opts.method]
    t = Table(title=f"pbd demo --method {opts.method}", title_justify="left")
    t.add_column("", no_wrap=True)
    t.add_column("this run", justify="right")
    t.add_column(f"paper, Table I ({method})", justify="right")
    for row in table_rows(r.figures, method):
        t.add_row(*map(escape, row))
    out.print(t)
    f = r.figures or {}
    phases = f.get("phases") or {}
    if phases:
        out.print("sim time per phase: " + ", ".join(f"{k} {v:.1f} s" for k, v in phases.items()
                                                     if isinstance(v, (int, float)) and k not in ("finished", "idle")),
                  highlight=False, soft_wrap=True)
    out.print(f"wall time: {wall.get('total', 0):.1f} s (start-up {wall.get('startup', 0):.1f} s, task "
              f"{wall.get('task', 0):.1f} s, stop {wall.get('stop', 0):.1f} s, evaluation "
              f"{wall.get('evaluate', 0):.1f} s)", highlight=False, soft_wrap=True)
    d = Path(r.run_dir)
    out.print(f"recording: {shown(d / 'run.mcap')}" + (f"  rerun: {shown(d / 'run.rrd')}" if opts.rerun else "")
              + f"  node logs: {shown(d / 'launch.log')}", highlight=False, markup=False, soft_wrap=True)
    if (d / "skill.json").exists():
        out.print(f"skill: {shown(d / 'skill.json')}  (every cycle: pbd run {shown(d / 'skill.json')} --cycles 20)",
                  highlight=False, markup=False, soft_wrap=True)
    if r.eval_error:
        out.print(f"evaluation: {r.eval_error}", markup=False, soft_wrap=True)
    if code == EXIT_OK:
        out.print(f"[green]{escape(message)}[/green]", soft_wrap=True)
    else:
        out.print(f"[red]pbd demo: {escape(message)}[/red]", soft_wrap=True)


def options_from_args(args) -> DemoOptions:
    """``pbd demo`` arguments (argparse namespace, see pbd.cli) -> DemoOptions (DemoError on bad values)."""
    return DemoOptions(method=args.method, seed=args.seed, rerun=not args.no_rerun, json=args.json,
                       record=args.record or "", timeout_s=args.timeout, startup_timeout_s=args.startup_timeout,
                       sets=tuple(args.set or ()), pipeline=args.pipeline or "")


def main(args) -> int:
    """The ``pbd demo`` command (called by pbd.cli with its parsed arguments)."""
    import sys

    try:
        opts = options_from_args(args)
        return run(opts)
    except DemoError as e:
        for line in str(e).splitlines():
            print(f"pbd demo: {line}", file=sys.stderr)
        return EXIT_USAGE

