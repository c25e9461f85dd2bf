"""The run evaluator: the figures of a run (Table I's and the issue's), from its messages, ground truth included.

This is the one role allowed to read truth (DESIGN rule 6): :func:`evaluate_run` takes a run's decoded messages
``(key, stamp_ns, msg)`` in publish order (keys ``pbd/<cell>/<node>/<stream>``; :func:`records_from_mcap` reads
them from a run's MCAP, :class:`pbd.inproc.InProcRun` hands them over live) and the pipeline's ``cell:`` section,
and returns JSON-able figures:

* ``teach_time_s`` (s), ``user_len_m`` (m): from the run's ``pbd.Demonstration`` (grasp to release, the object's
  path), else the skill's plan (its demonstrated TCP length); None without either;
* ``opt_len_m`` (m): Table I's optimised trajectory: the held object's path along the optimisation's answer
  (``global_planner/result``), grasp to release, to the demonstrated target as the user's is
  (:func:`plan_object_length`); without that answer in the records, the executed one;
* ``exec_len_m`` (m): the object's path as executed (observation pose and replanned tail included), grasp to
  release of the first successful cycle (else the first), from the TCP poses (``sim_robot/ee_pose``) and the held
  object's offset in the TCP frame (the plan's ``object_in_tcp``); ``plan_len_m``: the global planner's TCP path
  length;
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
import time
from typing import Iterable, Iterator

import numpy as np

log = logging.getLogger("evaluation")

Record = tuple[str, int, object]

#: the streams :func:`evaluate_run` reads (node/stream under the cell), so that a live run need keep only these
STREAMS = ("master/task_state", "master/gripper", "master/plan", "sim_robot/ee_pose", "sim_robot/truth/samples",
           "sim_robot/truth/holes", "hole_estimator/hole", "local_replanner/result", "global_planner/result",
           "*/demonstration")


def wanted(key: str) -> bool:
    """Whether :func:`evaluate_run` reads the stream ``key`` (``pbd/<cell>/<node>/<stream>``)."""
    parts = key.split("/", 2)
    if len(parts) < 3:
        return False
    rest = parts[2]
    return rest in _EXACT or rest.endswith("/demonstration")


_EXACT = frozenset(s for s in STREAMS if "*" not in s)


def records_from_mcap(path: str | os.PathLike, only=None) -> Iterator[Record]:
    """The decoded messages of a recorded run, ``(key, stamp_ns, msg)`` in the order they were recorded; samples
    whose type this build does not know, or that fail to decode, are skipped (counted in the log). ``only``: a
    predicate on the key (e.g. :func:`wanted`): other samples are not even decoded."""
    import schemas
    from pbd.mcap_io import read_messages

    bad = 0
    for m in read_messages(path):
        if only is not None and not only(m.key):
            continue
        try:
            msg = schemas.decode(m.payload)
        except Exception:  # noqa: BLE001 -- an unknown or damaged sample is not a figure
            bad += 1
            continue
        hdr = getattr(msg, "header", None)
        yield m.key, int(hdr.stamp_ns if hdr is not None else m.publish_time_ns or 0), msg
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


def evaluate_run(records: Iterable[Record], cell_section: dict | None, keep_paths: bool = False) -> dict:
    """The figures of one run (see the module docstring). ``cell_section``: the pipeline's ``cell:`` section
    (the cell's sample heights, hole size and disk height decide what "in the hole" means). ``keep_paths``: also
    ``paths`` (m, base frame): ``demo`` the demonstrated object path and ``executed`` the executed one (grasp to
    release), ``replan_start`` the object where the first spliced tail began (Fig. 6's point B)."""
    from pbd.contract import cell_section as full_section

    demo = plan = optimised = None
    states: list = []
    ee_t: list[int] = []
    ee_pos: list[np.ndarray] = []  # TCP positions and orientations: the poses are built only where needed
    ee_quat: list[np.ndarray] = []
    truth_samples: list = []
    truth_holes: list = []
    replan_ms: list[float] = []
    replan_starts: list[int] = []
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
        elif s == "global_planner/result" and msg.success and "transport" in msg.segment_kinds:
            optimised = msg  # the optimisation's answer (the skill), not a free move's
        elif s == "sim_robot/ee_pose":
            ee_t.append(stamp)
            ee_pos.append(msg.pose.position)
            ee_quat.append(msg.pose.orientation)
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
                replan_starts.append(int(msg.start_ns))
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
    paths: dict = {}
    pick = next((c for c, o in zip(cycles, out_cycles) if o["success"]), cycles[0] if cycles else None)
    if pick is not None and pick.close_ns is not None and obj_in_tcp is not None and len(ee_t_a):
        end = pick.open_ns if pick.open_ns is not None else pick.end_ns or last_ns
        sel = (ee_t_a >= pick.close_ns) & (ee_t_a <= end)
        if sel.sum() > 1:
            P = (_matrices(np.asarray(ee_pos)[sel], np.asarray(ee_quat)[sel]) @ obj_in_tcp)[:, :3, 3]
            opt_len = _path_length(P)
            paths["executed"] = P.round(5).tolist()
            b = [t for t in replan_starts if pick.close_ns <= t <= end]
            if b:
                paths["replan_start"] = P[int(np.searchsorted(ee_t_a[sel], b[0]).clip(0, len(P) - 1))].tolist()
    if demo is not None and len(demo.object_positions):
        paths["demo"] = np.asarray(demo.object_positions)[_grasp_to_release(demo)].round(5).tolist()
    if demo is not None:
        teach, user = float(demo.teach_time_s), float(demo.object_path_length)
    else:
        teach, user = None, (float(plan.demo_tcp_length) if plan is not None else None)
    phases: dict[str, float] = {}
    for (t0, m), (t1, _) in zip(states, states[1:] + [(last_ns, None)]):
        phases[m.phase or m.state] = phases.get(m.phase or m.state, 0.0) + max(0, t1 - t0) * 1e-9
    skill_len = plan_object_length(cell, optimised) if optimised is not None else None
    exec_len, opt_len = opt_len, (skill_len if skill_len is not None else opt_len)
    return {
        "teach_time_s": teach, "user_len_m": user, "opt_len_m": opt_len, "exec_len_m": exec_len,
        "plan_len_m": float(plan.path.tcp_length) if plan is not None and plan.path.tcp_length else None,
        "reduction_pct": (100.0 * (1.0 - opt_len / user) if opt_len is not None and user else None),
        "replan_ms": replan_ms,
        "hole_err_mm": [o["hole_err_mm"] for o in out_cycles],
        "success": bool(out_cycles) and all(o["success"] for o in out_cycles),
        "cycles": out_cycles,
        "phases": phases,
        "final_state": states[-1][1].state if states else "",
        "final_reason": states[-1][1].reason if states else "",
        **({"paths": paths} if keep_paths else {}),
    }


def _matrices(positions: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """(k, 4, 4) transforms of k positions [m] and quaternions (w, x, y, z): ``Pose.matrix`` of each, at once."""
    from schemas.geometry import quat_to_mat

    T = np.zeros((len(positions), 4, 4))
    T[:, :3, :3] = quat_to_mat(quats)
    T[:, :3, 3] = positions
    T[:, 3, 3] = 1.0
    return T


_CELLS: dict = {}


def _cell(section: dict):
    import json

    from sim.cell import cell_from_section

    k = json.dumps(section, sort_keys=True, default=str)
    if k not in _CELLS:
        _CELLS[k] = cell_from_section(section)
    return _CELLS[k]


def _at(series: list, stamp_ns: int, after: bool = False):
    """The message of ``series`` [(stamp, msg)] nearest to ``stamp_ns`` (with ``after``: the first at or after, else
    the last: a run may end on the stamp that decided it, before the next truth sample)."""
    if not series:
        return None
    ts = np.fromiter((t for t, _ in series), np.int64, len(series))
    if after:
        i = int(np.searchsorted(ts, stamp_ns))
        return series[min(i, len(series) - 1)][1]
    return series[int(np.argmin(np.abs(ts - stamp_ns)))][1]


def _inserted(cell, samples: list, holes: list, held: str, stamp_ns: int) -> bool:
    """Truth: at ``stamp_ns`` (the first truth sample at or after it, else the last) the sample ``held`` sits in a
    hole."""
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
              max_sim_s_per_cycle: float = 120.0, extra_records: Iterable[Record] = (),
              keep_paths: bool = False) -> dict:
    """Run the skill in ``skill_path`` for ``cycles`` polishing cycles (the disk at a new angle each, seeded by
    ``seed``), in process (:class:`pbd.inproc.InProcRun`) or as processes (``pbd launch``), and evaluate it.

    ``pipeline``: default :func:`skill_pipeline`; ``record``: a run folder for the MCAP (in process: optional;
    as processes: a temporary one when None); ``on_state(TaskState)``: called at every transition;
    ``extra_records``: records evaluated with the run's (the demonstration the skill came from).
    Returns :func:`evaluate_run`'s figures plus ``success_rate``, ``cycle_s_p50``, ``replan_ms_mean`` /
    ``_p99``, ``wall_s``, ``sim_s`` and, in process, ``inproc`` (where the wall time went)."""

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

    def keep(key, stamp, msg, live=True):
        if wanted(key):
            records.append((key, stamp, msg))
            if key.endswith("master/task_state"):
                states.append(msg)
                if on_state is not None and live:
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
        sim_s, section = _run_processes(pipeline, over, cmd, cycles, record, keep, on_state,
                                        max_wall_s=max_sim_s_per_cycle * cycles * 4)
    fig = evaluate_run(records, section, keep_paths=keep_paths)
    fig.update(_cycle_summary(fig))
    if not _finished(states, cycles):
        fig["final_reason"] = (f"not finished within {max_sim_s_per_cycle * cycles:g} s of sim time (last state "
                               f"{fig['final_state'] or 'none'}: {fig['final_reason']})")
    fig.update(wall_s=time.perf_counter() - t0, sim_s=sim_s, pipeline=pipeline, seed=int(seed), **extra)
    return fig


def _run_processes(pipeline: str, over: list, cmd, cycles: int, record, keep, on_state, max_wall_s: float):
    """``pbd launch`` the pipeline, send ``cmd`` to the master, wait until the run ends (``on_state`` given each
    task state as it comes), stop, then hand the recorded messages to ``keep``."""
    import tempfile
    import threading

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

    def heard(smp):
        m = schemas.decode(smp.payload.to_bytes())
        seen.append(m)
        if on_state is not None:
            on_state(m)

    try:
        la.start()
        if not la.wait_alive(timeout=240):
            raise RuntimeError(f"{pipeline}: not every node came alive: {la.reason or 'timeout'}")
        th = threading.Thread(target=la.run, daemon=True)
        th.start()
        s = bus.open_client(la.router.endpoint)
        sub = s.declare_subscriber(f"pbd/{p.cell}/master/task_state", heard)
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
    for key, stamp, msg in records_from_mcap(os.path.join(str(record), "run.mcap"), only=wanted):
        keep(key, stamp, msg, live=False)
        sim_s = max(sim_s, stamp * 1e-9)
    if tmp is not None:
        tmp.cleanup()
    return sim_s, p.cell_section


__all__ = ["evaluate_run", "records_from_mcap", "wanted", "STREAMS", "run_skill", "skill_pipeline"]


# ---------------------------------------------------------------- the Table I study on synthetic subjects (pbd eval)

#: Table I of the paper (teaching time s, ease of use 0-10, user and optimised trajectory m; None: "/")
PAPER = {"pendant": {"teach_time_s": 85.16, "ease": 5.80, "user_len_m": None, "opt_len_m": None},
         "kinesthetic": {"teach_time_s": 22.15, "ease": 1.00, "user_len_m": 1.02, "opt_len_m": 0.81},
         "teleoperation": {"teach_time_s": 49.75, "ease": 5.00, "user_len_m": 1.21, "opt_len_m": 0.86}}
PAPER_REDUCTION = {"kinesthetic": 20.3, "teleoperation": 28.9, "all": 26.4}  # % shorter (text of section V)
METHOD_NAMES = {"teleop": "teleoperation", "teleoperation": "teleoperation", "kinesthetic": "kinesthetic",
                "pendant": "pendant"}
#: the methods whose demonstrations are optimised and executed (the paper: teleoperation and kinesthetic)
EXECUTED = ("kinesthetic", "teleoperation")
#: CPU time of one trial per method relative to the pendant's, to schedule the study's trials longest first
#: (measured, one trial each: teleoperation ~70 s, kinesthetic ~25 s, pendant ~6 s: taught only)
TRIAL_COST = {"teleoperation": 12.0, "kinesthetic": 4.0, "pendant": 1.0}


def teach_skill(pipeline: str, method: str, subject: int, seed: int, skill_path: str, optimise: bool = True) -> tuple:
    """A synthetic subject (``operator.SUBJECTS[subject]``, cycled) teaches ``method`` on the pipeline's cell (the
    disk as described; ``nodes.demonstration.teaching.teach_once``), the master's logic and the global planner's
    (the pipeline's parameters) turn it into a skill saved at ``skill_path`` (with ``optimise`` False: not, the
    demonstration alone). Returns (TeachResult, the Demonstration as on the bus, skill or None, reason, the global
    planner's pbd.PlanResult or None)."""
    import schemas
    from nodes.demonstration.teaching import teach_once
    from pbd.contract import header
    from pbd.pipeline import load
    from schemas import JointState, TaskCommand

    p = load(pipeline)
    cell = _cell(p.cell_section)
    r = teach_once(cell, method, subject, seed=seed)
    demo = schemas.decode(schemas.encode(r.demo))  # what the bus would carry
    if not (r.completed and r.in_hole):
        return r, demo, None, f"demonstration failed: {r.reason or 'sample not in the hole'}", None
    if not optimise:
        return r, demo, None, "", None
    mc, gc = p.nodes["master"], p.nodes["global_planner"]
    master = mc.spec.make_logic({**mc.params, "skill_file": str(skill_path)}, cell=cell, node_name="master")
    planner = gc.spec.make_logic(gc.params, cell=cell, node_name="global_planner")
    n = len(cell.arm_joint_names)
    master.handle("joint_states", JointState(header=header(1_000_000, "base"), name=list(cell.arm_joint_names),
                                             position=demo.positions[0], velocity=np.zeros(n), effort=np.zeros(n)))
    master.handle("command", TaskCommand(header=header(2_000_000), command="teach", method=method))
    out = dict(master.handle("demonstration", demo))
    if "plan_request" not in out:
        return r, demo, None, f"the master refused the demonstration: {master.m.reason}", None
    res = dict(planner.handle("request", schemas.decode(schemas.encode(out["plan_request"])))).get("result")
    if res is None or not res.success:
        return r, demo, None, f"optimisation failed: {res.reason if res is not None else 'no answer'}", None
    res = schemas.decode(schemas.encode(res))
    master.handle("plan_result", res)
    if master.m.state != "ready":
        return r, demo, None, f"no skill: {master.m.reason}", None
    return r, demo, master.m.skill, "", res


def trial(method: str, subject: int, trial_index: int, seed: int, pipeline: str | None = None,
          keep_paths: bool = True, exec_overrides: Iterable[str] = ()) -> dict:
    """One trial of the study: teach (subject ``subject``, seeded), optimise, execute the optimised + replanned
    skill in process for one cycle with the disk at a new angle (``sim_robot.seed`` from the trial's seed), and
    replay the demonstration directly to the moved hole (the same angle). Pendant demonstrations are only taught
    (the paper optimises the other two). ``exec_overrides``: ``node.param=value`` for the execution's pipeline
    (e.g. ``sim_robot.sleep=true``). Returns a JSON-able row, with ``wall`` and ``cpu`` (s per stage)."""
    import tempfile

    from nodes.demonstration.teaching import replay

    method = METHOD_NAMES[method]
    s = int(seed) * 10_000 + subject * 100 + trial_index  # the subject's motion and the disk's new angle
    pipeline = pipeline or _pipeline_for(method)
    row: dict = {"method": method, "subject": subject, "trial": trial_index, "seed": s, "wall": {}, "cpu": {}}
    clock = _Stages(row)
    with tempfile.TemporaryDirectory(prefix="pbd-trial-") as tmp:
        skill_path = os.path.join(tmp, "skill.json")
        # a method only taught (the pendant) is not optimised either: nothing would use the skill
        r, demo, skill, why, res = teach_skill(pipeline, method, subject, s, skill_path,
                                               optimise=method in EXECUTED)
        clock.lap("teach_optimise")
        row.update(teach_time_s=float(demo.teach_time_s), user_len_m=float(demo.object_path_length),
                   demo_ok=bool(r.completed and r.in_hole), reason=why)
        if keep_paths:
            row["demo_path"] = np.asarray(demo.object_positions)[_grasp_to_release(demo)].round(5).tolist()
        if method not in EXECUTED or skill is None:
            clock.total()
            return row
        from pbd.pipeline import load

        cell = _cell(load(pipeline).cell_section)
        sim_seed, angle = _moved_disk(cell, s)
        rp = replay(cell, demo, seed=s, disk_angle=angle)
        clock.lap("replay")
        row.update(success_replay=bool(rp["in_hole"]), replay_reason=rp["reason"], disk_angle=angle,
                   sim_seed=sim_seed)
        demo_key = f"pbd/{load(pipeline).cell}/demonstration/demonstration"
        fig = run_skill(skill_path, 1, seed=sim_seed, pipeline=pipeline, keep_paths=keep_paths,
                        overrides=list(exec_overrides),
                        extra_records=[(demo_key, int(demo.header.stamp_ns), demo),
                                       (f"pbd/{load(pipeline).cell}/global_planner/result",
                                        int(res.header.stamp_ns), res)])
        clock.lap("execute")
    row.update(success_optimized=bool(fig["success"]), opt_len_m=fig["opt_len_m"], exec_len_m=fig["exec_len_m"],
               plan_len_m=fig["plan_len_m"],
               replan_ms=fig["replan_ms"], hole_err_mm=fig["hole_err_mm"], exec_reason=fig["final_reason"],
               exec_sim_s=fig["sim_s"], inproc_nodes_busy_s={k: v["busy_s"] for k, v in fig["inproc"]["nodes"].items()},
               inproc_nodes_cpu_s={k: v.get("cpu_s", 0.0) for k, v in fig["inproc"]["nodes"].items()})
    if keep_paths:
        row["exec_path"] = fig.get("paths", {}).get("executed")
        row["replan_start"] = fig.get("paths", {}).get("replan_start")
    clock.total()
    return row


class _Stages:
    """Wall and CPU time (this process's) per stage of a trial, into ``row["wall"]`` / ``row["cpu"]`` (s): the
    CPU figures hold on a loaded machine, where the wall ones stretch."""

    def __init__(self, row: dict):

        self.row, self.wall, self.cpu = row, time.perf_counter, time.process_time
        self.w0 = self.w = self.wall()
        self.c0 = self.c = self.cpu()

    def lap(self, stage: str) -> None:
        w, c = self.wall(), self.cpu()
        self.row["wall"][stage], self.row["cpu"][stage] = w - self.w, c - self.c
        self.w, self.c = w, c

    def total(self) -> None:
        self.row["wall"]["total"], self.row["cpu"]["total"] = self.wall() - self.w0, self.cpu() - self.c0


def _moved_disk(cell, seed: int, min_shift_m: float = 0.002) -> tuple[int, float]:
    """(sim_robot seed, the disk angle its first cycle draws) for a trial: the first seed from ``seed + 1`` on
    whose angle moves every hole at least ``min_shift_m`` away from where the holes were at teaching time (the
    cell's own seed draws the described angle: that seed would not move the disk at all)."""
    from sim.robot import SimRobot

    before = cell.hole_poses()[:, :3, 3]
    k = seed + 1
    while True:
        angle = SimRobot(cell, seed=k).next_cycle()
        after = cell.hole_poses(angle)[:, :3, 3]
        if np.min(np.linalg.norm(after[:, None, :2] - before[None, :, :2], axis=2)) >= min_shift_m:
            return k, angle
        k += 7919


def _pipeline_for(method: str) -> str:
    """The in-process pipeline a method's trials execute in: the task pipeline of the method when it exists and
    holds the master, else the kinesthetic one (the skill's execution does not depend on how it was taught)."""
    from pbd.pipeline import repo_root

    for name in (METHOD_PIPELINES.get(method), METHOD_PIPELINES["kinesthetic"]):
        path = os.path.join(repo_root(), name)
        if os.path.exists(path):
            try:
                with open(path) as f:
                    if "type: master" in f.read():
                        return path
            except OSError:
                pass
    return os.path.join(repo_root(), METHOD_PIPELINES["kinesthetic"])


HELD = ("grasp_retreat", "transport", "alignment_insertion")  # the segments from the grasp to the release
_KIN: dict = {}  # id(cell) -> (cell, its Kinematics)


def plan_object_length(cell, result, per_knot: int = 8) -> float | None:
    """The held object's path length [m] along an optimisation's answer (``pbd.PlanResult`` of a demonstration):
    its segments from the grasp to the release (``HELD``), to the demonstrated target, as the demonstration's own
    ``object_path_length`` is: Table I's "optimised trajectory" (the observation pose and the local replanning
    come at execution). Each segment's joint path is subdivided ``per_knot`` times between knots (linearly in
    joint space) before the forward kinematics; the object sits at the result's ``object_in_tcp``."""
    from sim.kinematics import Kinematics

    parts = [np.asarray(tr.positions, float) for k, tr in zip(result.segment_kinds, result.trajectories)
             if k in HELD and len(tr.positions)]
    if not parts:
        return None
    Q = np.vstack(parts)
    u = np.linspace(0.0, 1.0, per_knot, endpoint=False)
    dense = np.vstack([(Q[:-1, None, :] + u[None, :, None] * np.diff(Q, axis=0)[:, None, :]).reshape(-1, Q.shape[1]),
                       Q[-1:]])
    entry = _KIN.get(id(cell))
    if entry is None or entry[0] is not cell:  # one per cell (a study evaluates every trial on the same one)
        entry = _KIN[id(cell)] = (cell, Kinematics(cell))
    kin = entry[1]
    T_tcp_obj = result.object_in_tcp.matrix()
    return _path_length(np.array([(kin.T_base_tcp(q) @ T_tcp_obj)[:3, 3] for q in dense]))


def _grasp_to_release(demo) -> slice:
    t = np.asarray(demo.times)
    i0 = int(np.searchsorted(t, demo.grasp_time_s))
    i1 = int(np.searchsorted(t, demo.release_time_s, side="right"))
    return slice(i0, max(i1, i0 + 1))


def _trial_job(args):
    import logging as _logging

    _logging.disable(_logging.WARNING)  # the workers' node logs would bury the progress bar
    try:
        return trial(*args[:4], exec_overrides=args[4] if len(args) > 4 else ())
    except Exception as e:  # noqa: BLE001 -- a trial that breaks is a row that says why, not a lost study
        method, subject, ti, seed = args[:4]
        return {"method": METHOD_NAMES[method], "subject": subject, "trial": ti, "seed": seed,
                "error": f"{type(e).__name__}: {e}", "wall": {}}


def study(subjects: int = 5, trials: int = 3, methods: Iterable[str] = ("pendant", "kinesthetic", "teleoperation"),
          seed: int = 0, jobs: int = 2, progress: bool = True, out_dir: str | None = "results",
          exec_overrides: Iterable[str] = ()) -> dict:
    """The Table I study: every (method, subject, trial) combination (:func:`trial`) on a pool of ``jobs``
    processes with a progress bar; per method the means (:func:`summarize`), and, with ``out_dir``, the table
    (``table1.md``, ``table1.csv``), the rows (``study.json``; ``trials.jsonl`` as they finish) and Fig. 6-style
    plots written there. ``exec_overrides``: :func:`trial`'s, for every execution (``res["exec_overrides"]``)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    methods = [METHOD_NAMES[m] for m in methods]
    # the longest trials first (a method's cost, TRIAL_COST), so that the workers finish together: the short ones
    # fill the gaps at the end; within a method round robin over the trials and subjects
    over = tuple(exec_overrides)
    jobs_list = sorted([(m, k, t, seed, over) for t in range(trials) for k in range(subjects) for m in methods],
                       key=lambda j: -TRIAL_COST.get(j[0], 1.0))
    t0 = time.perf_counter()
    rows: list = []
    bar = _progress(len(jobs_list)) if progress else None
    stream = None
    if out_dir:  # each trial's row as it finishes: a study cut short keeps what it did
        os.makedirs(out_dir, exist_ok=True)
        stream = open(os.path.join(out_dir, "trials.jsonl"), "w")

    def done(row):
        import json

        rows.append(row)
        if stream is not None:
            stream.write(json.dumps(row, default=str) + "\n")
            stream.flush()
        if bar:
            bar.advance(row)

    try:
        if jobs <= 1:
            for j in jobs_list:
                done(_trial_job(j))
        else:
            with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
                for fut in cf.as_completed([ex.submit(_trial_job, j) for j in jobs_list]):
                    done(fut.result())
    finally:
        if bar:
            bar.close()
        if stream is not None:
            stream.close()
    rows.sort(key=lambda r: (methods.index(r["method"]), r["subject"], r["trial"]))
    wall = time.perf_counter() - t0
    res = {"subjects": subjects, "trials": trials, "seed": seed, "jobs": jobs, "wall_s": wall,
           "exec_overrides": list(over),
           "methods": {m: summarize([r for r in rows if r["method"] == m]) for m in methods},
           "where_time_goes": where_time_goes(rows), "rows": rows}
    for m in res["methods"].values():
        m["wall_s"] = wall
    if out_dir:
        write_results(res, out_dir)
    return res


class _progress:
    """A rich progress bar over the trials (on stderr), with the last trial's outcome."""

    def __init__(self, total: int):
        import sys

        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        console = Console(file=sys.stderr)
        self.p = Progress(TextColumn("[bold]pbd eval"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          TextColumn("{task.description}"), console=console, transient=False)
        self.lines = not console.is_terminal  # a log file: one line per trial instead of a live bar
        self.n, self.total, self.t0 = 0, total, time.perf_counter()
        self.task = self.p.add_task("", total=total)
        if not self.lines:
            self.p.start()

    def advance(self, row: dict):
        import sys

        what = row.get("error") or (f"opt {'ok' if row.get('success_optimized') else 'FAIL'}, replay "
                                    f"{'ok' if row.get('success_replay') else 'miss'}"
                                    if "success_optimized" in row else "taught")
        cpu = (row.get("cpu") or {}).get("total")
        text = (f"{row['method']} s{row['subject'] + 1} t{row['trial'] + 1}: {what}"
                + (f" ({cpu:.0f} s CPU)" if cpu is not None else ""))
        self.n += 1
        if self.lines:
            print(f"pbd eval {self.n}/{self.total} {time.perf_counter() - self.t0:6.0f} s  {text}", file=sys.stderr,
                  flush=True)
        else:
            self.p.update(self.task, advance=1, description=text[:70])

    def close(self):
        if not self.lines:
            self.p.stop()


def _mean(xs) -> float | None:
    xs = [x for x in xs if _finite(x)]
    return float(np.mean(xs)) if xs else None


def summarize(rows: list) -> dict:
    """Per method: means over the successful demonstrations (as Table I counts only those) of teach_time_s,
    user_len_m, opt_len_m; reduction_pct (mean opt / mean user); replan_ms_mean / _p99 over every local
    replanning; success_replay / success_optimized (rates over the trials executed), n, errors."""
    ok = [r for r in rows if r.get("demo_ok")]
    ex = [r for r in ok if "success_optimized" in r]
    user, opt = _mean(r["user_len_m"] for r in ok), _mean(r.get("opt_len_m") for r in ex)
    user_ex = _mean(r["user_len_m"] for r in ex if _finite(r.get("opt_len_m")))
    rep = [x for r in ex for x in (r.get("replan_ms") or [])]
    herr = [x for r in ex for x in (r.get("hole_err_mm") or []) if _finite(x)]
    return {"n": len(rows), "demos_ok": len(ok), "executed": len(ex),
            "teach_time_s": _mean(r["teach_time_s"] for r in ok), "user_len_m": user, "opt_len_m": opt,
            "reduction_pct": (100.0 * (1 - opt / user_ex) if opt is not None and user_ex else None),
            "replan_ms_mean": float(np.mean(rep)) if rep else None,
            "replan_ms_p99": float(np.percentile(rep, 99)) if rep else None,
            "hole_err_mm_mean": float(np.mean(herr)) if herr else None,
            "success_replay": (float(np.mean([r["success_replay"] for r in ex])) if ex else None),
            "success_optimized": (float(np.mean([r["success_optimized"] for r in ex])) if ex else None),
            "errors": [r["error"] for r in rows if "error" in r],
            "failures": sorted({r.get("exec_reason", "")[:120] for r in ex if not r.get("success_optimized")})}


def where_time_goes(rows: list) -> dict:
    """Wall time summed over the trials per stage (teach_optimise, replay, execute) and per node of the
    in-process executions (s), so a slow study says what to make faster."""
    stages: dict = {}
    cpu: dict = {}
    nodes: dict = {}
    nodes_cpu: dict = {}
    for r in rows:
        for k, v in (r.get("wall") or {}).items():
            if k != "total":
                stages[k] = stages.get(k, 0.0) + v
        for k, v in (r.get("cpu") or {}).items():
            if k != "total":
                cpu[k] = cpu.get(k, 0.0) + v
        for k, v in (r.get("inproc_nodes_busy_s") or {}).items():
            nodes[k] = nodes.get(k, 0.0) + v
        for k, v in (r.get("inproc_nodes_cpu_s") or {}).items():
            nodes_cpu[k] = nodes_cpu.get(k, 0.0) + v
    return {"stages_s": {k: round(v, 2) for k, v in stages.items()},
            "stages_cpu_s": {k: round(v, 2) for k, v in cpu.items()},
            "trials_cpu_s": round(sum((r.get("cpu") or {}).get("total", 0.0) for r in rows), 2),
            "execute_nodes_s": {k: round(v, 2) for k, v in sorted(nodes.items(), key=lambda kv: -kv[1])},
            "execute_nodes_cpu_s": {k: round(v, 2) for k, v in sorted(nodes_cpu.items(), key=lambda kv: -kv[1])},
            "trials_s": round(sum((r.get("wall") or {}).get("total", 0.0) for r in rows), 2),
            "exec_sim_s": round(sum(r.get("exec_sim_s") or 0.0 for r in rows), 2)}


# ---------------------------------------------------------------- results: Table I, CSV, Fig. 6

_COLS = ("teach_time_s", "user_len_m", "opt_len_m", "reduction_pct", "replan_ms_mean", "replan_ms_p99",
         "success_replay", "success_optimized")


def _fmt(x, nd=2, none="-") -> str:
    if x is None:
        return none
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def table_rows(res: dict) -> list[dict]:
    """One row per method: ours and the paper's figures side by side."""
    out = []
    for m, f in res["methods"].items():
        pp = PAPER.get(m, {})
        out.append({"method": m, "n": f["n"], "demos_ok": f["demos_ok"], "executed": f["executed"],
                    "teach_time_s": f["teach_time_s"], "paper_teach_time_s": pp.get("teach_time_s"),
                    "paper_ease_0_10": pp.get("ease"),
                    "user_len_m": f["user_len_m"], "paper_user_len_m": pp.get("user_len_m"),
                    "opt_len_m": f["opt_len_m"], "paper_opt_len_m": pp.get("opt_len_m"),
                    "reduction_pct": f["reduction_pct"], "paper_reduction_pct": PAPER_REDUCTION.get(m),
                    "replan_ms_mean": f["replan_ms_mean"], "replan_ms_p99": f["replan_ms_p99"],
                    "hole_err_mm_mean": f["hole_err_mm_mean"],
                    "success_replay": f["success_replay"], "success_optimized": f["success_optimized"]})
    return out


def write_results(res: dict, out_dir: str) -> list[str]:
    """``table1.md``, ``table1.csv``, ``study.json`` (the rows without their paths) and the Fig. 6 plots in
    ``out_dir``; returns the paths."""
    import csv
    import json

    os.makedirs(out_dir, exist_ok=True)
    rows = table_rows(res)
    paths = [os.path.join(out_dir, n) for n in ("table1.md", "table1.csv", "study.json")]
    with open(paths[1], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["method"])
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    cmd = (f"pbd eval --subjects {res['subjects']} --trials {res['trials']} --methods "
           f"{','.join(res['methods'])} --seed {res['seed']} --jobs {res['jobs']}")
    lines = [
        "# Table I on synthetic subjects", "",
        f"`{cmd}` ({res['wall_s']:.0f} s of wall time). Ours / the paper's (Gorjup et al., Table I and section V). "
        "Teaching time and path lengths are means over the successful demonstrations; lengths are the held "
        "object's path from grasp to release (the optimised one is the skill's, to the demonstrated target as the "
        "user's is; executed, it also goes to the observation pose and takes the replanned tail: `exec_len_m` in "
        "study.json); success rates are over the executed trials, the disk at a new angle each. "
        "Ease of use is the paper's survey: a synthetic subject has no opinion.", "",
        "Ours / paper: `-` we have no figure (pendant demonstrations are not optimised, as in the paper), `/` the "
        "paper has none. The paper reports local replanning under 0.1 s on average and success only in words "
        "(direct replay \"rarely\" inserts).", "",
        "| Method | n (ok) | Teaching time [s] | Ease [0-10] | User traj. [m] | Optimised traj. [m] | Reduction [%] "
        "| Replan mean / p99 [ms] | Hole err. [mm] | Success replay | Success optimised |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['n']} ({r['demos_ok']}) "
            f"| {_fmt(r['teach_time_s'])} / {_fmt(r['paper_teach_time_s'], none='/')} "
            f"| - / {_fmt(r['paper_ease_0_10'], none='/')} "
            f"| {_fmt(r['user_len_m'])} / {_fmt(r['paper_user_len_m'], none='/')} "
            f"| {_fmt(r['opt_len_m'])} / {_fmt(r['paper_opt_len_m'], none='/')} "
            f"| {_fmt(r['reduction_pct'], 1)} / {_fmt(r['paper_reduction_pct'], 1, none='/')} "
            f"| {_fmt(r['replan_ms_mean'], 1)} / {_fmt(r['replan_ms_p99'], 1)} "
            f"| {_fmt(r['hole_err_mm_mean'], 1)} | {_fmt(r['success_replay'])} | {_fmt(r['success_optimized'])} |")
    wt = res["where_time_goes"]
    lines += ["", "Where the time went (s summed over trials, wall / CPU): " +
              ", ".join(f"{k} {v:.0f} / {wt.get('stages_cpu_s', {}).get(k, 0):.0f}" for k, v in wt["stages_s"].items()) +
              "; in the executions, per node (wall / CPU): " +
              ", ".join(f"{k} {v:.0f} / {wt.get('execute_nodes_cpu_s', {}).get(k, 0):.0f}"
                        for k, v in wt["execute_nodes_s"].items()),
              ""]
    fails = {m: f["failures"] + f["errors"] for m, f in res["methods"].items() if f["failures"] or f["errors"]}
    if fails:
        lines += ["Why trials failed:", ""] + [f"- {m}: {x}" for m, xs in fails.items() for x in xs] + [""]
    with open(paths[0], "w") as f:
        f.write("\n".join(lines))
    with open(paths[2], "w") as f:  # without the paths (trials.jsonl has them): the figures stay small
        slim = [{k: v for k, v in r.items() if k not in ("demo_path", "exec_path")} for r in res["rows"]]
        json.dump({**res, "rows": slim}, f, indent=1, default=str)
    paths += plot_fig6(res["rows"], out_dir)
    return paths


def plot_fig6(rows: list, out_dir: str) -> list[str]:
    """Fig. 6 in the paper's style: (a) demonstrated object paths of kinesthetic and teleoperated trials, (b) the
    executed optimised ones, (c) one kinesthetic pair with A (grasp), B (local replanning start) and C (placement),
    (d) its local replanning close up. PNG (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"kinesthetic": "tab:blue", "teleoperation": "tab:orange"}
    ex = [r for r in rows if r.get("demo_path") and r["method"] in colours]
    if not ex:
        return []
    fig = plt.figure(figsize=(13, 10))
    for i, (key, title) in enumerate((("demo_path", "(a) user demonstrations"),
                                      ("exec_path", "(b) optimised executions"))):
        ax = fig.add_subplot(2, 2, i + 1, projection="3d")
        for m, c in colours.items():
            first = True
            for r in ex:
                if r["method"] == m and r.get(key):
                    P = np.asarray(r[key])
                    ax.plot(P[:, 0], P[:, 1], P[:, 2], color=c, lw=0.8, alpha=0.8, label=m if first else None)
                    first = False
        ax.set_title(title)
        ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
        ax.legend(loc="upper left", fontsize=8)
    pair = next((r for r in ex if r["method"] == "kinesthetic" and r.get("exec_path") and r.get("success_optimized")),
                next((r for r in ex if r["method"] == "kinesthetic" and r.get("exec_path")), None))
    if pair is not None:
        D, E = np.asarray(pair["demo_path"]), np.asarray(pair["exec_path"])
        B = np.asarray(pair["replan_start"]) if pair.get("replan_start") else None
        for j, (title, zoom) in enumerate((("(c) one kinesthetic pair: grasp A, replanning start B, placement C",
                                            False), ("(d) the local replanning, B to C", True))):
            ax = fig.add_subplot(2, 2, 3 + j, projection="3d")
            sel = slice(None)
            if zoom and B is not None:
                k = int(np.argmin(np.linalg.norm(E - B, axis=1)))
                sel = slice(max(0, k - 20), None)
            ax.plot(*D.T, color="tab:gray", lw=0.8, label="demonstrated") if not zoom else None
            ax.plot(*E[sel].T, color="tab:green", lw=1.2, label="optimised + replanned")
            pts = {"A": E[0], "C": E[-1]} if not zoom else {"C": E[-1]}
            if B is not None:
                pts["B"] = B
            for name, p in pts.items():
                ax.scatter(*p, color="k", s=15)
                ax.text(*p, f" {name}", fontsize=10)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
            ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path = os.path.join(out_dir, "fig6.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
