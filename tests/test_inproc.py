"""pbd.inproc: the in-process executor agrees with process runs and with replay, is deterministic, and keeps the
paced semantics (all / latest inputs, ticks and staleness in sim time)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import schemas
from pbd.contract import Input, Logic, NodeSpec, Output, header, param
from pbd.inproc import InProcError, InProcRun
from pbd.mcap_io import read_messages, read_metadata
from pbd.pipeline import load
from pbd.replay import run_through
from schemas import Scalar


# ---------------------------------------------------------------- test nodes (pipelines name them tests.test_inproc:X)

@dataclasses.dataclass(frozen=True)
class ClockParams:
    tick_hz: float = param(100.0, unit="Hz", doc="ticks per second of sim time", gt=0)
    burst: int = param(3, unit="1", doc="messages on 'burst' per tick", ge=1)
    quiet_after_s: float = param(0.1, unit="s", doc="'beat' stops after this much sim time", ge=0)


class ClockLogic(Logic):
    def __init__(self, params):
        super().__init__(params)
        self.n = 0

    def on_tick(self):
        self.n += 1
        ns = int(round(self.n * 1e9 / self.params.tick_hz))
        out = [("burst", Scalar(header=header(ns), value=float(self.n * 10 + k))) for k in range(self.params.burst)]
        out.append(("count", Scalar(header=header(ns), value=float(self.n))))
        if ns * 1e-9 <= self.params.quiet_after_s:
            out.append(("beat", Scalar(header=header(ns), value=float(self.n))))
        return out


CLOCK = NodeSpec(name="clock", logic=ClockLogic, params=ClockParams,
                 outputs={"burst": Output(Scalar), "count": Output(Scalar), "beat": Output(Scalar)})


@dataclasses.dataclass(frozen=True)
class SinkParams:
    tick_hz: float = param(10.0, unit="Hz", doc="own ticks, sim time", gt=0)


class SinkLogic(Logic):
    def __init__(self, params):
        super().__init__(params)
        self.burst, self.count, self.beats, self.ticks, self.stale = [], [], 0, 0, []

    def on_burst(self, msg):
        self.burst.append(msg.value)

    def on_count(self, msg):
        self.count.append(msg.value)
        return [("echo", Scalar(header=header(msg), value=msg.value))]

    def on_beat(self, msg):
        self.beats += 1

    def on_tick(self):
        self.ticks += 1

    def on_stale(self, input):
        self.stale.append(input)


SINK = NodeSpec(name="sink", logic=SinkLogic, params=SinkParams,
                inputs={"burst": Input(Scalar, source="clock/burst", policy="latest", queue=1),
                        "count": Input(Scalar, source="clock/count", policy="all"),
                        "beat": Input(Scalar, source="clock/beat", policy="latest", timeout_s=0.05)},
                outputs={"echo": Output(Scalar)})

SEMANTICS = """
name: semantics
cell: sem
nodes:
  clock: {type: "tests.test_inproc:CLOCK"}
  sink: {type: "tests.test_inproc:SINK"}
