"""The recorder node: every stream of the cell to ``<run_dir>/run.mcap``.

Consumes ``streams``: every sample on ``pbd/<cell>/**`` (raw, undecoded; its own outputs are
excluded by the runtime), in arrival order, never dropped. Produces ``stats``
(pbd.Diagnostics, once a second): per recorded key the messages written (``received``) and the
missing sequence numbers (``gaps``); level 1 once any gap was seen.

Each sample is written as it arrives (:class:`pbd.mcap_io.McapRunWriter`): log time = the receive
wall time the runtime stamped, publish time = the header stamp (sim time), sequence = the stream's
seq. The open chunk is flushed at least every ``flush_s`` (<= 1 s), so a ``kill -9`` loses at most
that much and leaves a file that :func:`pbd.mcap_io.read_messages` and mcap's streaming reader
read up to the last flushed chunk. On close (SIGTERM/SIGINT) the file gets its summary and
``summary.json`` is written next to it (key ``recorder``: over every part of the run and every
recorder that wrote one, files, per-stream counts, bytes, gaps, resets; this recorder's own figures
under ``this_recorder``).

A recorder restarted on the same run folder (the launcher's restart policy) never truncates: it
continues the run as the next part (``run_001.mcap``, ...), counts what it missed while down as
gaps, and finalises the part its killed predecessor left (summary, indexes: in the background). Failing to
write (disk full, ...) raises :class:`pbd.contract.FatalError`: the process exits
non-zero and the pipeline's restart policy or failure applies.

The run folder, the pipeline, its text, the resolved parameters of every node and the code's revision come
from the run's context (``self.run``, see :class:`pbd.contract.RunContext`); :mod:`pbd.runs` names run folders.

:func:`bench.recording.bench_writer` measures the sustained write rate of the MCAP layer alone on a
depth-camera like load; it chose the defaults below.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import schemas
from schemas import Diagnostics, Header, StreamStats

from .mcap_io import COMPRESSIONS, MiB, McapRunWriter, cell_pattern, run_accounting, run_files
from .contract import FatalError, Input, Logic, NodeSpec, Output, param
from .runs import RUN_DIR_ENV, git_revision, resolve_run_dir, utc_stamp  # noqa: F401 (RUN_DIR_ENV: re-exported)

log = logging.getLogger("pbd.recorder")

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


@dataclasses.dataclass(frozen=True)
class RecorderParams:
    include: list[str] = param(["**"], doc="key globs to record (* one chunk, ** any); relative ones are under "
                                           "pbd/<cell>/")
    exclude: list[str] = param([], doc="key globs not to record, e.g. ['<node>/truth/**'] (a "
                                       "simulator's ground truth)")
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
        p, run = params, self.run
        self.run_dir = resolve_run_dir(run.run_dir, run.pipeline or "default")
        meta = {  # '' run items: the run folder as resolve_run_dir names it, the revision detected here
            "pipeline": run.pipeline or "default",
            "pipeline_yaml": run.pipeline_yaml,
            "params": run.params_json or "{}",
            "git_rev": run.git_rev or git_revision(),
            "run_id": self.run_dir.name,
            "recorder_params": json.dumps(dataclasses.asdict(p)),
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
        """The run's figures over all its parts and every recorder that wrote them (:func:`run_summary`),
        with this recorder's own under ``this_recorder``."""
        w = self.writer
        mine = {
            "files": [p.name for p in w.files],  # what this recorder wrote; the figures below are for these
            "message_count": w.message_count,
            "payload_bytes": w.payload_bytes,
            "file_bytes": sum(p.stat().st_size for p in w.files if p.exists()),
            "gaps": w.total_gaps,
            "skipped": w.skipped,
            "streams": w.stats(),
        }
        return run_summary(w.first_path, mine)


def run_summary(first: str | os.PathLike, this_recorder: dict | None = None) -> dict:
    """The ``recorder`` section of summary.json: :func:`pbd.mcap_io.run_accounting` of the whole run
    (every part, every recorder: ``files``, ``message_count``, ``gaps``, ``streams`` ...), plus
    ``run_files`` (the same list, kept for readers of the old layout) and ``this_recorder``."""
    out = run_accounting(first)
    out["run_files"] = list(out["files"])
    if this_recorder is not None:
        out["this_recorder"] = this_recorder
        out["skipped"] = this_recorder.get("skipped", 0)
    return out


def finalize_run(run_dir: str | os.PathLike) -> dict | None:
    """After a run stopped: finalise every part left without summary (a recorder killed and not
    restarted: :func:`pbd.mcap_check.recover`; a restarted recorder's own finalisation is waited
    for), then write summary.json's recorder section from the files (:func:`run_summary`). Returns
    ``{"recovered": [...], "summary": section}``, or None when there is no recording."""
    from .mcap_check import is_complete, recover

    first = Path(run_dir) / "run.mcap"
    parts = run_files(first)
    if not parts:
        return None
    done = []
    for p in parts:
        if not is_complete(p):
            try:
                r = recover(p, if_needed=True)  # waits for a restarted recorder's own finalisation
                if not r.get("skipped"):
                    done.append(r)
            except (OSError, ValueError) as e:
                done.append({"path": str(p), "error": f"{type(e).__name__}: {e}"})
    # the run-wide figures from the files as they are now (a restarted recorder may have closed before its
    # predecessor's part was finalised): recomputed, keeping the last recorder's own figures
    path = Path(run_dir) / "summary.json"
    old = {}
    if path.exists():
        try:
            old = json.loads(path.read_text()).get("recorder") or {}
        except ValueError:
            old = {}
    section = run_summary(first, old.get("this_recorder"))
    write_summary(path, "recorder", section)
    return {"recovered": done, "summary": section}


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
    tick_hz=TICK_HZ, params=RecorderParams, switch="record",
    run_context=("run_dir", "pipeline", "pipeline_yaml", "params_json", "git_rev"),
)
