"""The recorder node: every stream of the cell to ``<run_dir>/run.mcap``.

Consumes ``streams``: every sample on ``pbd/<cell>/**`` (raw, undecoded; its own outputs are
excluded by the runtime), in arrival order, never dropped. Produces ``stats``
(pbd.Diagnostics/1, once a second): per recorded key the messages written (``received``) and the
missing sequence numbers (``gaps``); level 1 once any gap was seen.

Each sample is written as it arrives (:class:`pbd.mcap_io.McapRunWriter`): log time = the receive
wall time the runtime stamped, publish time = the header stamp (sim time), sequence = the stream's
seq. The open chunk is flushed at least every ``flush_s`` (<= 1 s), so a ``kill -9`` loses at most
that much and leaves a file that :func:`pbd.mcap_io.read_messages` and mcap's streaming reader
read up to the last flushed chunk. On close (SIGTERM/SIGINT) the file gets its summary and
``summary.json`` is written next to it (key ``recorder``: files, per-stream counts, bytes, gaps).

A recorder restarted on the same run folder (the launcher's restart policy) never truncates: it
continues the run as the next part (``run_001.mcap``, ...), and counts what it missed while down as
gaps. Failing to write (disk full, ...) raises :class:`pbd.contract.FatalError`: the process exits
non-zero and the pipeline's restart policy or failure applies.

:func:`resolve_run_dir` and :func:`git_revision` are the runtime's one way to name a run folder
and to read the revision; the launcher uses them too.

:func:`bench.recording.bench_writer` measures the sustained write rate of the MCAP layer alone on a
depth-camera like load; it chose the defaults below.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import schemas
from schemas import Diagnostics, Header, StreamStats

from .mcap_io import COMPRESSIONS, MiB, McapRunWriter, cell_pattern, run_files
from .contract import FatalError, Input, Logic, NodeSpec, Output, param

log = logging.getLogger("pbd.recorder")

RUN_DIR_ENV = "PBD_RUN_DIR"  # the launcher may set it so that recorder and rerun_mirror share a run dir
TICK_HZ = 10.0
STATS_PERIOD_S = 1.0
# Chosen with bench_writer() on the 2-core target (30 Hz depth + cloud + small streams = 61 MB/s):
#   zstd (level 3, mcap's fixed level) 4 MiB chunks: ~220 MB/s, file = 0.51 x payload  (~0.27 core)
#   lz4                                4 MiB chunks: ~570 MB/s, file = 0.81 x payload  (~0.11 core)
#   none                               4 MiB chunks: ~1900 MB/s
# CPU is the scarce resource on 2 cores shared with the sim, the renderer and perception, so lz4;
# chunk size barely matters between 1 and 16 MiB (4 MiB was fastest).
DEFAULT_COMPRESSION = "lz4"
DEFAULT_CHUNK_BYTES = 4 * MiB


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


@dataclasses.dataclass(frozen=True)
class RecorderParams:
    run_dir: str = param("", doc=f"run folder; '' = ${RUN_DIR_ENV} or recordings/<pipeline>/<UTC timestamp>/")
    pipeline: str = param("default", doc="pipeline name (folder name and metadata)")
    pipeline_yaml: str = param("", doc="the pipeline YAML text, stored in the 'pbd' metadata record")
    params_json: str = param("", doc="resolved parameters of every node as JSON, stored as metadata 'params'")
    git_rev: str = param("", doc="git revision to store; '' = detect from the repository (or 'unknown')")
    include: list[str] = param(["**"], doc="key globs to record (* one chunk, ** any); relative ones are under "
                                           "pbd/<cell>/")
    exclude: list[str] = param([], doc="key globs not to record, e.g. ['sim_robot/truth/**'] (the sim's ground "
                                       "truth)")
    compression: str = param(DEFAULT_COMPRESSION, doc="chunk compression", choices=tuple(COMPRESSIONS))
    chunk_bytes: int = param(DEFAULT_CHUNK_BYTES, unit="B", doc="uncompressed chunk size", gt=0)
    split_bytes: int = param(0, unit="B", doc="start run_001.mcap, ... once a file holds this many bytes (0 = never)",
                             ge=0)
    split_s: float = param(0.0, unit="s", doc="start a new file after this much log time (0 = never)", ge=0)
    flush_s: float = param(0.5, unit="s", doc="flush the open chunk at least this often (<= 1 s: what a kill -9 "
                                              "may lose)", gt=0, le=1.0)


class Recorder(Logic):
    def __init__(self, params: RecorderParams):
        super().__init__(params)
        p = params
        self.run_dir = resolve_run_dir(p.run_dir, p.pipeline)
        meta = {
            "pipeline": p.pipeline,
            "pipeline_yaml": p.pipeline_yaml,
            "params": p.params_json or "{}",
            "git_rev": p.git_rev or git_revision(),
            "run_id": self.run_dir.name,
            "recorder_params": json.dumps({k: v for k, v in dataclasses.asdict(p).items() if k not in ("pipeline_yaml", "params_json")}),
            "started_utc": utc_stamp(time.time_ns()),
        }
        self.writer = McapRunWriter(self.run_dir / "run.mcap", meta, compression=p.compression,
                                    chunk_size=p.chunk_bytes, split_bytes=p.split_bytes, split_s=p.split_s,
                                    include=[cell_pattern(x) for x in p.include],
                                    exclude=[cell_pattern(x) for x in p.exclude])
        self._flush_ns = int(p.flush_s * 1e9)
        self._flush_ticks = max(1, int(p.flush_s * TICK_HZ))
        self._stats_ticks = max(1, int(round(STATS_PERIOD_S * TICK_HZ)))
        self._ticks = 0
        self._last_flush_log_ns: int | None = None
        self._dirty = False
        self._first_log_ns: int | None = None
        self._last_log_ns = 0
        self._last_stamp = 0
        self._reported_gaps = 0
        self._seq = 0
        if self.writer.first_index:
            log.warning("recorder: %s already holds a run; continuing it as %s", self.run_dir, self.writer.path.name)
        log.info("recording to %s", self.writer.path)

    def _fatal(self, what: str, e: Exception) -> FatalError:
        return FatalError(f"recorder: {what} {self.writer.path}: {e}")

    def on_streams(self, s):
        w = self.writer
        try:
            written = w.write(s.key, s.type, s.payload, s.seq, s.stamp_ns, s.recv_wall_ns)
        except OSError as e:  # disk full, device gone: the recording is broken, say so loudly
            raise self._fatal("cannot write", e) from e
        if not written:
            return None
        t = s.recv_wall_ns
        if self._first_log_ns is None:
            self._first_log_ns = self._last_flush_log_ns = t
        self._last_log_ns = t
        if s.stamp_ns and s.stamp_ns > self._last_stamp:
            self._last_stamp = s.stamp_ns
        self._dirty = True
        # flush by receive time too: under load ticks can come late
        if t - self._last_flush_log_ns >= self._flush_ns:
            self._flush(t)
        return None

    def _flush(self, log_ns=None):
        try:
            self.writer.flush()
        except OSError as e:
            raise self._fatal("cannot flush", e) from e
        self._dirty = False
        if log_ns is not None:
            self._last_flush_log_ns = log_ns
        elif self._last_log_ns:
            self._last_flush_log_ns = self._last_log_ns

    def on_tick(self):
        self._ticks += 1
        if self._dirty and self._ticks % self._flush_ticks == 0:
            self._flush()
        if self._ticks % self._stats_ticks == 0:
            return [("stats", self.stats_message())]
        return None

    def stats_message(self) -> Diagnostics:
        w = self.writer
        gaps = w.total_gaps
        if gaps > self._reported_gaps:
            worst = sorted(((g, k) for k, g in w.gaps().items() if g), reverse=True)[:5]
            log.warning("recorder: %d missing messages so far (%s)", gaps, ", ".join(f"{k}: {g}" for g, k in worst))
            self._reported_gaps = gaps
        streams = [StreamStats(name=k, key=k, received=st["count"], gaps=st["gaps"]) for k, st in w.stats().items()]
        self._seq += 1
        msg = f"{w.message_count} msgs, {w.payload_bytes / MiB:.1f} MiB to {w.path}"
        if gaps:
            msg += f"; {gaps} missing"
        return Diagnostics(header=Header(stamp_ns=self._last_stamp, seq=self._seq), node=self.node_name or "recorder",
                           level=1 if gaps else 0, message=msg, uptime_s=self._ticks / TICK_HZ, streams=streams)

    def close(self):
        # every failure here means an unfinished recording: never a warning in the log, always
        # a non-zero exit (the runtime logs and swallows any other exception from a handler)
        try:
            self.writer.close()
            summary = self.summary()
            write_summary(self.run_dir / "summary.json", "recorder", summary)
        except Exception as e:
            raise self._fatal("cannot finish", e) from e
        log.info("recorder: %d messages, %d missing, in %s", summary["message_count"], summary["gaps"],
                 ", ".join(summary["files"]))
        return [("stats", self.stats_message())]

    def summary(self) -> dict:
        w = self.writer
        return {
            "files": [p.name for p in w.files],  # what this recorder wrote; the figures below are for these
            "run_files": [p.name for p in run_files(w.first_path)],  # every part of the run (a restart adds parts)
            "message_count": w.message_count,
            "payload_bytes": w.payload_bytes,
            "file_bytes": sum(p.stat().st_size for p in w.files if p.exists()),
            "gaps": w.total_gaps,
            "skipped": w.skipped,
            "streams": w.stats(),
        }


def write_summary(path: Path, section: str, figures: dict):
    """Merge ``{section: figures}`` into the JSON file ``path`` (other sections are kept), atomically."""
    data = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except ValueError:
            data = {}
    data[section] = figures
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".summary.", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


NODE = NodeSpec(
    name="recorder", logic=Recorder,
    doc="Records every stream of the cell to <run_dir>/run.mcap (MCAP, msgpack messages, JSON schemas).",
    inputs={"streams": Input(None, source="**", policy="all", doc="every stream of the cell, raw")},
    outputs={"stats": Output(Diagnostics, doc="per recorded key: messages written (received) and gaps")},
    tick_hz=TICK_HZ, params=RecorderParams,
)
