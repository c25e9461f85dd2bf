"""The pacing protocol on its own (pbd/pacing.py): no bus, time passed in."""

import random

import pytest

from pbd.pacing import AckState, PaceConfig, PaceGate, ack_key

MS = 1_000_000
DT = 8 * MS  # one control period of the sim


def gate(nodes=None, timeout_s=5.0, lag_s=None, alive=True, start_timeout_s=60.0):
    g = PaceGate(PaceConfig(clock="sim", nodes=nodes or {"cam": ("sim",)}, streams=("state",),
                            timeout_s=timeout_s, lag_s=lag_s, start_timeout_s=start_timeout_s), now=0.0)
    if alive:
        for n in g.nodes:
            g.on_alive(n, True, 0.0)
    return g


def test_config_is_checked_and_round_trips():
    c = PaceConfig(clock="sim", nodes={"cam": ("sim",), "holes": ("cam",)}, streams=("state",), timeout_s=2.0)
    assert PaceConfig.from_json(c.to_json()) == c
    with pytest.raises(ValueError, match="neither the clock nor paced"):
        PaceConfig(clock="sim", nodes={"holes": ("cam",)})
    with pytest.raises(ValueError, match="timeout_s"):
        PaceConfig(clock="sim", nodes={}, timeout_s=0)
    with pytest.raises(ValueError, match="by itself"):
        PaceConfig(clock="sim", nodes={"sim": ("sim",)})
    assert ack_key("cell", "cam") == "pbd/cell/cam/pace/ack"


def test_a_frame_is_handled_before_the_sim_moves_past_it_plus_one_period():
    g = gate()
    g.ticked(0)
    g.ticked(DT)  # one control period learned from the sim's own stamps
    assert g.lag_ns() == DT
    s = 2 * DT
    g.ticked(s)
    g.published(s)  # a scene state at s
    assert g.ready(s, 0.1)  # the step to s + DT may overlap with the camera's work
    g.ticked(s + DT)
    assert not g.ready(s + DT, 0.1) and g.waiting_for(s + DT, 0.1) == ["cam"]  # not past s + DT without it
    g.on_ack("cam", s, s, 0.12)
    assert g.ready(s + DT, 0.12)
    assert g.waits == 1 and g.wait_s == pytest.approx(0.02)
    assert not g.degraded and g.summary()["degraded"] is False


def test_a_newer_ack_covers_older_stamps_and_unrelated_publications_do_not_block():
    g = gate(lag_s=0.0)
    g.published(10)
    g.published(20)
    assert not g.ready(20, 0.0)
    g.on_ack("cam", 20, 20, 0.0)  # a `latest` input took 20 and never 10: 20 covers it
    assert g.ready(20, 0.0) and g.ready(1000, 0.0)  # nothing newer was published


def test_sim_waits_for_paced_nodes_to_come_alive_then_gives_up_and_says_so():
    g = gate(timeout_s=1.0, alive=False, start_timeout_s=2.0)
    assert not g.ready(0, 0.5)  # the camera is not up: no tick yet (it would miss the first frames)
    assert not g.ready(0, 1.9)
    assert g.ready(0, 2.1)
    assert g.degraded and "never came alive" in g.dropped["cam"]
    (level, node, text), = g.events()
    assert level == "warning" and node == "cam" and "degraded" in text
    g.on_alive("cam", True, 3.0)  # late after all: paced from now on, due only what comes next
    g.published(5 * DT)
    assert g.ready(5 * DT, 3.0) is False and "cam" in g.waiting_for(5 * DT, 3.0)
    g.on_ack("cam", 5 * DT, 5 * DT, 3.1)
    assert g.ready(5 * DT, 3.1)


def test_liveliness_loss_stops_the_wait_and_a_restarted_node_rejoins():
    g = gate(lag_s=0.0)
    g.published(10)
    assert not g.ready(10, 1.0)
    g.on_alive("cam", False, 1.1)  # killed (SIGKILL): its token goes
    assert g.ready(10, 1.1) and g.dropped == {"cam": "liveliness lost"} and g.degraded
    g.published(20)
    assert g.ready(20, 1.5)  # not waited for while dead
    g.on_alive("cam", True, 2.0)  # the launcher restarted it
    assert g.dropped == {}
    assert g.ready(20, 2.0)  # due nothing it could not have seen
    g.published(30)
    assert not g.ready(30, 2.1)  # pacing resumed
    g.on_ack("cam", 30, 30, 2.2)
    assert g.ready(30, 2.2)
    texts = [t for _, _, t in g.events()]
    assert any("liveliness lost" in t for t in texts) and any("pacing resumes" in t for t in texts)
    assert g.summary()["drops"] == {"cam": 1}


