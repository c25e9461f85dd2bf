"""nodes.evaluation: the run evaluator on synthetic records with known answers (ground truth from the cell), the
same records through an MCAP, and the study's summary and results files."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.evaluation import evaluate_run, records_from_mcap, summarize, wanted, write_results
from pbd.contract import header
from schemas import (Demonstration, GripperCommand, HoleEstimate, PlanResult, Pose, PoseArray, PoseStamped,
                     ReplanResult, TaskState)

CELL = {"name": "evalcell", "seed": 0, "overrides": {}}
K = "pbd/evalcell"
S = 1_000_000_000


@pytest.fixture(scope="module")
def cell():
    from sim.cell import cell_from_section

    return cell_from_section(CELL)


def _state(t, state, previous, cycle=1, phase="executing", reason=""):
    return (f"{K}/master/task_state", t, TaskState(header=header(t), state=state, previous=previous, phase=phase,
                                                   reason=reason or state, cycle=cycle, cycles=2))


def _truth(cell, t, held_pos, holes):
    names = list(cell.sample_body_names)
    pos = np.array([[0.0, 0.0, 0.1 + 0.01 * i] for i in range(len(names))])
    pos[4] = held_pos
    q = np.tile([1.0, 0, 0, 0], (len(names), 1))
    return [(f"{K}/sim_robot/truth/samples", t, PoseArray(header=header(t), names=names, positions=pos,
                                                          orientations=q)),
            (f"{K}/sim_robot/truth/holes", t, PoseArray(header=header(t), names=[f"hole_{i}" for i in range(len(holes))],
                                                        positions=holes, orientations=np.tile([1.0, 0, 0, 0],
                                                                                              (len(holes), 1))))]


def _cycle(cell, c, t0, inserted: bool, hole_offset):
    """One cycle's records: the TCP moves 0.3 m in x then 0.4 m in y while holding (grasp at t0 + 1 s, release at
    t0 + 9 s); the hole estimate is ``hole_offset`` m from the true hole; the sample ends in the hole or 5 cm
    beside it."""
    holes = cell.hole_poses()[:, :3, 3]
    h = holes[2]
    sname = cell.sample_body_names[4]
    z_in = cell.disk_top_z - 0.006 + cell.sample_heights[4] / 2
    recs = [_state(t0, "execute", "ready" if c == 1 else "done", c, reason=f"cycle {c}")]
    recs += _truth(cell, t0, np.array([0.0, 0.0, 0.5]), holes)
    recs.append((f"{K}/master/gripper", t0 + S, GripperCommand(header=header(t0 + S), action="close")))
    xs = np.r_[np.linspace(0, 0.3, 31), np.full(40, 0.3)]
    ys = np.r_[np.zeros(31), np.linspace(0, 0.4, 40)]
    for i, (x, y) in enumerate(zip(xs, ys)):
        t = t0 + S + i * 100_000_000
        recs.append((f"{K}/sim_robot/ee_pose", t, PoseStamped(header=header(t, "base"), child_frame_id="tcp",
                                                              pose=Pose(position=np.array([x, y, 0.3])))))
    est = h + np.asarray(hole_offset)
    t = t0 + 5 * S
    recs.append((f"{K}/hole_estimator/hole", t, HoleEstimate(header=header(t, "base"), found=True,
                                                            pose=Pose(position=est), views=1)))
    recs.append((f"{K}/local_replanner/result", t, ReplanResult(header=header(t), request_id=str(t), success=True,
                                                                start_ns=t + 400_000_000, plan_time_s=0.004 * c)))
    recs.append(_state(t0 + 6 * S, "align", "execute", c, "verifying"))
    recs.append((f"{K}/master/gripper", t0 + 9 * S, GripperCommand(header=header(t0 + 9 * S), action="open")))
    end = t0 + 10 * S
    recs.append(_state(end, "done", "verify", c, "finished", reason=f"cycle {c}/2: sample inserted"))
    final = np.r_[h[:2] + (0 if inserted else 0.05), z_in]
    recs += _truth(cell, end + 50_000_000, final, holes)
    assert sname == cell.sample_body_names[4]
    return recs


def _run(cell, inserted=(True, True)):
    plan = PlanResult(header=header(100), request_id="skill", success=True, held_object=cell.sample_body_names[4],
                      object_in_tcp=Pose(position=np.array([0.0, 0.0, -0.01])), demo_tcp_length=1.5)
    demo = Demonstration(header=header(0), teach_time_s=21.5, object_path_length=1.25)
    recs = [(f"{K}/demonstration/demonstration", 0, demo), (f"{K}/master/plan", 100, plan)]
    recs += _cycle(cell, 1, 1 * S, inserted[0], (0.001, 0.0, 0.0))
    recs += _cycle(cell, 2, 20 * S, inserted[1], (0.0, 0.002, 0.0))
    return sorted(recs, key=lambda r: r[1])  # publish order


def test_the_figures_of_a_two_cycle_run(cell):
    f = evaluate_run(_run(cell), CELL, keep_paths=True)
    assert f["teach_time_s"] == 21.5 and f["user_len_m"] == 1.25
    assert f["opt_len_m"] == pytest.approx(0.7, abs=1e-9)  # 0.3 m + 0.4 m, grasp to release
    assert f["reduction_pct"] == pytest.approx(100 * (1 - 0.7 / 1.25))
    assert f["replan_ms"] == pytest.approx([4.0, 8.0])
    assert f["hole_err_mm"] == pytest.approx([1.0, 2.0])
    assert f["success"] is True
    assert [(c["cycle"], c["success"], c["master_ok"], c["truth_ok"]) for c in f["cycles"]] == [
        (1, True, True, True), (2, True, True, True)]
    assert [c["cycle_s"] for c in f["cycles"]] == pytest.approx([10.0, 10.0])
    assert f["phases"]["executing"] == pytest.approx(6.0 + 6.0)  # each cycle: from its start to the align (+6 s)
    assert f["phases"]["verifying"] == pytest.approx(8.0)
    assert len(f["paths"]["executed"]) == 71
    # B: where the tail began (4.4 s after the grasp: sample 44, on the y leg), in the object's frame 1 cm below
    assert f["paths"]["replan_start"] == pytest.approx([0.3, 0.4 * 13 / 39, 0.29])


def test_the_master_saying_done_is_not_enough_the_truth_decides(cell):
    f = evaluate_run(_run(cell, inserted=(True, False)), CELL)
    assert f["success"] is False
    c2 = f["cycles"][1]
    assert c2["master_ok"] and not c2["truth_ok"] and not c2["success"]


def test_a_run_ending_on_its_done_stamp_is_judged_by_the_last_truth_before_it(cell):
    """A run stops on the master's "done" (pbd run, the study): the 10 Hz truth has no sample after it."""
    recs = _run(cell)
    done = max(t for k, t, m in recs if k.endswith("task_state") and m.state == "done")
    recs = sorted([(k, done - 1_000_000 if t > done and "truth" in k else t, m) for k, t, m in recs],
                  key=lambda r: r[1])
    f = evaluate_run(recs, CELL)
    assert [c["truth_ok"] for c in f["cycles"]] == [True, True] and f["success"] is True


