"""``pbd demo``: its arguments, the command sequence it drives the master with, its exit code and its table, on
fake runs (task states as the master publishes them, figures as the run evaluator returns them). The real run over
processes is tests/test_demo_e2e.py."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import pytest
import yaml
from rich.console import Console

from nodes import demo_cli as dc
from pbd import cli
from schemas import Header, TaskState

ROOT = Path(__file__).resolve().parents[1]


def st(state, previous, reason="", phase=None, cid="pbd-demo", detail="", t=0.0):
    phases = {"idle": "idle", "teach": "teaching", "optimise": "optimising", "ready": "idle", "execute": "executing",
              "observe_hole": "executing", "replan": "executing", "align": "verifying", "verify": "verifying",
              "release": "verifying", "done": "finished", "failed": "finished"}
    return TaskState(header=Header(stamp_ns=int(t * 1e9)), state=state, previous=previous, reason=reason,
                     phase=phase or phases[state], detail=detail, command_id=cid)


GOOD_RUN = [st("teach", "idle", "teaching by kinesthetic", t=1), st("optimise", "teach", "demonstration of 900 "
            "samples", t=24), st("ready", "optimise", "skill ready", t=27),
            st("execute", "ready", "execute: 1 cycle(s)", t=27.1), st("observe_hole", "execute", "hole found", t=33),
            st("replan", "observe_hole", "local replanner: tail", t=33.2), st("execute", "replan", "spliced", t=33.2),
            st("align", "execute", "approach", t=36), st("release", "align", "Z motion done", t=45),
            st("verify", "release", "released", t=46), st("done", "verify", "cycle 1/1: sample inserted", t=47)]

FIGURES = {"teach_time_s": 22.84, "user_len_m": 1.0712, "opt_len_m": 0.7931, "reduction_pct": 25.96,
           "replan_ms": [7.25], "hole_err_mm": [0.412], "success": True, "cycles": [{"success": True, "cycle_s": 20.0}],
           "phases": {"teaching": 23.0, "optimising": 3.0, "executing": 9.0, "verifying": 11.0}}


def drive(states, method="kinesthetic"):
    s = dc.Script(method)
    sent = [s.first()]
    for m in states:
        c = s.on_state(m)
        if c is not None:
            sent.append(c)
    return s, sent


# ---------------------------------------------------------------- arguments

def test_the_command_line_defaults_to_teleop_and_passes_every_option():
    seen = {}

    def fake_main(args):
        seen["opts"] = dc.options_from_args(args)
        return 0

    import nodes.demo_cli

    orig = nodes.demo_cli.main
    nodes.demo_cli.main = fake_main
    try:
        with pytest.raises(SystemExit) as e:
            cli._main(["demo"])
        assert e.value.code == 0
        assert seen["opts"] == dc.DemoOptions()
        assert seen["opts"].method == "teleop" and seen["opts"].rerun and seen["opts"].seed is None
        with pytest.raises(SystemExit):
            cli._main(["demo", "--method", "kinesthetic", "--seed", "3", "--no-rerun", "--json", "--timeout", "60",
                       "--set", "sim_robot.rtf=0.5", "--record", "somewhere"])
        o = seen["opts"]
        assert (o.method, o.seed, o.rerun, o.json, o.timeout_s, o.sets, o.record) == \
            ("kinesthetic", 3, False, True, 60.0, ("sim_robot.rtf=0.5",), "somewhere")
    finally:
        nodes.demo_cli.main = orig


@pytest.mark.parametrize("argv,needle", [
    (["--method", "glove"], "invalid choice"),
    (["--seed", "x"], "invalid int"),
])
def test_bad_arguments_are_refused_by_the_parser(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        cli._main(["demo", *argv])
    assert e.value.code == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize("argv,needle", [
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--timeout", "0"], "--timeout must be > 0 s"),
    (["--timeout", "nan"], "--timeout must be > 0 s"),
    (["--startup-timeout", "-5"], "--startup-timeout must be > 0 s"),
    (["--pipeline", "no/such.yaml"], "no/such.yaml: cannot read the pipeline"),
    (["--method", "kinesthetic", "--set", "master.approach_speed=-1"], "approach_speed"),
    (["--method", "kinesthetic", "--set", "nosuchnode.x=1"], "no such node"),
])
def test_bad_values_are_one_line_each_and_exit_2_before_anything_starts(argv, needle, capsys, tmp_path,
                                                                         monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written: no run folder for a refused command
    with pytest.raises(SystemExit) as e:
        cli._main(["demo", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and err.startswith("pbd demo: ")
    assert not (tmp_path / "recordings").exists()


def test_a_pipeline_without_a_master_is_refused_with_the_reason(tmp_path):
    p = tmp_path / "smoke.yaml"
    p.write_text((ROOT / "pipelines" / "smoke.yaml").read_text())
    with pytest.raises(dc.DemoError, match="exactly one node of type master, found 0"):
        dc.load_pipeline(dc.DemoOptions(pipeline=str(p)))


def test_the_commands_go_to_the_masters_command_input():
    p, master, _ = dc.load_pipeline(dc.DemoOptions(method="kinesthetic"))
    assert master == "master"
    src = p.nodes[master].inputs["command"]
    key = dc.command_key(p, master)
    assert key == f"pbd/{p.cell}/demo/command"
    from zenoh import KeyExpr

    from pbd import bus

    assert KeyExpr(bus.resolve_source(p.cell, src)).intersects(KeyExpr(key))


def test_seed_sets_the_cell_and_every_node_seed(tmp_path):
    text = (ROOT / "pipelines" / "kinesthetic.yaml").read_text()
    assert dc.pipeline_text(text, None) == text
    raw = yaml.safe_load(dc.pipeline_text(text, 7, "kinesthetic.yaml"))
    assert raw["cell"]["seed"] == 7
    assert raw["nodes"]["sim_robot"]["params"]["seed"] == 8  # the disk's later stops: never the taught one's stream
    f = tmp_path / "kinesthetic.yaml"
    f.write_text(text)
    p, _, notes = dc.load_pipeline(dc.DemoOptions(method="kinesthetic", seed=7, pipeline=str(f)))
    assert notes == []
    assert p.cell_section["seed"] == 7
    seeded = {n for n, c in p.nodes.items() if "seed" in c.spec.param_fields}
    assert seeded and all(p.nodes[n].params["seed"] == 8 for n in seeded)
    assert "--seed 7" in p.text  # the recording's pipeline text is the one that ran
    _, _, notes = dc.load_pipeline(dc.DemoOptions(method="kinesthetic", pipeline=str(f),
                                                  sets=("sim_robot.seed=0",)))
    assert notes and "sim_robot.seed equals the cell's seed" in notes[0]


# ---------------------------------------------------------------- the command sequence

def test_teach_then_execute_once_the_skill_is_ready_then_done():
    s, sent = drive(GOOD_RUN)
    assert [(c.command, c.method, c.cycles, c.id) for c in sent] == \
        [("teach", "kinesthetic", 1, "pbd-demo"), ("execute", "", 1, "pbd-demo")]
    assert sent[1].header.stamp_ns == int(27e9)  # stamped with the sim time it was sent at
    assert s.ended and s.done and not s.failure


def test_the_teleop_method_is_the_masters_teleoperation():
    s = dc.Script(dc.METHODS["teleop"])
    assert s.first().method == "teleoperation"


def test_states_of_another_run_and_progress_do_not_move_the_script():
    s, sent = drive([st("ready", "optimise", "skill ready", cid="someone-else"),
                     st("teach", "teach", "grasped the sample", detail="progress")])
    assert len(sent) == 1 and not s.ended


def test_a_failure_ends_it_in_the_phase_it_happened_with_the_masters_reason():
    why = "no fresh hole estimate before the insertion: not guessing the hole (in execute)"
    s, sent = drive(GOOD_RUN[:5] + [st("failed", "observe_hole", why)])
    assert s.ended and not s.done and s.failure == why and s.phase == "executing"
    code, msg = dc.outcome(dc.RunResult(s, figures=dict(FIGURES, success=False)))
    assert code == dc.EXIT_FAILED
    assert msg == f"failed in the executing phase: {why}"


def test_a_refused_command_ends_it():
    s, _ = drive([st("align", "align", "command 'teach' refused: busy in align (abort first)", cid="")])
    assert s.ended and not s.done and "refused" in s.failure
    assert dc.outcome(dc.RunResult(s))[0] == dc.EXIT_FAILED


# ---------------------------------------------------------------- exit code

def test_exit_0_only_when_the_master_and_the_truth_agree_on_the_insertion():
    s, _ = drive(GOOD_RUN)
    assert dc.outcome(dc.RunResult(s, figures=FIGURES)) == (0, "verified insertion: cycle 1/1: sample inserted")
    code, msg = dc.outcome(dc.RunResult(s, figures=dict(FIGURES, success=False)))
    assert code == 1 and "truth does not confirm" in msg
    code, msg = dc.outcome(dc.RunResult(s, figures=None, eval_error="no recording at x/run.mcap"))
    assert code == 1 and "could not be evaluated: no recording at x/run.mcap" in msg


def test_interrupt_timeout_and_a_dead_node_exit_non_zero_naming_the_phase():
    s, _ = drive(GOOD_RUN[:2])
    assert dc.outcome(dc.RunResult(s, interrupted=True))[0] == dc.EXIT_INTERRUPTED
    r = dc.RunResult(s, timed_out=900.0, after_abort=st("failed", "optimise", "aborted by command: pbd demo: timeout"))
    code, msg = dc.outcome(r)
    assert code == 1 and msg.startswith("failed in the optimising phase: no end within 900 s")
    rep = dc.report(r, dc.DemoOptions(), code, msg, {})
    assert (rep["master_state"], rep["phase"], rep["success"]) == ("failed", "optimising", False)
    assert "demonstration of 900 samples" in msg  # the master's last word
    code, msg = dc.outcome(dc.RunResult(s, pipeline_failure="required node master failed (exit code 1)"))
    assert (code, msg) == (1, "failed in the optimising phase: required node master failed (exit code 1)")
    code, msg = dc.outcome(dc.RunResult(dc.Script("kinesthetic")))
    assert code == 1 and "no task state from the master" in msg


# ---------------------------------------------------------------- the table

def test_the_table_rows_show_the_run_beside_the_paper():
    rows = {q: (mine, paper) for q, mine, paper in dc.table_rows(FIGURES, "kinesthetic")}
    assert rows["teaching time [s]"] == ("22.8", "22.15")
    assert rows["demonstrated path [m]"] == ("1.071", "1.02")
    assert rows["optimised path [m]"] == ("0.793", "0.81")
    assert rows["path reduction [%]"] == ("26.0", "20.3")
    assert rows["local replanning [ms]"] == ("7.2", "< 100")
    assert rows["hole estimation error [mm]"] == ("0.41", "-")
    assert rows["insertion (master + truth)"] == ("verified", "-")
    pend = {q: (mine, paper) for q, mine, paper in dc.table_rows({"success": False, "hole_err_mm": []},
                                                                  "pendant")}
    assert pend["teaching time [s]"] == ("-", "85.16") and pend["optimised path [m]"] == ("-", "-")
    assert pend["insertion (master + truth)"] == ("NOT verified", "-")
    assert pend["hole estimation error [mm]"][0] == "-"
    assert all(mine == "-" for _, mine, _ in dc.table_rows(None, "teleoperation"))


@pytest.mark.parametrize("ms,text", [([], "-"), (None, "-"), ([12.0], "12.0"), (12.0, "12.0"), ([None], "-"),
                                     ([float("nan"), 3.0], "3.0"), ([10.0, 20.0, 30.0], "20.0 (mean of 3, max 30.0)")])
def test_per_answer_figures_are_one_value_or_a_mean_with_count_and_max(ms, text):
    assert dc.many_text(ms) == text


def test_the_printed_table_keeps_units_and_ends_with_the_verdict(tmp_path):
    s, _ = drive(GOOD_RUN)
    r = dc.RunResult(s, figures=FIGURES, run_dir=str(tmp_path))
    buf = io.StringIO()
    out = Console(file=buf, width=120, color_system=None)
    code, msg = dc.outcome(r)
    dc.print_table(out, r, dc.DemoOptions(method="kinesthetic"), {"total": 40.0, "startup": 10.0, "task": 25.0},
                   msg, code)
    text = buf.getvalue()
    for needle in ("teaching time [s]", "hole estimation error [mm]", "22.15", "0.793", "verified insertion",
                   "sim time per phase: teaching 23.0 s", str(tmp_path / "run.mcap"), str(tmp_path / "run.rrd"),
                   "wall time: 40.0 s"):
        assert needle in text, (needle, text)
    rep = dc.report(r, dc.DemoOptions(method="kinesthetic"), code, msg, {"total": 40.0})
    assert json.loads(json.dumps(rep))["success"] is True and rep["figures"]["hole_err_mm"] == [0.412]


def test_the_evaluator_reads_the_runs_mcap_and_a_missing_one_is_said(tmp_path):
    calls = []

    def records_from_mcap(path):
        calls.append(path)
        yield ("pbd/c/master/task_state", 1, GOOD_RUN[-1])

    def evaluate_run(records, section):
        recs = list(records)
        return {"success": recs[-1][2].state == "done", "cell": section["name"]}

    figs, err = dc.evaluate(str(tmp_path), {"name": "c"}, (evaluate_run, records_from_mcap))
    assert figs is None and err == f"no recording at {tmp_path / 'run.mcap'}" and not calls
    (tmp_path / "run.mcap").write_bytes(b"")
    figs, err = dc.evaluate(str(tmp_path), {"name": "c"}, (evaluate_run, records_from_mcap))
    assert (figs, err) == ({"success": True, "cell": "c"}, "") and calls == [str(tmp_path / "run.mcap")]

    def broken(records, section):
        raise ValueError("no pbd.Demonstration in the run")

    figs, err = dc.evaluate(str(tmp_path), {"name": "c"}, (broken, records_from_mcap))
    assert figs is None and err == "ValueError: no pbd.Demonstration in the run"


def test_without_a_terminal_every_transition_is_one_plain_line():
    buf = io.StringIO()
    v = dc.View(Console(file=buf, width=60), "kinesthetic")
    assert not v.live
    v.enter("starting", "9 processes")
    for m in GOOD_RUN:
        v.transition(m)
    v.stop()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 1 + len(GOOD_RUN)  # never wrapped, whatever the width
    assert "teaching (kinesthetic): sim    1.0 s  teach: teaching by kinesthetic" in lines[1]
    assert lines[-1].endswith("done: cycle 1/1: sample inserted")
    assert set(v.phase_wall) == {"starting", "teaching", "optimising", "executing", "verifying"}


# ---------------------------------------------------------------- a fake run through the real evaluator

def _fake_run_mcap(run_dir: Path, section: dict, inserted: bool) -> None:
    """One cycle as pipelines record it: the demonstration, the plan, GOOD_RUN's task states, the grasp and the
    release, the TCP's path (0.5 m, held), a hole estimate 1 mm off the true hole, one local replan of 6 ms, and
    the truth of the released sample (in the hole, or 3 cm higher: on the rim, not in it)."""
    import numpy as np

    import schemas
    from pbd.contract import header
    from pbd.mcap_io import McapRunWriter
    from schemas import (Demonstration, GripperCommand, HoleEstimate, PlanResult, Pose, PoseArray, PoseStamped,
                         ReplanResult, Scalar)
    from sim.cell import cell_from_section

    cell, k, S = cell_from_section(section), f"pbd/{section['name']}", 1_000_000_000
    holes = cell.hole_poses()[:, :3, 3]
    names = list(cell.sample_body_names)
    recs = [(f"{k}/demo_recorder/demonstration", S, Demonstration(header=header(S), teach_time_s=22.0,
                                                                  object_path_length=1.0)),
            (f"{k}/master/plan", 27 * S, PlanResult(header=header(27 * S), request_id="optimise-1", success=True,
                                                    held_object=names[4], demo_tcp_length=1.1,
                                                    object_in_tcp=Pose(position=np.zeros(3))))]
    recs += [(f"{k}/master/task_state", m.header.stamp_ns, dataclasses.replace(m, cycle=1 if m.state not in (
        "teach", "optimise", "ready") else 0, cycles=1)) for m in GOOD_RUN]
    recs.append((f"{k}/master/gripper", 28 * S, GripperCommand(header=header(28 * S), action="close")))
    for i in range(51):  # 0.5 m in x, held, from the grasp to the release
        t = 28 * S + i * 300_000_000
        recs.append((f"{k}/sim_robot/ee_pose", t, PoseStamped(header=header(t, "base"), child_frame_id="tcp",
                                                              pose=Pose(position=np.array([0.01 * i, 0.0, 0.4])))))
    recs.append((f"{k}/hole_estimator/hole", 33 * S, HoleEstimate(header=header(33 * S, "base"), found=True, views=2,
                                                                 pose=Pose(position=holes[1] + [0.001, 0, 0]))))
    recs.append((f"{k}/local_replanner/result", 33 * S, ReplanResult(header=header(33 * S), request_id=str(33 * S),
                                                                     success=True, plan_time_s=0.006)))
    recs.append((f"{k}/master/gripper", 43 * S, GripperCommand(header=header(43 * S), action="open")))
    pos = np.array([[0.0, 0.0, 0.1 + 0.01 * i] for i in range(len(names))])
    in_hole = np.r_[holes[1][:2], cell.disk_top_z - 0.006 + cell.sample_heights[4] / 2]
    pos[4] = in_hole if inserted else in_hole + [0.0, 0.0, 0.03]
    for t in (27 * S, 48 * S):
        recs.append((f"{k}/sim_robot/truth/samples", t, PoseArray(header=header(t), names=names, positions=pos,
                                                                  orientations=np.tile([1.0, 0, 0, 0], (len(names), 1)))))
        recs.append((f"{k}/sim_robot/truth/holes", t, PoseArray(header=header(t), positions=holes,
                                                                names=[f"hole_{i}" for i in range(len(holes))],
                                                                orientations=np.tile([1.0, 0, 0, 0], (len(holes), 1)))))
    recs += [(f"{k}/sim_robot/clock", t * S, Scalar(header=header(t * S), value=float(t), unit="s"))
             for t in range(50)]  # a stream the evaluator does not read
    recs.sort(key=lambda r: r[1])
    with McapRunWriter(run_dir / "run.mcap", {"pipeline": "fake"}) as w:
        for i, (key, t, m) in enumerate(recs):
            w.write(key, schemas.type_name(type(m)), schemas.encode(m), i + 1, t, t)


@pytest.mark.parametrize("inserted", [True, False])
def test_a_recorded_run_through_the_real_evaluator_gives_the_table_and_the_exit_code(tmp_path, inserted):
    section = {"name": "fakecell", "seed": 0, "overrides": {}}
    _fake_run_mcap(tmp_path, section, inserted)
    figs, err = dc.evaluate(str(tmp_path), section)
    assert err == "" and figs["success"] is inserted
    rows = {q: mine for q, mine, _ in dc.table_rows(figs, "kinesthetic")}
    assert rows["teaching time [s]"] == "22.0" and rows["demonstrated path [m]"] == "1.000"
    assert rows["optimised path [m]"] == "0.500" and rows["path reduction [%]"] == "50.0"
    assert rows["local replanning [ms]"] == "6.0" and rows["hole estimation error [mm]"] == "1.00"
    s, _ = drive(GOOD_RUN)
    code, msg = dc.outcome(dc.RunResult(s, figures=figs, run_dir=str(tmp_path)))
    assert code == (0 if inserted else 1)
    assert ("verified insertion" if inserted else "truth does not confirm") in msg


def test_the_wanted_records_are_those_the_evaluator_reads_from_the_whole_file(tmp_path):
    """Reading only the evaluator's streams through the index gives the records records_from_mcap gives after
    its filter (the fake run, plus a stream the evaluator does not read)."""
    from nodes.evaluation import records_from_mcap, wanted

    section = {"name": "fakecell", "seed": 0, "overrides": {}}
    _fake_run_mcap(tmp_path, section, True)
    mine = list(dc.wanted_records(str(tmp_path / "run.mcap")))
    theirs = list(records_from_mcap(tmp_path / "run.mcap", only=wanted))
    assert [(k, t) for k, t, _ in mine] == [(k, t) for k, t, _ in theirs] and len(mine) > 50
    assert all(wanted(k) for k, _, _ in mine)
    from pbd.mcap_io import read_messages

    assert len(mine) == len(list(read_messages(tmp_path / "run.mcap"))) - 50  # the clock left out