def test_a_silent_node_is_dropped_after_the_timeout_and_rejoins_when_it_acks_again():
    g = gate(lag_s=0.0, timeout_s=1.0, start_timeout_s=3.0)
    g.published(5)
    assert not g.ready(5, 0.0) and not g.ready(5, 2.0)  # its first message may take long (start_timeout_s)...
    g.on_ack("cam", 5, 5, 2.5)
    assert g.ready(5, 2.5)
    g.published(10)
    assert not g.ready(10, 3.0)
    assert not g.ready(10, 3.9)
    assert g.ready(10, 4.2)  # hung (alive but silent): dropped
    assert g.dropped["cam"].startswith("silent") and g.degraded
    g.published(20)
    g.on_ack("cam", 10, 10, 4.5)  # it wakes up: rejoins, due what comes from now on
    assert g.dropped == {} and g.ready(20, 4.5)
    g.published(30)
    assert not g.ready(30, 4.6)


def test_a_paced_node_reading_another_paced_node_is_waited_for_too():
    g = gate({"cam": ("sim",), "holes": ("cam",)}, lag_s=0.0)
    g.published(10)
    g.on_ack("cam", 10, 10, 0.0)  # the camera rendered a frame stamped 10
    assert g.waiting_for(10, 0.0) == ["holes"]  # ...which the hole estimator has yet to handle
    g.on_ack("holes", 10, 10, 0.0)
    assert g.ready(10, 0.0)
    g.published(20)
    g.on_ack("cam", 20, 10, 0.0)  # no frame due at 20: nothing new for the estimator
    assert g.ready(20, 0.0)


def test_acks_from_a_previous_run_of_the_clock_are_ignored():
    g = gate(lag_s=0.0)
    g.on_ack("cam", 5_000 * MS, 5_000 * MS, 0.0)  # the sim restarted; this ack is from its old run
    assert g.ignored_acks == 1
    g.published(0)
    assert not g.ready(0, 0.0)  # the old ack does not count for the new frame at 0
    g.on_ack("cam", 0, 0, 0.0)
    assert g.ready(0, 0.0)


def test_ack_state_sends_on_change_and_starts_over_when_stamps_go_back():
    a = AckState()
    assert a.due() is None
    a.handled(10)
    a.published(10)
    assert a.due() == (10, 10) and a.due() is None
    a.handled(20)
    assert a.due() == (20, 10)
    a.handled(0)  # the sim restarted
    assert a.restarts == 1 and a.due() == (0, -1)


