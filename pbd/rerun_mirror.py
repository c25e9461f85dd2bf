"""Streams to rerun: ONE mapping from pbd messages to rerun entities, used live and offline.

Entity paths mirror the key expressions: ``pbd/<cell>/<node>/<stream>`` -> ``/<cell>/<node>/<stream>``
(chunks escaped with ``rr.escape_entity_path_part``); a mapping may add children below it
(``.../position/<joint>``) or, for a scene, log under ``/<cell>/scene``.
Every sample is logged on the ``sim_time`` timeline (duration, the header stamp in ns) and, when
known, on ``log_time`` (timestamp, the receive wall time the recorder also stores; rerun's own
injected ``log_time``/``log_tick`` are switched off on recordings made by :func:`new_recording`).
``/<cell>`` is declared right-handed z-up (the sim's world frame). Quaternions arrive (w, x, y, z)
and are handed to rerun as (x, y, z, w).

Mappings are registered by the message families and nodes that own them, never here: a module calls
``@mapper(Cls)`` for its types (``text=True`` for text-like ones that ``max_hz`` must never thin) and
``@scene_logger`` for a function logging a cell's static scene; a node package names its mapping modules with
:func:`pbd.contract.add_rerun_mappings`, and :func:`load_mappings` imports them (the live mirror and the offline
conversion alike). This module maps only the runtime's own messages:

===================================  ==========================================================
Log                                  TextLog
Diagnostics                          Scalars ``.../latency_{p50,p99,max}_s``, ``.../level``
Scalar                               Scalars
anything else                        TextLog: type name + top-level text/number fields (summary_line)
undecodable payload                  TextLog: the type name and the decode error (never raises)
===================================  ==========================================================

When the pipeline describes a cell (a ``cell:`` mapping), the mirror gets it (``needs_cell="optional"``) and
the registered scene loggers draw its static scene once under ``/<cell>``; offline, the cell comes from the
recorded pipeline's ``cell:`` section.

Live (:data:`NODE`, ``mode`` save | serve | none) each sample is logged as it arrives; offline
(:func:`mcap_to_rrd`) the same mapping runs with scalars batched into ``send_columns`` calls.
Save mode never overwrites: if ``run.rrd`` exists (a restarted mirror), it writes ``run_001.rrd``,
... with the same recording id (the run folder's name), so the viewer shows the files as one
recording (``rerun run*.rrd``). ``max_hz`` thins continuous streams only: text-mapped types (Log,
TaskState, Diagnostics, and types without a mapping, e.g. commands) and samples without a stamp
are never dropped.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import os
import re
import signal
import subprocess
import weakref
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np
import rerun as rr

import schemas
from schemas import Diagnostics, Log, Pose, Scalar, SchemaError
from schemas.geometry import quat_to_mat

from .mcap_io import KeyFilter, part_path, read_messages, read_metadata, resolve_files
from .contract import Input, Logic, NodeSpec, build_cell, param, rerun_mappings
from .recorder import resolve_run_dir

log = logging.getLogger("pbd.rerun_mirror")

APP_ID = "pbd"
SIM_TIME = "sim_time"
LOG_TIME = "log_time"
AXIS_M = 0.05  # length of the axes drawn at a pose (m)
POINT_RADIUS_M = 0.002  # radius of cloud points (m)
MARKER_RADIUS_M = 0.01  # radius of pose/candidate markers (m)
_AXIS_RGB = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
_LEVELS = ((40, rr.TextLogLevel.ERROR), (30, rr.TextLogLevel.WARN), (20, rr.TextLogLevel.INFO))
CLOSE_FLUSH_S = 1.0  # close() waits at most this long for rerun to write out (the stop budget is 2 s)
VIEWER_STOP_S = 0.5  # then this long for the web viewer to exit after SIGTERM, before SIGKILL


# ---------------------------------------------------------------- paths and conversions

@lru_cache(maxsize=4096)
def entity_path(key: str) -> str:
    """``pbd/<cell>/<node>/<stream>`` -> ``/<cell>/<node>/<stream>`` (each chunk escaped)."""
    parts = key.split("/")
    if parts and parts[0] == "pbd":
        parts = parts[1:]
    return "/" + "/".join(rr.escape_entity_path_part(p) for p in parts if p)


@lru_cache(maxsize=65536)
def child(ent: str, *names: str) -> str:
    return ent + "".join("/" + rr.escape_entity_path_part(n) for n in names)


def xyzw(q_wxyz) -> np.ndarray:
    """(w, x, y, z) -> (x, y, z, w), for one quaternion or an (k, 4) array."""
    return np.asarray(q_wxyz, np.float64)[..., [1, 2, 3, 0]]


def axes_arrows(positions, orientations_wxyz, length: float = AXIS_M) -> rr.Arrows3D:
    """x, y, z axes (red, green, blue) of k poses as one batch of 3k arrows."""
    p = np.asarray(positions, np.float64).reshape(-1, 3)
    R = quat_to_mat(np.asarray(orientations_wxyz, np.float64).reshape(-1, 4))
    vectors = np.swapaxes(R, 1, 2).reshape(-1, 3) * length  # rows: R[i,:,0], R[i,:,1], R[i,:,2]
    return rr.Arrows3D(origins=np.repeat(p, 3, axis=0), vectors=vectors, colors=np.tile(_AXIS_RGB, (len(p), 1)))


def transform(pose: Pose) -> rr.Transform3D:
    return rr.Transform3D(translation=pose.position, quaternion=rr.Quaternion(xyzw=xyzw(pose.orientation)))


def summary_line(msg: Any, limit: int = 200) -> str:
    """The type name of a message plus its top-level text, number and flag fields, e.g.
    ``pbd.Stop/1 reason='operator'`` (the mirror's line for types without a mapping)."""
    if not hasattr(msg, "__msg_fields__"):
        return type(msg).__name__
    parts = [f"{n}={getattr(msg, n)!r}" for n, (kind, _) in msg.__msg_fields__
             if kind in ("str", "int", "float", "bool") and getattr(msg, n) not in ("", None)]
    line = " ".join([schemas.type_name(msg)] + parts)
    return line if len(line) <= limit else line[: limit - 3] + "..."


def new_recording(application_id: str = APP_ID, recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream with rerun's own wall-clock ``log_time``/``log_tick`` injection off
    (the mirror sets ``log_time`` from the receive time itself)."""
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


def log_static(rec: rr.RecordingStream, entity: str, *archetypes) -> None:
    """Log timeless data (meshes, the static scene) at ``entity``."""
    rec.log(entity, *archetypes, static=True)


# ---------------------------------------------------------------- the mirror

class Mirror:
    """Maps messages onto one recording stream. ``batch_scalars``: buffer scalars per entity and
    send them as columns (offline conversion); otherwise every call logs at once (live)."""

    BATCH_ROWS = 4096

    def __init__(self, rec: rr.RecordingStream, batch_scalars: bool = False):
        load_mappings()
        self.rec = rec
        self.batch = batch_scalars
        self.errors = 0
        self._cells: set[str] = set()
        self._buf: dict[str, tuple[list, list, list]] = {}
        self._stamp = 0
        self._log_ns: int | None = None
        self._has_log_time = False

    # -- operations the mappers use
    def log(self, ent: str, *archetypes) -> None:
        self.rec.log(ent, *archetypes)

    def scalar(self, ent: str, value: float) -> None:
        if not self.batch:
            self.rec.log(ent, rr.Scalars(float(value)))
            return
        b = self._buf.get(ent)
        if b is None:
            b = self._buf[ent] = ([], [], [])
        b[0].append(self._stamp)
        b[1].append(self._log_ns)
        b[2].append(float(value))
        if len(b[2]) >= self.BATCH_ROWS:
            self._send(ent)

    def scalars(self, ent: str, names, values) -> None:
        """One scalar per name at ``<ent>/<name>``."""
        for n, v in zip(names, np.asarray(values, np.float64).tolist()):
            self.scalar(child(ent, n), v)

    def _send(self, ent: str) -> None:
        stamps, logs, vals = self._buf.pop(ent)
        idx = [rr.TimeColumn(SIM_TIME, duration=np.array(stamps, dtype="timedelta64[ns]"))]
        if all(t is not None for t in logs):
            idx.append(rr.TimeColumn(LOG_TIME, timestamp=np.array(logs, dtype="datetime64[ns]")))
        self.rec.send_columns(ent, indexes=idx, columns=rr.Scalars.columns(scalars=np.array(vals)))

    def flush(self) -> None:
        """Send buffered scalar columns."""
        for ent in list(self._buf):
            self._send(ent)

    # -- entry points
    def _set_time(self, key: str, stamp_ns: int, log_time_ns: int | None) -> None:
        cell = key.split("/")[1] if key.startswith("pbd/") and key.count("/") >= 2 else None
        if cell is not None and cell not in self._cells:
            self._cells.add(cell)
            log_static(self.rec, entity_path(f"pbd/{cell}"), rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        self._stamp, self._log_ns = int(stamp_ns), log_time_ns
        self.rec.set_time(SIM_TIME, duration=np.timedelta64(int(stamp_ns), "ns"))
        if log_time_ns is not None:
            self.rec.set_time(LOG_TIME, timestamp=np.datetime64(int(log_time_ns), "ns"))
            self._has_log_time = True
        elif self._has_log_time:  # set_time is sticky: don't leave the previous sample's time
            self.rec.disable_timeline(LOG_TIME)
            self._has_log_time = False

    def log_sample(self, key: str, msg: Any, stamp_ns: int | None = None, log_time_ns: int | None = None) -> None:
        """Log a decoded message received on ``key``. ``stamp_ns`` defaults to its header stamp."""
        if stamp_ns is None:
            hdr = getattr(msg, "header", None)
            stamp_ns = getattr(hdr, "stamp_ns", 0) or 0
        self._set_time(key, stamp_ns, log_time_ns)
        ent = entity_path(key)
        fn = MAPPERS.get(type(msg))
        try:
            if fn is None:
                self.log(ent, rr.TextLog(summary_line(msg), level=rr.TextLogLevel.DEBUG))
            else:
                fn(self, ent, msg)
        except Exception as e:  # a bug in one mapping must not take the mirror down
            self.errors += 1
            if self.errors <= 10 or self.errors % 1000 == 0:
                log.warning("rerun mirror: cannot map %s on %s: %s (%d errors)", type(msg).__name__, key, e, self.errors)
            self.log(ent, rr.TextLog(f"{type(msg).__name__}: not mirrored ({e})", level=rr.TextLogLevel.WARN))

    def log_raw(self, key: str, payload: bytes, type_name: str | None, stamp_ns: int | None,
                log_time_ns: int | None = None) -> bool:
        """Decode and log a raw sample; an undecodable one becomes a TextLog line. True if decoded."""
        try:
            msg = schemas.decode(payload)
        except SchemaError as e:
            self._set_time(key, stamp_ns or 0, log_time_ns)
            self.log(entity_path(key), rr.TextLog(f"{type_name or 'untyped payload'} ({len(payload)} B): {e}",
                                                  level=rr.TextLogLevel.WARN))
            return False
        self.log_sample(key, msg, stamp_ns if stamp_ns else None, log_time_ns)
        return True


_MIRRORS: "weakref.WeakKeyDictionary[rr.RecordingStream, Mirror]" = weakref.WeakKeyDictionary()


def log_sample(rec: rr.RecordingStream, key: str, msg: Any, stamp_ns: int | None = None,
               log_time_ns: int | None = None) -> None:
    """Log one decoded message received on ``key`` to ``rec`` (see the module's mapping table)."""
    m = _MIRRORS.get(rec)
    if m is None:
        m = _MIRRORS[rec] = Mirror(rec)
    m.log_sample(key, msg, stamp_ns, log_time_ns)


# ---------------------------------------------------------------- the mapping

MAPPERS: dict[type, Callable[[Mirror, str, Any], None]] = {}
TEXT_TYPES: set[type] = set()  # mapped as text: max_hz never thins them
SCENE_LOGGERS: list[Callable[[rr.RecordingStream, str, Any], None]] = []


def mapper(*classes, text: bool = False):
    """Register ``fn(mirror, entity, msg)`` as the mapping of message classes (``text``: a text-like type,
    never thinned by ``max_hz``)."""

    def reg(fn):
        for c in classes:
            MAPPERS[c] = fn
            if text:
                TEXT_TYPES.add(c)
        return fn

    return reg


def scene_logger(fn):
    """Register ``fn(rec, root, cell)`` logging a cell's static scene under ``root`` (``/<cell name>``)."""
    SCENE_LOGGERS.append(fn)
    return fn


_loaded: set[str] = set()


def load_mappings() -> None:
    """Import the mapping modules the node packages registered (pbd.contract.add_rerun_mappings)."""
    import importlib

    from .contract import import_node_packages

    import_node_packages()
    for mod in rerun_mappings():
        if mod not in _loaded:
            importlib.import_module(mod)
            _loaded.add(mod)


def log_scene(rec: rr.RecordingStream, cell_name: str, cell) -> int:
    """Log ``cell``'s static scene under ``/<cell_name>`` with every registered scene logger; a failing logger
    is logged, never raised. Returns how many loggers ran."""
    n = 0
    for fn in SCENE_LOGGERS:
        try:
            fn(rec, entity_path(f"pbd/{cell_name}"), cell)
            n += 1
        except Exception as e:  # a broken scene must not take the mirror down
            log.error("rerun_mirror: scene logger %s failed: %s", getattr(fn, "__name__", fn), e)
    return n


@mapper(Log, text=True)
def _log(m: Mirror, ent, msg: Log):
    level = next((lv for n, lv in _LEVELS if msg.level >= n), rr.TextLogLevel.DEBUG)
    m.log(ent, rr.TextLog(f"[{msg.node}] {msg.text}" if msg.node else msg.text, level=level))


@mapper(Diagnostics, text=True)
def _diag(m: Mirror, ent, msg: Diagnostics):
    m.scalar(child(ent, "latency_p50_s"), msg.latency_p50_s)
    m.scalar(child(ent, "latency_p99_s"), msg.latency_p99_s)
    m.scalar(child(ent, "latency_max_s"), msg.latency_max_s)
    m.scalar(child(ent, "level"), msg.level)
    if msg.level and msg.message:
        m.log(child(ent, "message"), rr.TextLog(msg.message, level=rr.TextLogLevel.WARN if msg.level == 1
                                                else rr.TextLogLevel.ERROR))


@mapper(Scalar)
def _scalar(m: Mirror, ent, msg: Scalar):
    m.scalar(ent, msg.value)


# ---------------------------------------------------------------- static scene

def _recorded_cell(meta: dict) -> tuple[str, dict] | None:
    """(cell name, cell section) of the recorded pipeline, if it described a cell (a ``cell:`` mapping)."""
    import yaml

    from .contract import cell_section
    from .pipeline import raw_cell_name

    text = meta.get("pbd", {}).get("pipeline_yaml")
    if not text:
        return None
    try:
        raw = yaml.safe_load(text)
        if isinstance(raw.get("cell"), dict):
            return raw_cell_name(raw), cell_section(raw["cell"])
    except Exception:
        return None
    return None


# ---------------------------------------------------------------- offline

def mcap_to_rrd(mcap_path, rrd_path, application_id: str = APP_ID, recording_id: str | None = None) -> dict:
    """Convert a recording to a rerun ``.rrd`` through the same mapping as the live mirror.
    ``mcap_path`` as for :func:`pbd.mcap_io.read_messages`: a run's first file or folder (every
    part of the run), a later part (that file), or a list of files. ``recording_id`` defaults to
    the run id in the first file's metadata. Returns ``messages``, ``undecodable``, ``errors``,
    ``path``, ``parts`` (the files read)."""
    paths = resolve_files(mcap_path)
    if recording_id is None:
        recording_id = read_metadata(paths[0]).get("pbd", {}).get("run_id") or None
    rrd_path = Path(rrd_path)
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    rec = new_recording(application_id, recording_id)
    rec.save(rrd_path)
    m = Mirror(rec, batch_scalars=True)
    n = bad = 0
    recorded = _recorded_cell(read_metadata(paths[0]))
    try:
        if recorded is not None and SCENE_LOGGERS:
            try:
                log_scene(rec, recorded[0], build_cell(recorded[1]))
            except Exception as e:  # the recording is still worth converting
                log.error("rerun: cannot build the recorded cell for its scene: %s", e)
        for msg in read_messages(paths):
            n += 1
            if not m.log_raw(msg.key, msg.payload, msg.schema_name, msg.publish_time_ns, msg.log_time_ns):
                bad += 1
        m.flush()
        rec.flush()
    finally:
        rec.disconnect()
    return {"messages": n, "undecodable": bad, "errors": m.errors, "path": str(rrd_path),
            "parts": [p.name for p in paths]}


# ---------------------------------------------------------------- the node

_MEMORY = re.compile(r"^\s*\d+(\.\d+)?\s*(%|[KMGT]i?B|B)\s*$", re.IGNORECASE)


try:  # resolved at import: after fork() the child must not dlopen
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):
    _prctl = None


def _die_with_parent():  # runs in the web viewer child before exec: SIGTERM it if the mirror dies
    if _prctl is not None:
        _prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def rerun_cli_binary() -> str:
    """The rerun CLI executable shipped with the SDK (run directly, so that terminating it and
    the parent-death signal reach the viewer process itself, not a Python wrapper)."""
    import rerun_cli

    exe = os.environ.get("RERUN_CLI_PATH") or str(Path(rerun_cli.__file__).with_name("rerun"))
    if not os.path.exists(exe):
        raise FileNotFoundError(f"rerun CLI not found at {exe}")
    return exe


def new_rrd_path(path: str | os.PathLike) -> Path:
    """``path`` if it does not exist, else the first free ``<stem>_001<suffix>``, ``_002`` ...
    (:func:`pbd.mcap_io.part_path`); the file is created empty (``open(..., "xb")``) so that no
    other writer can take it: an existing recording is never overwritten."""
    first, i = Path(path), 0
    first.parent.mkdir(parents=True, exist_ok=True)
    while True:
        p = part_path(first, i)
        try:
            with open(p, "xb"):
                return p
        except FileExistsError:
            i += 1


# Types drawn as text: a rate cap would drop lines, not thin a signal, so they are never capped.
@lru_cache(maxsize=1024)
def rate_capped(type_name: str | None) -> bool:
    """Whether ``max_hz`` may thin samples of ``type_name``: only types with a mapping that draws
    a continuous signal (not :data:`TEXT_TYPES`, not the TextLog fallback, not unknown types)."""
    if not type_name:
        return False
    try:
        cls = schemas.by_name(type_name)
    except KeyError:
        return False
    return cls in MAPPERS and cls not in TEXT_TYPES


@dataclasses.dataclass(frozen=True)
class RerunMirrorParams:
    mode: str = param("save", doc="save: write run.rrd; serve: loopback gRPC + web viewer; none: off",
                      choices=("save", "serve", "none"))
    run_dir: str = param("", doc="run folder for save; '' = $PBD_RUN_DIR or recordings/<pipeline>/<UTC timestamp>/")
    pipeline: str = param("default", doc="pipeline name (run folder)")
    path: str = param("", doc="explicit .rrd path for save (overrides run_dir; if it exists, <stem>_001.rrd ...)")
    grpc_port: int = param(9876, unit="1", doc="serve: gRPC port on 127.0.0.1", ge=0, le=65535)
    web_port: int = param(9090, unit="1", doc="serve: web viewer port on 127.0.0.1 (0 = no web viewer)", ge=0,
                          le=65535)
    memory_limit: str = param("25%", doc="serve: memory the gRPC server buffers for late viewers ('25%', '1GB')")
    include: list[str] = param(["**"], doc="key globs to mirror; relative ones are under pbd/<cell>/")
    exclude: list[str] = param([], doc="key globs not to mirror, e.g. ['sim_robot/truth/**'] (the sim's ground "
                                       "truth)")
    max_hz: float = param(0.0, unit="Hz", doc="per-stream cap in sim time (0 = every message; never on text types "
                                              "or unstamped samples); the MCAP keeps everything", ge=0)
    scene: bool = param(True, doc="log the cell's static scene once, when the pipeline describes a cell")

    def __post_init__(self):
        if not _MEMORY.match(self.memory_limit):
            raise ValueError(f"memory_limit must look like '25%' or '1GB', got {self.memory_limit!r}")


class RerunMirror(Logic):
    def __init__(self, params: RerunMirrorParams):
        super().__init__(params)
        p = params
        self.filter = KeyFilter.for_cell(p.include, p.exclude)
        self._min_dt_ns = int(1e9 / p.max_hz) if p.max_hz > 0 else 0
        self._last_stamp: dict[str, int] = {}
        self._web = None
        self.rec = None
        self.mirror = None
        self.target = ""
        if p.mode == "none":
            return
        if p.mode == "save":
            wanted = Path(p.path) if p.path else resolve_run_dir(p.run_dir, p.pipeline) / "run.rrd"
            path = new_rrd_path(wanted)
            if path != wanted:
                log.warning("rerun mirror: %s exists (a restart?); writing %s", wanted, path.name)
            self.rec = new_recording(APP_ID, recording_id=path.parent.name)
            self.rec.save(path)
            self.target = str(path)
        else:  # serve, loopback only: the gRPC server in-process, the web viewer from the rerun CLI
            self.rec = new_recording(APP_ID)
            sink = rr.GrpcServerSink(bind_ip="127.0.0.1", port=p.grpc_port, server_memory_limit=p.memory_limit)
            self.rec.set_sinks(sink)
            self.target = sink.uri
            if p.web_port:
                self._web = subprocess.Popen(
                    [rerun_cli_binary(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                     str(p.web_port), sink.uri],
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                    preexec_fn=_die_with_parent)
                self.target = f"http://127.0.0.1:{p.web_port}/?url={sink.uri}"
        self.mirror = Mirror(self.rec)
        self._scene_done = not p.scene or self.cell is None
        log.info("rerun mirror: %s %s", p.mode, self.target)

    def _log_scene(self):
        self._scene_done = True
        log_scene(self.rec, self.cell_name or "cell", self.cell)

    def on_streams(self, s):
        if self.mirror is None or not self.filter(s.key):
            return None
        if not self._scene_done:
            self._log_scene()
        if self._min_dt_ns and s.stamp_ns and rate_capped(s.type):  # stamp 0 / None: no time to thin by
            last = self._last_stamp.get(s.key)
            if last is not None and 0 <= s.stamp_ns - last < self._min_dt_ns:
                return None
            self._last_stamp[s.key] = s.stamp_ns
        self.mirror.log_raw(s.key, s.payload, s.type, s.stamp_ns, s.recv_wall_ns)
        return None

    def close(self):
        # bounded: CLOSE_FLUSH_S + VIEWER_STOP_S, inside the 2 s a node has to stop
        if self.rec is not None:
            try:
                self.rec.flush(timeout_sec=CLOSE_FLUSH_S)
            except Exception as e:  # rerun raises when the timeout is reached
                log.warning("rerun mirror: not everything reached %s within %.1f s: %s", self.target, CLOSE_FLUSH_S, e)
            finally:
                self.rec.disconnect()
        if self._web is not None:
            self._web.terminate()
            try:
                self._web.wait(VIEWER_STOP_S)
            except subprocess.TimeoutExpired:
                self._web.kill()
                self._web.wait()
        return None


NODE = NodeSpec(
    name="rerun_mirror", logic=RerunMirror, needs_cell="optional",
    doc="Mirrors every stream of the cell to rerun (run.rrd next to run.mcap, or a loopback viewer).",
    inputs={"streams": Input(None, source="**", policy="latest", queue=8,
                             doc="every stream, raw; a slow viewer drops each stream's oldest rather than stall "
                                 "the cell (and a busy stream never pushes out a quiet one's messages)")},
    params=RerunMirrorParams,
)
