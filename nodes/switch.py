"""The on/off switch of a node the master runs only in the phases that need it (camera, perception).

A node with an ``enable`` input (pbd.Enable, from ``master/enable``) keeps a :class:`Switch`: it acts on the
messages meant for its own instance name (``Enable.node``) and ignores the others, so one master output can switch
several nodes. While off, the node does no work on its data inputs (it publishes nothing; its state is kept).
``start_enabled`` (a parameter of each such node) is the state before the first Enable: True keeps a pipeline
without a master working as before.
"""

from __future__ import annotations

from schemas import Enable


class Switch:
    """``on``: whether the node works now; ``update(msg)`` applies an Enable meant for ``name``, returns whether
    the state changed."""

    def __init__(self, name: str, on: bool = True):
        self.name, self.on = name, bool(on)
        self.reason = "start_enabled" if on else "waiting for an enable"

    def update(self, msg: Enable) -> bool:
        if msg.node != self.name:
            return False
        changed = self.on != bool(msg.enabled)
        self.on, self.reason = bool(msg.enabled), msg.reason
        return changed
