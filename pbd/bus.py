"""Zenoh session set-up, key expressions and the per-sample attachment.

Keys are ``pbd/<cell>/<node>/<stream>``. Every sample a pbd node publishes
carries an attachment with its schema, sequence number and sim stamp so that
receivers (the recorder, gap counters) learn them without decoding the payload:
the byte ``0x01``, ``seq`` and ``stamp_ns`` as little-endian int64, then the
type name in UTF-8 (17 fixed bytes, the sequence number at bytes 1..8).
"""

from __future__ import annotations

import os
import socket
import struct

ROUTER_ENV = "PBD_ROUTER"  # e.g. "tcp/127.0.0.1:7447": the endpoint nodes connect to
CELL_ENV = "PBD_CELL"


def key(cell: str, node: str, stream: str) -> str:
    return f"pbd/{cell}/{node}/{stream}"


def alive_key(cell: str, node: str) -> str:
    return f"pbd/{cell}/{node}/alive"


def resolve_source(cell: str, source: str) -> str:
    """``node/stream`` (or a full ``pbd/...`` key expression) -> key expression."""
    if source.startswith("pbd/"):
        return source
    if source == "**":
        return f"pbd/{cell}/**"
    return f"pbd/{cell}/{source}"


ATT_V1 = 1  # first byte of the attachment: its layout version
ATT_HEAD = struct.Struct("<Bqq")  # version, seq, stamp_ns; the type name (UTF-8) follows
_unpack_head = ATT_HEAD.unpack_from
_HEAD_LEN = ATT_HEAD.size


def pack_attachment(type_name: str, seq: int, stamp_ns: int) -> bytes:
    return ATT_HEAD.pack(ATT_V1, seq, stamp_ns) + type_name.encode()


def unpack_attachment(raw: bytes | None) -> tuple[str, int, int] | None:
    """(type, seq, stamp_ns) or None if absent or malformed."""
    if not raw or raw[0] != ATT_V1 or len(raw) < _HEAD_LEN:
        return None
    try:
        _, seq, stamp = _unpack_head(raw)
        return bytes(raw[_HEAD_LEN:]).decode(), seq, stamp
    except (struct.error, UnicodeDecodeError):
        return None


MALLOC_TUNE_ENV = "PBD_MALLOC_TUNE"  # "0" leaves the C allocator as it is
_MALLOC_TUNED = False


def tune_malloc() -> bool:
    """Keep MiB-sized buffers (depth images, point clouds, their encoded messages and zenoh's copies) on the
    heap: glibc serves allocations above its mmap threshold with a fresh mmap, and every message then pays
    hundreds of page faults (a 1 MiB publish costs about 330 us instead of 70 us). Sets M_MMAP_THRESHOLD to
    32 MiB (glibc's maximum) and M_TRIM_THRESHOLD to 64 MiB, once per process; a no-op without glibc or with
    $PBD_MALLOC_TUNE=0. Returns whether the allocator is tuned."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED or os.environ.get(MALLOC_TUNE_ENV, "1") == "0":
        return _MALLOC_TUNED
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
        _MALLOC_TUNED = bool(libc.mallopt(m_mmap_threshold, 32 << 20)) and bool(
            libc.mallopt(m_trim_threshold, 64 << 20))
    except (OSError, AttributeError):
        _MALLOC_TUNED = False
    return _MALLOC_TUNED


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _zenoh():
    import zenoh

    return zenoh


def client_config(endpoint: str | None = None):
    """A client session config that connects only to ``endpoint`` (default
    $PBD_ROUTER) with multicast scouting off."""
    zenoh = _zenoh()
    endpoint = endpoint or os.environ.get(ROUTER_ENV)
    if not endpoint:
        raise RuntimeError(f"no router endpoint: set ${ROUTER_ENV} (the launcher does) or pass --router")
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", f'["{endpoint}"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return c


def router_config(listen: list[str]):
    """A router config listening on ``listen`` endpoints only, no scouting."""
    zenoh = _zenoh()
    import json

    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", "[]")
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return c


def open_client(endpoint: str | None = None):
    tune_malloc()
    return _zenoh().open(client_config(endpoint))


class Router:
    """An in-process Zenoh router on 127.0.0.1 (a free port unless given)."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", extra_listen: list[str] | None = None):
        zenoh = _zenoh()
        tune_malloc()  # the router copies every sample it forwards
        last = None
        for _ in range(5):
            p = port or free_port(host)
            self.endpoint = f"tcp/{host}:{p}"
            try:
                self.session = zenoh.open(router_config([self.endpoint] + list(extra_listen or [])))
                self.port = p
                return
            except Exception as e:  # port taken between probe and bind: try another
                last = e
                if port:
                    break
        raise RuntimeError(f"cannot start the zenoh router on {self.endpoint}: {last}")

    def close(self):
        try:
            self.session.close()
        except Exception:
            pass
