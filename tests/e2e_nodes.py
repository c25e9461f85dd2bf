"""Nodes used only by the end-to-end tests."""

from pbd.node import FatalError, Input, Logic, NodeSpec, Output, Param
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


CRASHER = NodeSpec(
    name="crasher", logic=Crasher, outputs={"count": Output(Scalar)},
    params={"tick_hz": Param(20.0, "Hz", "tick rate"), "fail_after": Param(5, "1", "ticks before failing")},
)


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


STUBBORN = NodeSpec(name="stubborn", logic=_Stubborn, params={"close_s": Param(30.0, "s", "time to close")})