def test_a_failed_cycle_keeps_its_reason(cell):
    recs = [r for r in _run(cell) if not (r[0].endswith("task_state") and r[2].state == "done" and r[2].cycle == 2)]
    recs.append(_state(30 * S, "failed", "align", 2, "finished", reason="robot stopped by itself: contact"))
    f = evaluate_run(recs, CELL)
    assert [c["success"] for c in f["cycles"]] == [True, False]
    assert f["cycles"][1]["reason"] == "robot stopped by itself: contact" and f["final_state"] == "failed"


def test_the_same_records_through_an_mcap(cell, tmp_path):
    import schemas
    from pbd.mcap_io import McapRunWriter

    recs = _run(cell)
    with McapRunWriter(tmp_path / "run.mcap", {"pipeline": "t"}) as w:
        for i, (k, t, m) in enumerate(recs):
            w.write(k, schemas.type_name(type(m)), schemas.encode(m), i + 1, t, t)
    back = list(records_from_mcap(tmp_path / "run.mcap"))
    assert [(k, t) for k, t, _ in back] == [(k, t) for k, t, _ in recs]
    assert evaluate_run(back, CELL) == evaluate_run(recs, CELL)


def test_wanted_keeps_what_the_evaluator_reads_and_not_the_clouds():
    assert wanted("pbd/c/master/task_state") and wanted("pbd/c/sim_robot/truth/holes")
    assert wanted("pbd/c/demo_recorder/demonstration")
    assert not wanted("pbd/c/depth_camera/points") and not wanted("pbd/c/sim_robot/joint_states")


def _row(method, ok=True, opt=0.8, user=1.0, rep=True, exe=True):
    r = {"method": method, "subject": 0, "trial": 0, "teach_time_s": 20.0, "user_len_m": user, "demo_ok": ok,
         "wall": {"teach_optimise": 1.0, "total": 3.0}, "demo_path": [[0, 0, 0], [0.1, 0, 0]]}
    if exe:
        r.update(success_optimized=True, success_replay=rep, opt_len_m=opt, replan_ms=[2.0, 4.0], hole_err_mm=[0.5],
                 exec_reason="cycle 1/1: sample inserted", exec_path=[[0, 0, 0], [0.05, 0, 0]],
                 replan_start=[0.02, 0, 0], inproc_nodes_busy_s={"sim_robot": 1.5})
        r["wall"]["execute"] = 2.0
    return r