def _event_run(seed: int, paced: bool):
    """A discrete-event run on a loaded machine: the sim ticks 8 ms of sim time, taking 0-8 ms of wall time,
    and publishes a scene state every 2nd tick; the camera reads it as a `latest` input of one slot (a newer
    state replaces a waiting one) and takes 0-40 ms of wall time per state; its ack travels 0-2 ms.
    Returns (published, handled, dropped, worst sim-time lead of the sim over an unhandled state)."""
    rnd = random.Random(seed)
    g = gate(lag_s=None)
    wall, t = 0.0, 0
    published, handled, dropped, acks = [], [], [], []
    busy, busy_until, slot = None, 0.0, None
    lead = 0
    while t < 400 * MS:
        if busy is not None and wall >= busy_until:
            handled.append(busy)
            acks.append((wall + rnd.uniform(0.0, 0.002), busy))
            busy = None
        if busy is None and slot is not None:
            busy, slot, busy_until = slot, None, wall + rnd.uniform(0.0, 0.04)
        for arr, stamp in [x for x in acks if x[0] <= wall]:
            g.on_ack("cam", stamp, stamp, arr)
            acks.remove((arr, stamp))
        if paced and not g.ready(t, wall):
            wall += 0.0005
            continue
        lead = max([lead] + [t - x for x in published if x not in handled])
        t += DT
        g.ticked(t)
        if (t // DT) % 2 == 0:
            g.published(t)
            published.append(t)
            if slot is not None:
                dropped.append(slot)
            slot = t
        wall += 0.008 * rnd.uniform(0.0, 1.0)
    return published, handled, dropped, lead, g


@pytest.mark.parametrize("seed", range(5))
def test_lockstep_run_sees_every_frame_whatever_the_consumer_delays(seed):
    """Paced, the camera handles every state and the sim is never more than one period past an unhandled one;
    the same run unpaced drops states (so this test can fail)."""
    published, handled, dropped, lead, g = _event_run(seed, paced=True)
    assert len(published) == 25 and dropped == [] and handled == published[: len(handled)]
    assert len(published) - len(handled) <= 1  # the last one may still be in the works
    assert lead < DT and g.waits > 0 and not g.degraded  # never stepped on from s + DT with s unhandled
    _, handled_u, dropped_u, lead_u, _ = _event_run(seed, paced=False)
    assert dropped_u and lead_u > DT


def test_pipeline_paced_key_builds_the_config_and_bad_ones_are_named():
    from pbd.pipeline import PipelineError, load, paced_inputs

    base = """
name: p
cell: {name: p, seed: 0}
nodes:
  sim_robot: {type: sim_robot}
  depth_camera: {type: depth_camera, inputs: {state: sim_robot/state}}
"""
    p = load("p.yaml", text=base + "paced: [depth_camera]\n")
    assert p.pacing.clock == "sim_robot" and p.pacing.nodes == {"depth_camera": ("sim_robot",)}
    assert p.pacing.streams == ("state",) and paced_inputs(p, "depth_camera") == ["state"]
    p = load("p.yaml", text=base + "paced: {nodes: [depth_camera], timeout_s: 2.5, lag_s: 0.0}\n")
    assert p.pacing.timeout_s == 2.5 and p.pacing.lag_s == 0.0
    for bad, msg in (("paced: [ghost]\n", "no node 'ghost'"),
                     ("paced: [sim_robot]\n", "cannot tell the clock"),
                     ("paced: {nodes: [depth_camera], clock: nope}\n", "no node 'nope'"),
                     ("paced: {nodes: [depth_camera], timeout_s: 0}\n", "timeout_s")):
        with pytest.raises(PipelineError, match=msg):
            load("p.yaml", text=base + bad)
    assert load("p.yaml", text=base).pacing is None  # no paced: key, no pacing


def test_rate_meter_counts_in_sim_and_wall_time_and_restarts_when_time_goes_back():
    from pbd.engine import RateMeter, _declared_hz

    m = RateMeter()
    for i in range(31):
        m.add(i * 33_333_333, 10.0 + 0.1 * i)  # 30 Hz of sim time, 10 Hz of wall time (rtf 1/3)
    assert m.sim_hz() == pytest.approx(30.0, rel=1e-6) and m.wall_hz() == pytest.approx(10.0)
    m.add(0, 20.0)  # the sim restarted
    assert m.n == 1 and m.sim_hz() == 0.0
    from nodes.sim_robot import NODE as SIM, SimRobotParams

    assert _declared_hz(SIM.outputs["joint_states"], SimRobotParams()) == 125.0
    assert _declared_hz(SIM.outputs["joint_states"], SimRobotParams(rtf=0.0, afap_step_s=0.004)) == 250.0
    assert _declared_hz(SIM.outputs["state"], SimRobotParams(state_hz=30.0)) == 30.0
    assert _declared_hz(SIM.outputs["status"], SimRobotParams()) == 0.0  # none declared


def test_launcher_paces_only_the_paced_nodes_it_runs():
    """--replace depth_camera (a recording stands in): the sim must not wait for a camera that never comes."""
    from pbd.launcher import Launcher
    from pbd.pipeline import load

    from tests.e2e import ROOT

    p = load(str(ROOT / "pipelines" / "cell.yaml"))
    la = Launcher(p, switches={"record": None, "rerun": None}, quiet=True)
    clock = la._pace_role("sim_robot")
    assert clock["role"] == "clock" and clock["nodes"] == {"depth_camera": ["sim_robot"]}
    assert la._pace_role("depth_camera") == {"role": "paced", "clock": "sim_robot", "inputs": ["state"]}
    assert la._pace_role("recorder") is None
    la = Launcher(p, switches={"record": None, "rerun": None}, quiet=True, replace=["depth_camera"])
    assert la._pace_role("sim_robot") is None


def test_ack_of_a_node_with_several_paced_inputs_never_goes_back():
    """fusion_ik reads the sim's joint states and the glove's frames: a frame stamped before the joint state it
    follows in arrival order is no restart, and the ack keeps the newest stamp (it went back once, and the sim
    then waited for a stamp already handled until the pacing timeout dropped the node)."""
    a = AckState()
    a.handled(8 * MS, "joint_states")
    a.published(8 * MS)
    a.handled(7 * MS, "liberty")  # the glove's frame due by the 8 ms tick, arriving after the joint state
    a.published(7 * MS)
    assert a.restarts == 0 and a.due() == (8 * MS, 8 * MS)
    g = gate(lag_s=0.0)
    g.published(8 * MS)
    g.on_ack("cam", a.handled_ns, a.out_ns, 0.0)
    assert g.ready(8 * MS, 0.0)  # the sim goes on: the joint state at 8 ms was handled
    a.handled(12 * MS, "liberty")
    a.handled(0, "joint_states")  # one input's own stamps went back: the clock restarted
    assert a.restarts == 1 and a.due() == (0, -1)


def test_the_gate_says_whom_it_waited_for_and_how_long():
    g = gate(nodes={"cam": ("sim",), "glove": ("sim",)}, lag_s=0.0)
    g.published(8 * MS)
    assert not g.ready(8 * MS, 1.0)  # both due the state at 8 ms
    g.on_ack("glove", 8 * MS, 8 * MS, 1.2)
    assert not g.ready(8 * MS, 1.25)  # 0.25 s: both waited for; then the camera alone
    g.on_ack("cam", 8 * MS, 8 * MS, 1.5)
    assert g.ready(8 * MS, 1.5)
    by = g.summary()["wait_s_by_node"]
    assert by["glove"] == pytest.approx(0.25) and by["cam"] == pytest.approx(0.5)
    assert g.summary()["wait_s"] == pytest.approx(0.5)
    assert g.ready(8 * MS, 3.0) and g.summary()["wait_s_by_node"]["cam"] == pytest.approx(0.5)  # not blocked
