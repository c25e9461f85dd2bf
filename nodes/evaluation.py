"""The run evaluator: the figures of a run (Table I's and the issue's), from its messages, ground truth included.

This is the one role allowed to read truth (DESIGN rule 6): :func:`evaluate_run` takes a run's decoded messages
``(key, stamp_ns, msg)`` in publish order (keys ``pbd/<cell>/<node>/<stream>``; :func:`records_from_mcap` reads
them from a run's MCAP, :class:`pbd.inproc.InProcRun` hands them over live) and the pipeline's ``cell:`` section,
and returns JSON-able figures:

* ``teach_time_s`` (s), ``user_len_m`` (m): from the run's ``pbd.Demonstration`` (grasp to release, the object's
  path), else the skill's plan (its demonstrated TCP length); None without either;
* ``opt_len_m`` (m): the object's path as executed, optimised and replanned, grasp to release of the first
  successful cycle (else the first), from the TCP poses (``sim_robot/ee_pose``) and the held object's offset in
  the TCP frame (the plan's ``object_in_tcp``); ``plan_len_m``: the global planner's TCP path length;
* ``replan_ms``: the local replanner's search time per answer (ms, wall time it reports);
* ``hole_err_mm``: per cycle, the hole estimate the master aligned to against the true hole nearest to it (mm);
* ``success``: every cycle inserted, by the master's verification AND the truth (the released sample's axis
  within the hole's rim, its bottom below the disk's top: ``nodes.demonstration.teaching.in_hole``);
* ``cycles``: per cycle ``cycle``, ``success``, ``master_ok``, ``truth_ok``, ``cycle_s`` (sim s from the cycle's
  start to done / failed), ``reason``, ``hole_err_mm``;
* ``phases``: sim time (s) per ``TaskState.phase``.

Also here: running a skill for N cycles (:func:`run_skill`, ``pbd run``) and the Table I study on synthetic
subjects (:func:`study`, ``pbd eval``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from typing import Iterable, Iterator

import numpy as np

log = logging.getLogger("evaluation")

Record = tuple[str, int, object]

#: the streams :func:`evaluate_run` reads (node/stream under the cell), so that a live run need keep only these
STREAMS = ("master/task_state", "master/gripper", "master/plan", "sim_robot/ee_pose", "sim_robot/truth/samples",
           "sim_robot/truth/holes", "hole_estimator/hole", "local_replanner/result", "*/demonstration")


def wanted(key: str) -> bool:
    """Whether :func:`evaluate_run` reads the stream ``key`` (``pbd/<cell>/<node>/<stream>``)."""
    parts = key.split("/", 2)
    if len(parts) < 3:
        return False
    rest = parts[2]
    return rest in _EXACT or rest.endswith("/demonstration")


_EXACT = frozenset(s for s in STREAMS if "*" not in s)


def records_from_mcap(path: str | os.PathLike) -> Iterator[Record]:
    """The decoded messages of a recorded run, ``(key, stamp_ns, msg)`` in the order they were recorded; samples
    whose type this build does not know, or that fail to decode, are skipped (counted in the log)."""
    import schemas
    from pbd.mcap_io import read_messages

    bad = 0
    for m in read_messages(path):
        try:
            msg = schemas.decode(m.payload)
        except Exception:  # noqa: BLE001 -- an unknown or damaged sample is not a figure
            bad += 1
            continue
        yield m.key, int(m.pub_ns or getattr(getattr(msg, "header", None), "stamp_ns", 0) or 0), msg
    if bad:
        log.warning("%s: %d samples not decoded (unknown type or damaged)", path, bad)


def _stream(key: str) -> str:
    parts = key.split("/", 3)
    return "/".join(parts[2:]) if len(parts) >= 4 else ""


def _path_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


@dataclasses.dataclass
class _Cycle:
    n: int
    start_ns: int
    end_ns: int = 0
    state: str = ""
    reason: str = ""
    close_ns: int | None = None
    open_ns: int | None = None
    hole: np.ndarray | None = None  # the estimate aligned to (position, m)
    hole_ns: int = 0


def evaluate_run(records: Iterable[Record], cell_section: dict | None) -> dict:
    """The figures of one run (see the module docstring). ``cell_section``: the pipeline's ``cell:`` section
    (the cell's sample heights, hole size and disk height decide what "in the hole" means)."""
    from pbd.contract import cell_section as full_section

    demo = plan = None
    states: list = []
    ee_t: list[int] = []
    ee_p: list[np.ndarray] = []
    truth_samples: list = []
    truth_holes: list = []
    replan_ms: list[float] = []
    cycles: list[_Cycle] = []
    last_hole = None
    last_ns = 0
    for key, stamp, msg in records:
        s = _stream(key)
        last_ns = max(last_ns, int(stamp or 0))
        if s == "master/task_state":
            states.append((stamp, msg))
            c = cycles[-1] if cycles else None
            if msg.cycle >= 1 and msg.cycle > (c.n if c is not None else 0) and msg.state not in ("done", "failed"):
                cycles.append(_Cycle(msg.cycle, stamp))  # the first state of a new cycle number
            elif c is not None and not c.state and msg.state in ("done", "failed"):
                c.end_ns, c.state, c.reason = stamp, msg.state, msg.reason
            elif c is not None and msg.state == "align" and msg.previous != "align" and last_hole is not None:
                c.hole, c.hole_ns = last_hole.pose.position.copy(), last_hole.header.stamp_ns
        elif s == "master/gripper" and cycles:
            c = cycles[-1]
            if msg.action == "close" and c.close_ns is None:
                c.close_ns = stamp
            elif msg.action == "open" and c.close_ns is not None and c.open_ns is None:
                c.open_ns = stamp
        elif s == "master/plan":
            plan = msg
        elif s == "sim_robot/ee_pose":
            ee_t.append(stamp)
            ee_p.append(msg.pose.matrix())
        elif s == "sim_robot/truth/samples":
            truth_samples.append((stamp, msg))
        elif s == "sim_robot/truth/holes":
            truth_holes.append((stamp, msg))
        elif s == "hole_estimator/hole":
            if msg.found:
                last_hole = msg
        elif s == "local_replanner/result":
            if msg.success:
                replan_ms.append(float(msg.plan_time_s) * 1e3)
        elif s.endswith("demonstration") and type(msg).__name__ == "Demonstration":
            demo = msg
    cell = _cell(full_section(cell_section))
    ee_t_a = np.asarray(ee_t, np.int64)
    obj_in_tcp = plan.object_in_tcp.matrix() if plan is not None else None
    held = plan.held_object if plan is not None else (demo.object if demo is not None else "")
    out_cycles = []
    for c in cycles:
        master_ok = c.state == "done"
        truth_ok = _inserted(cell, truth_samples, truth_holes, held, c.end_ns) if c.state else False
        err = None
        if c.hole is not None:
            h = _at(truth_holes, c.hole_ns)
            if h is not None:
                err = float(np.min(np.linalg.norm(h.positions - c.hole, axis=1)) * 1e3)
        out_cycles.append({"cycle": c.n, "success": bool(master_ok and truth_ok), "master_ok": master_ok,
                           "truth_ok": truth_ok, "cycle_s": ((c.end_ns or last_ns) - c.start_ns) * 1e-9,
                           "reason": c.reason or "not finished", "hole_err_mm": err})
    opt_len = None
    pick = next((c for c, o in zip(cycles, out_cycles) if o["success"]), cycles[0] if cycles else None)
    if pick is not None and pick.close_ns is not None and obj_in_tcp is not None and len(ee_t_a):
        end = pick.open_ns if pick.open_ns is not None else pick.end_ns or last_ns
        sel = (ee_t_a >= pick.close_ns) & (ee_t_a <= end)
        if sel.sum() > 1:
            T = np.asarray(ee_p)[sel] @ obj_in_tcp
            opt_len = _path_length(T[:, :3, 3])
    if demo is not None:
        teach, user = float(demo.teach_time_s), float(demo.object_path_length)
    else:
        teach, user = None, (float(plan.demo_tcp_length) if plan is not None else None)
    phases: dict[str, float] = {}
    for (t0, m), (t1, _) in zip(states, states[1:] + [(last_ns, None)]):
        phases[m.phase or m.state] = phases.get(m.phase or m.state, 0.0) + max(0, t1 - t0) * 1e-9
    return {
        "teach_time_s": teach, "user_len_m": user, "opt_len_m": opt_len,
        "plan_len_m": float(plan.path.tcp_length) if plan is not None and plan.path.tcp_length else None,
        "reduction_pct": (100.0 * (1.0 - opt_len / user) if opt_len is not None and user else None),
        "replan_ms": replan_ms,
        "hole_err_mm": [o["hole_err_mm"] for o in out_cycles],
        "success": bool(out_cycles) and all(o["success"] for o in out_cycles),
        "cycles": out_cycles,
        "phases": phases,
        "final_state": states[-1][1].state if states else "",
        "final_reason": states[-1][1].reason if states else "",
    }


_CELLS: dict = {}


def _cell(section: dict):
    import json

    from sim.cell import cell_from_section

    k = json.dumps(section, sort_keys=True, default=str)
    if k not in _CELLS:
        _CELLS[k] = cell_from_section(section)
    return _CELLS[k]


def _at(series: list, stamp_ns: int, after: bool = False):
    """The message of ``series`` [(stamp, msg)] nearest to ``stamp_ns`` (with ``after``: the first at or after)."""
    if not series:
        return None
    ts = np.fromiter((t for t, _ in series), np.int64, len(series))
    if after:
        i = int(np.searchsorted(ts, stamp_ns))
        return series[i][1] if i < len(series) else None
    return series[int(np.argmin(np.abs(ts - stamp_ns)))][1]


def _inserted(cell, samples: list, holes: list, held: str, stamp_ns: int) -> bool:
    """Truth: at ``stamp_ns`` (the first truth sample at or after it) the sample ``held`` sits in a hole."""
    from nodes.demonstration.teaching import in_hole

    s, h = _at(samples, stamp_ns, after=True), _at(holes, stamp_ns, after=True)
    if s is None or h is None or held not in s.names:
        return False
    i = s.names.index(held)
    p = s.positions[i]
    j = int(np.argmin(np.linalg.norm(h.positions[:, :2] - p[:2], axis=1)))
    k = list(cell.sample_body_names).index(held) if held in cell.sample_body_names else i
    return in_hole(cell, p, h.positions[j], k)


def _finite(x) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


# ---------------------------------------------------------------- running a skill for N cycles (pbd run)

METHOD_PIPELINES = {"kinesthetic": "pipelines/kinesthetic.yaml", "teleoperation": "pipelines/teleop.yaml",
                    "pendant": "pipelines/pendant.yaml"}


def skill_pipeline(skill_path: str) -> str:
    """The pipeline a skill file runs in: the one named in its parameters (``params.pipeline``), else the task
    pipeline of its teaching method."""
    from nodes.master.skill import load
    from pbd.pipeline import repo_root

    sk = load(skill_path)
    name = sk.params.get("pipeline") or METHOD_PIPELINES.get(sk.method, "pipelines/kinesthetic.yaml")
    return name if os.path.isabs(name) or os.path.exists(name) else os.path.join(repo_root(), name)


def _finished(states: list, cycles: int) -> bool:
    return any(m.state == "failed" for m in states) or sum(m.state == "done" and m.cycle >= 1 for m in states) >= cycles


def _cycle_summary(fig: dict) -> dict:
    cyc = fig["cycles"]
    ok = [c["cycle_s"] for c in cyc if c["success"]]
    rep = fig["replan_ms"]
    return {"cycles_run": len(cyc), "successes": sum(c["success"] for c in cyc),
            "success_rate": (sum(c["success"] for c in cyc) / len(cyc)) if cyc else 0.0,
            "cycle_s_p50": float(np.median(ok)) if ok else None,
            "replan_ms_mean": float(np.mean(rep)) if rep else None,
            "replan_ms_p99": float(np.percentile(rep, 99)) if rep else None,
            "hole_err_mm_mean": (float(np.mean([e for e in fig["hole_err_mm"] if e is not None]))
                                 if any(e is not None for e in fig["hole_err_mm"]) else None)}


def run_skill(skill_path: str, cycles: int, seed: int = 0, inproc: bool = True, pipeline: str | None = None,
              record: str | None = None, overrides: Iterable[str] = (), on_state=None,
              max_sim_s_per_cycle: float = 120.0, extra_records: Iterable[Record] = ()) -> dict:
    """Run the skill in ``skill_path`` for ``cycles`` polishing cycles (the disk at a new angle each, seeded by
    ``seed``), in process (:class:`pbd.inproc.InProcRun`) or as processes (``pbd launch``), and evaluate it.

    ``pipeline``: default :func:`skill_pipeline`; ``record``: a run folder for the MCAP (in process: optional;
    as processes: a temporary one when None); ``on_state(TaskState)``: called at every transition;
    ``extra_records``: records evaluated with the run's (the demonstration the skill came from).
    Returns :func:`evaluate_run`'s figures plus ``success_rate``, ``cycle_s_p50``, ``replan_ms_mean`` /
    ``_p99``, ``wall_s``, ``sim_s`` and, in process, ``inproc`` (where the wall time went)."""
    import time

    from pbd.contract import header
    from pbd.pipeline import load
    from schemas import TaskCommand

    if cycles < 1:
        raise ValueError(f"cycles must be >= 1, got {cycles}")
    skill_path = os.path.abspath(skill_path)
    from nodes.master.skill import load as load_skill

    load_skill(skill_path)  # a bad file: SkillError naming it, before anything starts
    pipeline = pipeline or skill_pipeline(skill_path)
    over = [f"sim_robot.seed={int(seed)}", *overrides]
    t0 = time.perf_counter()
    records: list = list(extra_records)
    states: list = []

    def keep(key, stamp, msg):
        if wanted(key):
            records.append((key, stamp, msg))
            if key.endswith("master/task_state"):
                states.append(msg)
                if on_state is not None:
                    on_state(msg)

    cmd = TaskCommand(command="run", cycles=int(cycles), skill=skill_path, id=f"run-{seed}")
    extra: dict = {}
    if inproc:
        from pbd.inproc import InProcRun

        p = load(pipeline, overrides=over)
        skip = [n for n, c in p.nodes.items() if not c.required and not c.spec.sink]  # e.g. the unused obstacle map
        run = InProcRun(p, skip=skip, record=record, on_record=keep)
        run.run_for(0.5)  # the robot publishes, the master hears it
        cmd.header = header(run.now_ns)
        run.inject("operator/command", cmd)
        run.run_until(lambda r: _finished(states, cycles), max_sim_s=max_sim_s_per_cycle * cycles)
        extra["inproc"] = run.close()
        sim_s = run.now_ns * 1e-9
        section = p.cell_section
    else:
        sim_s, section = _run_processes(pipeline, over, cmd, cycles, record, keep, states,
                                        max_wall_s=max_sim_s_per_cycle * cycles * 4)
    fig = evaluate_run(records, section)
    fig.update(_cycle_summary(fig))
    fig.update(wall_s=time.perf_counter() - t0, sim_s=sim_s, pipeline=pipeline, seed=int(seed), **extra)
    return fig


def _run_processes(pipeline: str, over: list, cmd, cycles: int, record, keep, states, max_wall_s: float):
    """``pbd launch`` the pipeline, send ``cmd`` to the master, wait until the run ends, stop, read the MCAP."""
    import tempfile
    import threading
    import time

    import schemas
    from pbd import bus
    from pbd.launcher import Launcher
    from pbd.pipeline import load

    p = load(pipeline, overrides=over)
    tmp = None
    if record is None:
        tmp = tempfile.TemporaryDirectory(prefix="pbd-run-")
        record = os.path.join(tmp.name, "run")
    la = Launcher(p, record_dir=str(record), switches={"rerun": None}, quiet=True, out=open(os.devnull, "w"))
    seen: list = []
    try:
        la.start()
        if not la.wait_alive(timeout=240):
            raise RuntimeError(f"{pipeline}: not every node came alive: {la.reason or 'timeout'}")
        th = threading.Thread(target=la.run, daemon=True)
        th.start()
        s = bus.open_client(la.router.endpoint)
        sub = s.declare_subscriber(f"pbd/{p.cell}/master/task_state",
                                   lambda smp: seen.append(schemas.decode(smp.payload.to_bytes())))
        time.sleep(1.0)
        cmd.header.stamp_ns = 0
        s.put(f"pbd/{p.cell}/operator/command", schemas.encode(cmd),
              attachment=bus.pack_attachment(schemas.type_name(type(cmd)), 1, 0))
        deadline = time.monotonic() + max_wall_s
        while time.monotonic() < deadline and not _finished(seen, cycles) and th.is_alive():
            time.sleep(0.2)
        time.sleep(1.0)  # the last states reach the recorder
        sub.undeclare()
        s.close()
        la.request_stop("pbd run: finished")
        th.join(60)
    finally:
        if la.router is not None:
            la.stop()
    sim_s = 0.0
    for key, stamp, msg in records_from_mcap(os.path.join(str(record), "run.mcap")):
        keep(key, stamp, msg)
        sim_s = max(sim_s, stamp * 1e-9)
    if tmp is not None:
        tmp.cleanup()
    return sim_s, p.cell_section


__all__ = ["evaluate_run", "records_from_mcap", "wanted", "STREAMS", "run_skill", "skill_pipeline"]
