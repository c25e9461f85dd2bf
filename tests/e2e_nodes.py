"""Nodes used only by the end-to-end tests."""

from pbd.node import FatalError, Logic, NodeSpec, Output, Param
from schemas import Header, Scalar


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
