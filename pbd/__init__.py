"""pbd's dataflow runtime: bus session, node shell, launcher, recorder, replay, CLI.

Free of robotics: it knows messages only through ``schemas``.
"""

__version__ = "0.1.0"
