"""Nodes used only by the end-to-end tests."""

import dataclasses

from pbd.contract import FatalError, Input, Logic, NodeSpec, Output, param
from schemas import Header, PoseArray, Scalar, SceneState


class Crasher(Logic):
    """Publishes a counter and exits with an error after ``fail_after`` ticks."""

    def __init__(self, params):
        super().__init__(params)
        self.n = 0

    def on_tick(self):
        self.n += 1
        if self.n > self.params.fail_after:
            raise FatalError(f"crashing on purpose after {self.params.fail_after} ticks")
        return [("count", Scalar(header=Header(stamp_ns=self.n), value=float(self.n)))]


@dataclasses.dataclass(frozen=True)
class CrasherParams:
    tick_hz: float = param(20.0, unit="Hz", doc="tick rate", gt=0)
    fail_after: int = param(5, unit="1", doc="ticks before failing", ge=0)


CRASHER = NodeSpec(name="crasher", logic=Crasher, params=CrasherParams, outputs={"count": Output(Scalar)})


class _Sink(Logic):
    def on_message(self, input, msg):
        return None


_SPY_INPUTS = {"poses": Input(PoseArray, source=""), "scene": Input(SceneState, source="")}
SPY = NodeSpec(name="spy", logic=_Sink, inputs=_SPY_INPUTS)
EVALUATOR = NodeSpec(name="evaluator", logic=_Sink, inputs=_SPY_INPUTS, role="evaluator")


class _Stubborn(Logic):
    """Takes ``close_s`` seconds to close (a node that cannot stop in time)."""

    def close(self):
        import time

        time.sleep(self.params.close_s)


@dataclasses.dataclass(frozen=True)
class StubbornParams:
    close_s: float = param(30.0, unit="s", doc="time to close", ge=0)


STUBBORN = NodeSpec(name="stubborn", logic=_Stubborn, params=StubbornParams)
