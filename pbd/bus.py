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


def attachment_seq(raw: bytes) -> int | None:
    """Just the sequence number of an attachment (cheaper than :func:`unpack_attachment`); None if malformed."""
    if raw and raw[0] == ATT_V1 and len(raw) >= _HEAD_LEN:
        return _unpack_head(raw)[1]
    return None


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
    return _zenoh().open(client_config(endpoint))


class Router:
    """An in-process Zenoh router on 127.0.0.1 (a free port unless given)."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", extra_listen: list[str] | None = None):
        zenoh = _zenoh()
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