"""


def _semantics(tmp_path):
    path = tmp_path / "semantics.yaml"
    path.write_text(SEMANTICS)
    return str(path)


def test_all_inputs_get_every_message_latest_the_newest_ticks_and_staleness_in_sim_time(tmp_path):
    recs = []
    run = InProcRun(_semantics(tmp_path), on_record=lambda k, s, m: recs.append((k, s, m.value)))
    run.run_for(1.0)
    sink = run.logic("sink")
    n = run.logic("clock").n
    assert n == 100 and run.now_ns == 1_000_000_000
    assert sink.count == [float(i) for i in range(1, n + 1)]  # all: every message, in publish order
    assert sink.burst == [float(i * 10 + 2) for i in range(1, n + 1)]  # latest x1: the newest of each tick
    fig = run.figures()["nodes"]
    assert fig["sink"]["dropped"] == {"burst": 2 * n}
    assert fig["sink"]["calls"] > 2 * n and all(0 < f["cpu_s"] <= f["busy_s"] + 1e-3 for f in fig.values())
    assert sink.ticks == 9  # 10 Hz of sim time: one period after the first clock tick (10 ms), to 1 s
    assert sink.beats == 10 and sink.stale == ["beat"]  # quiet after 0.1 s: stale once, 0.05 s later
    echoes = [(s, v) for k, s, v in recs if k == "pbd/sem/sink/echo"]
    assert echoes == [(i * 10_000_000, float(i)) for i in range(1, n + 1)]  # what a handler publishes is delivered


def test_two_runs_with_one_seed_are_identical(tmp_path):
    def run_once():
        recs = []
        r = InProcRun("pipelines/cell.yaml", overrides=["depth_camera.mode=424x240", "sim_robot.seed=3"],
                      on_record=lambda k, s, m: recs.append((k, s, schemas.encode(m))))
        r.run_for(0.3)
        r.close()
        return recs

    a, b = run_once(), run_once()
    assert len(a) > 100 and {k for k, _, _ in a} >= {"pbd/cell/depth_camera/points", "pbd/cell/sim_robot/state"}
    assert a == b


def test_smoke_agrees_with_the_recorded_process_run():
    """tests/fixtures/smoke.mcap was recorded by `pbd launch` (processes over Zenoh): the same parameters in
    process give the same messages at the same stamps."""
    meta = read_metadata("tests/fixtures/smoke.mcap")["pbd"]
    import json

    params = json.loads(meta["params"])
    rec = {}
    for m in read_messages("tests/fixtures/smoke.mcap"):
        if m.key.endswith("/pose"):
            rec.setdefault(m.key.split("/", 2)[2], []).append(schemas.decode(m.payload))
    fresh = {}
    run = InProcRun("pipelines/smoke.yaml", overrides=[f"source.tick_hz={params['source']['tick_hz']}"],
                    on_record=lambda k, s, m: fresh.setdefault(k.split("/", 2)[2], {}).setdefault(s, m))
    last = max(m.header.stamp_ns for ms in rec.values() for m in ms)
    run.run_until(lambda r: r.now_ns >= last, max_sim_s=60)
    compared = 0
    for stream in ("source/pose", "transform/pose"):
        for m in rec[stream]:
            f = fresh[stream][m.header.stamp_ns]
            assert schemas.fields_equal(m, f, atol=1e-9) == [], (stream, m.header.stamp_ns)
            compared += 1
    assert compared == len(rec["source/pose"]) + len(rec["transform/pose"]) > 20


@pytest.mark.parametrize("pipeline,node,over,sim_s", [
    ("pipelines/smoke.yaml", "transform", [], 1.0),
    ("pipelines/cell.yaml", "depth_camera", ["depth_camera.mode=424x240"], 0.5),
])
def test_its_recording_is_a_run_that_replays_through_the_node(tmp_path, pipeline, node, over, sim_s):
    run = InProcRun(pipeline, overrides=over, record=tmp_path / "run")
    run.run_for(sim_s)
    run.close()
    rep = run_through(str(tmp_path / "run" / "run.mcap"), node)
    assert rep.ok, rep.text()
    assert rep.compared > 10


def test_a_pipeline_without_a_clock_is_refused(tmp_path):
    p = load("pipelines/smoke.yaml", only=["transform"])
    with pytest.raises(InProcError, match="no clock node"):
        InProcRun(p)


def test_inject_delivers_an_outside_message_to_the_wildcard_input():
    from schemas import TaskCommand

    got = []
    run = InProcRun("pipelines/kinesthetic.yaml", skip=["depth_camera", "hole_estimator", "tracker", "obstacle_map",
                                                         "global_planner", "local_replanner"],
                    on_record=lambda k, s, m: got.append((k, getattr(m, "state", None), getattr(m, "reason", ""))))
    run.run_for(0.05)
    run.inject("operator/command", TaskCommand(header=header(run.now_ns), command="status", id="t"))
    states = [(k, s, r) for k, s, r in got if k.endswith("master/task_state")]
    assert states and states[-1][1] == "idle" and np.isfinite(run.now_ns)
