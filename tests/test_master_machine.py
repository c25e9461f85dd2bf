"""The master's state machine against scripted fakes (tests/master_world.py): a full run, and every failure path
stops the robot with the reason in task_state."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.master.machine import PHASE, STATES, MasterParams, TaskMachine, run_summary
from schemas import PlanRequest
from tests.master_world import HOLE_TRUE, KINDS, World, demonstration, point_ik

FULL = ["teach", "optimise", "ready", "execute", "observe_hole", "replan", "execute", "align",
        "release", "verify", "done"]
PAPER_ORDER = FULL[:-3] + ["verify", "release", "done"]


def machine(**kw):
    return TaskMachine(MasterParams(**kw), ik=point_ik)


def taught(world: World, auto=False, cycles=1):
    world.step()
    world.command("teach", method="kinesthetic", auto=auto, cycles=cycles, id="t1")
    assert world.m.state == "teach"
    world.run_until(lambda: False, 0.2)
    world.deliver_demo()
    return world


def test_full_run_teach_to_done():
    w = taught(World(machine()), auto=True)
    assert w.run_until(lambda: w.m.state in ("done", "failed"), 40.0), w.visited()
    assert w.m.state == "done", w.states[-1].reason
    assert w.visited() == FULL
    # every transition published, with its reason, previous state and phase
    tr = [s for s in w.states if s.previous != s.state]
    assert [s.state for s in tr] == FULL and all(s.reason for s in tr)
    assert all(s.phase == PHASE[s.state] and s.command_id == "t1" for s in w.states)
    assert [h[1] for h in w.m.history] == FULL
    # the skill was produced once, with the planner's figures
    assert len(w.skills) == 1 and w.skills[0].tcp_length == pytest.approx(0.81)
    # the sample really is in the (moved) hole, and it was released there
    assert w.in_hole  # the fake world: the released sample lies in the true hole
    res = w.m.results[-1]
    assert res["success"] and res["lateral_m"] < 0.0151 - 0.01475 + 0.0005 and res["depth_m"] > 0.003
    assert not w.grasped and w.opening > 0.036
    # one real pbd.PlanRequest: the demonstration, its events, the taught hole, the held sample
    [req] = w.plan_requests
    assert isinstance(req, PlanRequest) and len(req.times) == len(demonstration().times)
    assert req.t_close < req.t_open and req.held_object == "sample_0"
    assert np.allclose(req.hole_pose.position, HOLE_TRUE)
    # the local replanner got the skill's plan; its tail went to the old goal moved with the estimated hole, and
    # the master relayed it to the robot as is
    plan = next(m for _, n, m in w.outputs if n == "plan")
    assert plan.segment_kinds == list(KINDS) and np.allclose(plan.hole_pose.position, HOLE_TRUE)
    [(stamp, T_goal)] = w.replans
    relayed = [m for _, n, m in w.outputs if n == "trajectory" and m.start_ns == stamp + 100_000_000]
    assert len(relayed) == 1 and np.allclose(relayed[0].positions[-1][:3], T_goal[:3, 3])
    # the Z is centred on the estimated hole, corrected by the measured grasp (not the demonstrated one)
    z = next(m for _, n, m in w.outputs if n == "trajectory" and m is not relayed[0] and len(m.times) > 100)
    xy, count = np.unique(np.round(z.positions[:, :2], 9), axis=0, return_counts=True)
    centre = xy[np.argmax(count)]  # the descent at the hole centre: the most repeated TCP xy
    assert np.linalg.norm(centre - (w.hole[:2] + w.hole_error[:2] - [0.0012, 0.0008])) < 1e-6
    # camera and perception only on while needed, all off at the end
    assert not any(w.enabled.values())
    first_cam = next(t for t, n, on in w.enable_log if n == "depth_camera" and on)
    assert first_cam >= next(t for t, n, m in w.outputs if n == "trajectory")
    assert w.stops == ["master: sample inside the hole, Z motion stopped"]


def test_paper_order_verifies_the_held_sample_then_releases():
    w = taught(World(machine(release_first=False)), auto=True)
    assert w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "done", w.states[-1].reason
    assert w.visited() == PAPER_ORDER and w.in_hole
    assert w.m.results[-1]["depth_m"] > 0.0004  # the held sample, pressed into the hole


def test_hole_moving_during_the_tail_is_replanned():
    w = taught(World(machine(), hole_jump_at=2.6, hole_jump=(0.003, -0.002, 0.0)), auto=True)
    assert w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "done", w.states[-1].reason
    assert len(w.replans) == 2  # the fake replanner splices again for the moved estimate
    assert [s.state for s in w.states if s.previous != s.state].count("replan") == 2
    assert "tail 2 of this cycle" in w.states[-1 - [s.state for s in reversed(w.states)].index("execute")].reason \
        or any("tail 2 of this cycle" in s.reason for s in w.states)
    assert np.allclose(w.m.run.T_base_hole[:3, 3], w.hole + w.hole_error, atol=1e-12)  # aligned to the new one
    assert w.in_hole


def test_run_several_cycles_returns_to_start_and_turns_disk():
    w = taught(World(machine()), auto=True, cycles=2)
    # the fake tray hands over a new sample at the same place every cycle
    assert w.run_until(lambda: len(w.m.results) == 2 or w.m.state == "failed", 80.0)
    assert [r["success"] for r in w.m.results] == [True, True], w.states[-1].reason
    assert w.sent.get("cycle") == 2 and w.m.state == "done"  # a new disk angle at each cycle's start
    assert w.sent.get("plan") == 2 and w.sent.get("hole_target") == 2  # the replanner and estimator told each time
    assert all(r["cycle_s"] > 0 for r in w.m.results)
    s = run_summary(w.m.results)
    assert (s["cycles"], s["successes"], s["success_rate"], s["failures"]) == (2, 2, 1.0, [])
    assert s["cycle_s_p50"] == pytest.approx(np.median([r["cycle_s"] for r in w.m.results]))
    assert s["replan_ms_mean"] == pytest.approx(12.0)


def test_node_dies_mid_execution_stops_robot_with_reason():
    w = taught(World(machine(), tracker_dies_at=3.0), auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed"
    last = w.states[-1]
    assert "tracker stale" in last.reason and last.previous in ("execute", "observe_hole", "replan", "align",
                                                                 "verify")
    assert w.stops and "tracker stale" in w.stops[-1] and w.mode == "stopped"
    # the robot holds after the stop
    q = w.q.copy()
    w.run_until(lambda: False, 0.5)
    assert np.allclose(w.q, q)


def test_runtime_stale_hook_stops_robot():
    w = taught(World(machine()), auto=True)
    w.run_until(lambda: w.m.state == "execute" and w.m.run.spliced, 20.0)
    w.route(w.m.on_stale("tracker"))
    assert w.m.state == "failed" and "tracker stale" in w.states[-1].reason and w.stops


def test_stale_hook_ignored_when_not_needed():
    w = taught(World(machine()))
    w.run_until(lambda: w.m.state == "ready", 5.0)
    w.route(w.m.on_stale("camera"))
    assert w.m.state == "ready" and not w.stops


def test_quiet_while_switched_off_is_no_fault():
    w = taught(World(machine()))
    w.run_until(lambda: w.m.state == "ready", 5.0)
    for src in ("camera", "hole", "tracker"):  # the runtime saw them go quiet while the master had them off
        w.route(w.m.on_stale(src))
    w.command("execute")
    assert w.run_until(lambda: w.m.state in ("done", "failed"), 40.0) and w.m.state == "done", w.states[-1].reason


def test_stale_camera_blocks_hole_step():
    w = taught(World(machine(), camera_dies_at=0.5), auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed" and "camera stale" in w.states[-1].reason
    assert not w.replans and "observe_hole" not in w.visited()
    assert w.stops and w.mode == "stopped"


def test_hole_never_found_stops_before_insertion_rather_than_guessing():
    w = taught(World(machine(), hole_not_found=True), auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed" and "not guessing the hole" in w.states[-1].reason
    assert not w.replans and w.stops
    # waited at the transport's end (above the taught hole), then stopped: no insertion at the taught place
    assert w.m.run.traj_end_ns < w.m.now_ns <= w.m.run.traj_end_ns + 2_000_000_000 + 20_000_000
    assert w.sent["trajectory"] == 1 and "align" not in w.visited()


def test_plan_failure_fails_safely():
    w = taught(World(machine(), plan_fails="optimise"), auto=True)
    w.run_until(lambda: w.m.state in ("ready", "failed"), 5.0)
    assert w.m.state == "failed" and "optimise failed" in w.states[-1].reason
    assert "no collision-free path" in w.states[-1].reason
    assert "trajectory" not in w.sent and w.m.skill is None


def test_failed_path_back_to_the_start_stops_the_next_cycle():
    w = taught(World(machine(), plan_fails="move"), auto=True, cycles=2)
    w.run_until(lambda: w.m.state == "failed", 60.0)
    assert w.m.state == "failed" and "move failed: move: no collision-free path" in w.states[-1].reason
    assert [r["success"] for r in w.m.results] == [True, False] and w.stops[-1].startswith("master: move failed")
    assert w.mode == "stopped"


def test_replan_failure_stops_robot():
    w = taught(World(machine(), replan_fails=True), auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed" and "local replanning failed" in w.states[-1].reason
    assert w.stops and "local replanning failed" in w.stops[-1] and w.mode == "stopped"


def test_silent_planner_times_out():
    w = taught(World(machine(plan_timeout_s=2.0), planner_silent=True))
    w.run_until(lambda: w.m.state == "failed", 5.0)
    assert "timed out" in w.states[-1].reason and "optimise" in w.states[-1].reason


def test_silent_local_replanner_is_asked_again_then_stops_the_robot():
    w = taught(World(machine(), replanner_silent=True), auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed" and "no spliced tail from the local replanner" in w.states[-1].reason
    asked = [s for s in w.states if "asking it again" in s.reason]
    assert len(asked) >= 2 and w.sent["plan"] == 1 + len(asked)  # the plan re-sent: the replanner starts afresh
    assert w.sent["trajectory"] == 1 and w.stops and "align" not in w.visited()


def test_unexpected_contact_fails_with_robot_reason():
    w = taught(World(machine(), robot_contact_at=3.0), auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed"
    assert "robot stopped by itself: unexpected contact sample_0 / carrier_disk" in w.states[-1].reason


def test_robot_refusing_a_trajectory_fails_with_its_reason():
    w = taught(World(machine(), reject_trajectory_after=2.41), auto=True)  # the spliced tail is refused
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed" and "robot refused the trajectory command" in w.states[-1].reason
    assert "velocity 3.4 rad/s" in w.states[-1].reason and w.stops


def test_a_repeated_old_ack_does_not_hide_a_refusal():
    from pbd.contract import header
    from schemas import RobotStatus

    w = taught(World(machine()))
    w.run_until(lambda: w.m.state == "ready", 5.0)
    st = w.m._status
    w.command("execute")  # trajectory sent; the robot has not answered yet
    old = RobotStatus(header=header(w.t_ns), mode="hold", last_command="trajectory", accepted=True,
                      commands_accepted=st.commands_accepted, commands_rejected=st.commands_rejected)
    assert w.m.on_status(old) == [] and w.m.state == "execute"  # the periodic status of the previous command
    refusal = RobotStatus(header=header(w.t_ns), mode="hold", last_command="trajectory", accepted=False,
                          detail="trajectory: start 0.2 rad from the held position",
                          commands_accepted=st.commands_accepted, commands_rejected=st.commands_rejected + 1)
    w.route(w.m.on_status(refusal))
    assert w.m.state == "failed" and "start 0.2 rad from the held position" in w.states[-1].reason


def test_same_inputs_same_decisions():
    runs = []
    for _ in range(2):
        w = taught(World(machine()), auto=True)
        w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
        runs.append([(t, n, getattr(m, "state", None), getattr(m, "reason", None)) for t, n, m in w.outputs])
    assert runs[0] == runs[1] and len(runs[0]) > 20


def test_grasp_failure():
    w = taught(World(machine(), grasp_fails=True), auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 20.0)
    assert w.m.state == "failed" and "grasp failed" in w.states[-1].reason and w.stops


def test_abort_and_refused_commands():
    w = taught(World(machine()), auto=True)
    w.run_until(lambda: w.m.state == "execute", 5.0)
    w.command("teach", method="kinesthetic")
    assert w.m.state == "execute" and "refused: busy" in w.states[-1].reason
    w.command("abort", reason="operator")
    assert w.m.state == "failed" and "aborted by command: operator" in w.states[-1].reason and w.stops
    w.command("reset")
    assert w.m.state == "ready"
    w.command("teach", method="glove")
    assert w.m.state == "ready" and "method must be one of" in w.states[-1].reason
    w.command("status")
    assert w.states[-1].state == "ready"


def test_execute_needs_a_skill_and_optimise_a_demonstration():
    w = World(machine())
    w.step()
    w.command("execute")
    assert w.m.state == "idle" and "no skill" in w.states[-1].reason
    w.command("optimise")
    assert w.m.state == "idle" and "no demonstration" in w.states[-1].reason


def test_bad_demonstration_is_refused():
    w = World(machine())
    w.step()
    w.command("teach", method="teleoperation")
    w.deliver_demo("kinesthetic")
    assert w.m.state == "failed" and "method 'kinesthetic' is not the one asked for" in w.states[-1].reason


@pytest.mark.parametrize("release_first", [True, False])
def test_sample_outside_hole_is_not_success(release_first):
    # a hole estimate 4 mm off, a Z too small to find the hole: the sample never drops in
    w = taught(World(machine(z_amplitude=0.001, release_first=release_first), hole_error=(0.004, 0.0, 0.0)),
               auto=True)
    w.run_until(lambda: w.m.state in ("done", "failed"), 40.0)
    assert w.m.state == "failed" and "insertion not verified" in w.states[-1].reason
    assert "below the hole plane" in w.states[-1].reason and not w.in_hole
    assert w.grasped != release_first  # the paper's order never lets go of a sample it did not verify
    assert not w.m.results[-1]["success"]
    assert run_summary(w.m.results)["failures"] == [w.m.results[-1]["reason"]]


def test_states_are_declared():
    assert set(FULL) | {"idle", "failed"} == set(STATES)


@pytest.mark.parametrize("lift", [0.05, 0.0])
def test_the_path_back_to_the_start_leaves_the_released_sample_straight_up_first(lift):
    # after a cycle the open gripper stands around the released sample, which the planners do not know: the path
    # back is planned from depart_lift above, and the robot goes straight up there first
    w = taught(World(machine(depart_lift=lift)), auto=True, cycles=2)  # verify_lift 0: no lift after the release
    assert w.run_until(lambda: any(r.goal is not None and len(r.times) == 0 for r in w.plan_requests[1:]), 60.0)
    q_release = w.q.copy()
    move = [r for r in w.plan_requests if len(r.times) == 0][0]
    np.testing.assert_allclose(np.asarray(move.start)[:3], q_release[:3] + [0.0, 0.0, lift], atol=1e-9)
    assert w.run_until(lambda: w.m.state in ("done", "failed") and w.m.cycle == 2, 80.0), w.visited()
    assert w.m.state == "done", w.states[-1].reason
    back = [m for t, n, m in w.outputs if n == "trajectory"]
    back = next(tr for tr in back if np.allclose(tr.positions[0][:3], q_release[:3], atol=1e-6)
                and np.allclose(tr.positions[-1], w.m.skill.positions[0], atol=1e-9))
    P = np.asarray(back.positions)[:, :3]
    k = int(np.argmin(np.abs(P[:, 2] - (q_release[2] + lift)))) if lift else 0
    np.testing.assert_allclose(P[:k + 1, :2], np.repeat(q_release[None, :2], k + 1, axis=0), atol=1e-9)  # vertical
    assert np.all(np.diff(back.times) > 0)


def test_after_a_verified_cycle_whose_lift_rose_as_far_the_path_back_starts_where_the_robot_stands():
    # the fake world has no camera points to verify with: run to the verification (released, lifted), then ask
    # for the path back as a finished cycle does
    w = taught(World(machine(depart_lift=0.05, verify_lift=0.05)), auto=True, cycles=2)
    assert w.run_until(lambda: w.m.state == "verify" and w.m.run.released, 60.0), w.visited()
    assert w.run_until(lambda: False, 3.0) is False  # the lift runs out
    n = len(w.plan_requests)
    w.m._out = []
    w.m._to_start("cycle 2/2: planning the path back to the start")
    w.route(w.m._out)
    move = w.plan_requests[n]
    np.testing.assert_allclose(np.asarray(move.start), w.q, atol=1e-9)  # no second lift (not collision-checked)
    assert w.m.run.depart is None


def test_the_depart_lift_is_the_highest_collision_free_one():
    class Free:  # a cell whose ceiling lets the TCP rise at most 30 mm
        def free(self, Q, opening):
            return bool(np.max(Q[:, 2]) - Q[0, 2] <= 0.03 + 1e-9)

    w = taught(World(machine(depart_lift=0.05, observe=False)), auto=True, cycles=2)
    w.m.observer = Free()
    assert w.run_until(lambda: any(len(r.times) == 0 for r in w.plan_requests), 60.0)
    move = [r for r in w.plan_requests if len(r.times) == 0][0]
    np.testing.assert_allclose(np.asarray(move.start)[:3], w.m.run.depart[1][0][:3] + [0.0, 0.0, 0.025], atol=1e-9)

    w = taught(World(machine(depart_lift=0.05, observe=False)), auto=True, cycles=2)
    w.m.observer = type("Blocked", (), {"free": lambda self, Q, opening: False})()
    assert w.run_until(lambda: any(len(r.times) == 0 for r in w.plan_requests), 60.0)
    assert w.m.run.depart is None  # the path back is planned from where the robot stands, and the master says so
    assert any("no straight lift" in s.reason for s in w.states)