def test_summary_counts_successful_demonstrations_and_writes_table_csv_and_plot(tmp_path):
    rows = [_row("kinesthetic"), _row("kinesthetic", opt=0.6, rep=False), _row("kinesthetic", ok=False, user=9.0,
                                                                              exe=False)]
    s = summarize(rows)
    assert s["n"] == 3 and s["demos_ok"] == 2 and s["executed"] == 2
    assert s["user_len_m"] == pytest.approx(1.0) and s["opt_len_m"] == pytest.approx(0.7)  # the failed demo left out
    assert s["reduction_pct"] == pytest.approx(30.0)
    assert s["success_replay"] == 0.5 and s["success_optimized"] == 1.0
    assert s["replan_ms_mean"] == pytest.approx(3.0)
    res = {"subjects": 1, "trials": 3, "seed": 0, "jobs": 1, "wall_s": 9.0, "methods": {"kinesthetic": s},
           "where_time_goes": {"stages_s": {"teach_optimise": 3.0}, "execute_nodes_s": {"sim_robot": 3.0}},
           "rows": rows}
    paths = write_results(res, str(tmp_path))
    md = (tmp_path / "table1.md").read_text()
    assert "| kinesthetic | 3 (2) | 20.00 / 22.15 |" in md and "0.70 / 0.81" in md and "30.0 / 20.3" in md
    csv = (tmp_path / "table1.csv").read_text().splitlines()
    assert csv[0].startswith("method,n,demos_ok") and csv[1].startswith("kinesthetic,3,2,2,20.0,22.15")
    png = tmp_path / "fig6.png"
    assert str(png) in paths and png.stat().st_size > 10_000


def test_plan_object_length_is_the_held_objects_arc_from_the_grasp_to_the_release(cell):
    """Only the base joint turns along the held segments: the object draws an arc of radius its distance from the
    base axis; the reach and the release retreat move the arm too, which must not count. The evaluator takes it
    from the optimisation's answer as Table I's optimised trajectory; the executed path stays exec_len_m."""
    from nodes.evaluation import plan_object_length
    from schemas import JointTrajectory
    from sim.kinematics import Kinematics

    q0 = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
    turn = [q0 + [a, 0, 0, 0, 0, 0] for a in np.linspace(0.0, 0.6, 13)]

    def tr(Q):
        Q = np.asarray(Q, float)
        return JointTrajectory(header=header(0), joint_names=[f"j{i}" for i in range(6)],
                               times=np.arange(len(Q)) * 0.1, positions=Q)

    kinds = ["reach", "grasp_approach", "grasp_retreat", "transport", "alignment_insertion", "release_retreat"]
    trajs = [tr([q0 + [0, 0.3, 0, 0, 0, 0], q0]), tr([q0, q0]), tr([q0, q0]), tr(turn[:7]), tr(turn[6:]),
             tr([turn[-1], turn[-1] + [0, 0.3, 0, 0, 0, 0]])]
    res = PlanResult(header=header(1), request_id="skill", success=True, segment_kinds=kinds,
                     segment_functional=[k not in ("reach", "transport") for k in kinds], trajectories=trajs,
                     held_object=cell.sample_body_names[4], object_in_tcp=Pose(position=np.array([0.0, 0.0, 0.01])))
    T = Kinematics(cell).T_base_tcp(q0)
    p = T[:3, :3] @ [0.0, 0.0, 0.01] + T[:3, 3]
    assert plan_object_length(cell, res, per_knot=16) == pytest.approx(0.6 * np.hypot(p[0], p[1]), rel=1e-3)
    recs = _run(cell) + [(f"{K}/global_planner/result", 150, res)]
    f = evaluate_run(sorted(recs, key=lambda r: r[1]), CELL)
    assert f["opt_len_m"] == pytest.approx(plan_object_length(cell, res)) and f["exec_len_m"] == pytest.approx(0.7)


def test_the_study_runs_the_longest_trials_first_and_passes_the_execution_overrides(monkeypatch):
    """The study's schedule: every (method, subject, trial) once, the methods by TRIAL_COST (longest first, so the
    workers finish together), round robin within a method; the execution overrides reach every trial."""
    import nodes.evaluation as ev

    calls = []

    def fake_trial(method, subject, trial_index, seed, exec_overrides=()):
        calls.append((method, subject, trial_index, tuple(exec_overrides)))
        return {"method": method, "subject": subject, "trial": trial_index, "demo_ok": False, "wall": {"total": 1.0},
                "cpu": {"total": 1.0}}

    monkeypatch.setattr(ev, "trial", fake_trial)
    res = ev.study(subjects=2, trials=2, methods=("pendant", "kinesthetic", "teleop"), seed=3, jobs=1,
                   progress=False, out_dir=None, exec_overrides=["sim_robot.sleep=true"])
    assert [c[0] for c in calls] == ["teleoperation"] * 4 + ["kinesthetic"] * 4 + ["pendant"] * 4
    assert [c[1:3] for c in calls[:4]] == [(0, 0), (1, 0), (0, 1), (1, 1)]
    assert {c[3] for c in calls} == {("sim_robot.sleep=true",)} and res["exec_overrides"] == ["sim_robot.sleep=true"]
    assert [r["method"] for r in res["rows"]][:4] == ["pendant"] * 4  # the rows in the order asked for
    assert res["methods"]["teleoperation"]["n"] == 4
