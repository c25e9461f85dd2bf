"""Run folders: the runtime's one way to name the folder a run is written to, and to read the code's revision.

The launcher resolves the run folder once and hands it to the sinks of the run (``RunContext.run_dir``); a sink
started without one (tests, by hand) resolves its own the same way.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

RUN_DIR_ENV = "PBD_RUN_DIR"  # if set, the run folder of every sink started without one
RUN_STAMP_FORMAT = "%Y%m%dT%H%M%SZ"


def utc_stamp(wall_ns: int) -> str:
    """``YYYYmmddTHHMMSSZ`` of a wall time in ns (UTC): the name of a run folder."""
    return time.strftime(RUN_STAMP_FORMAT, time.gmtime(wall_ns * 1e-9))


def resolve_run_dir(run_dir: str | os.PathLike = "", pipeline: str = "default",
                    root: str | os.PathLike = "recordings", create: bool = True,
                    wall_ns: int | None = None) -> Path:
    """The run folder, as an absolute path: ``run_dir`` if given, else $PBD_RUN_DIR if set (both
    used as they are: a restarted sink must find its run), else a new folder
    ``<root>/<pipeline>/<UTC timestamp>`` (:func:`utc_stamp` of ``wall_ns``, default now), with
    ``-1``, ``-2`` ... appended while that name is taken, so an existing folder is never returned.
    ``create``: make the folder (a new one is claimed atomically with ``mkdir``, so two runs
    started in the same second get two folders); with ``create=False`` the new name is only
    checked against what exists now. Reading the wall clock here is the runtime's job (it names the run)."""
    given = run_dir or os.environ.get(RUN_DIR_ENV, "")
    if given:
        p = Path(given).absolute()
        if create:
            p.mkdir(parents=True, exist_ok=True)
        return p
    base = (Path(root) / (pipeline or "default") / utc_stamp(time.time_ns() if wall_ns is None else wall_ns)).absolute()
    p, i = base, 0
    while True:
        if create:
            base.parent.mkdir(parents=True, exist_ok=True)
            try:
                p.mkdir()
                return p
            except FileExistsError:
                pass
        elif not p.exists():
            return p
        i += 1
        p = base.with_name(f"{base.name}-{i}")


def git_revision(where: str | os.PathLike | None = None) -> str:
    """``<sha>`` of HEAD (``<sha>-dirty`` with uncommitted changes to tracked files) of the git
    repository holding ``where`` (default: this package), or "unknown" (no git, not a repository)."""
    where = str(where or Path(__file__).resolve().parent)
    try:
        rev = subprocess.run(["git", "-C", where, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if rev.returncode != 0 or not rev.stdout.strip():
            return "unknown"
        dirty = subprocess.run(["git", "-C", where, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return rev.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
