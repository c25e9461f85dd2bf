"""Wiring checks of ``pbd check`` beyond the pipeline schema (issue 10, item 7).

An input wired to another node's ``diagnostics`` or ``log`` stream, or to a full ``pbd/<cell>/<node>/<stream>``
key of this pipeline's cell, must want the schema that stream carries: the runtime would otherwise
reject every sample (hundreds of rejects a second) instead of the check refusing the file once.
Wildcard sources are the quarantine check's business (pbd.pipeline).
"""

from __future__ import annotations

import schemas

__all__ = ["wiring_errors", "router_errors"]

# the link protocols of zenoh's locators (<protocol>/<address>); anything else fails when the router starts
ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")

BUILTIN_STREAMS = {"diagnostics": schemas.Diagnostics, "log": schemas.Log}  # every node publishes these


def _target(src: str, cell: str) -> tuple[str, str] | None:
    """(node, stream) a concrete source names in ``cell``, else None (wildcards, other cells, '**')."""
    if not src or "*" in src or "$" in src:
        return None
    if src.startswith("pbd/"):
        parts = src.split("/")
        if len(parts) != 4 or parts[1] != cell:
            return None
        return parts[2], parts[3]
    parts = src.split("/")
    return (parts[0], parts[1]) if len(parts) == 2 else None


def wiring_errors(path: str, nodes: dict, cell: str) -> list[str]:
    """Errors for inputs whose concrete source carries another schema than the input takes (see the module text)."""
    errors = []
    for n in nodes.values():
        for iname, src in n.inputs.items():
            t = _target(src, cell)
            if t is None:
                continue
            sn, ss = t
            want = n.spec.inputs[iname].schema
            if sn not in nodes:
                if src.startswith("pbd/"):
                    errors.append(f"{path}: node '{n.name}': key 'inputs.{iname}': {src!r} names node '{sn}', "
                                  f"which is not in the pipeline (cell '{cell}')")
                continue
            outs = nodes[sn].spec.outputs
            if ss in outs:
                have = outs[ss].schema
            elif ss in BUILTIN_STREAMS:
                have = BUILTIN_STREAMS[ss]
            else:
                if src.startswith("pbd/"):
                    errors.append(f"{path}: node '{n.name}': key 'inputs.{iname}': {src!r}: node '{sn}' has no "
                                  f"output '{ss}' (outputs: {', '.join(sorted(set(outs) | set(BUILTIN_STREAMS)))})")
                continue
            if want is not None and have is not None and want is not have:
                errors.append(f"{path}: node '{n.name}': key 'inputs.{iname}': {src!r} carries "
                              f"{schemas.type_name(have)} but the input wants {schemas.type_name(want)}")
    return errors


def router_errors(path: str, raw: dict) -> list[str]:
    """Errors of the ``router:`` section zenoh would raise only at launch: an ``extra_listen`` entry that
    is not ``<protocol>/<address>`` of a zenoh link protocol."""
    errors = []
    for i, ep in enumerate((raw.get("router") or {}).get("extra_listen") or []):
        proto, slash, addr = str(ep).partition("/")
        if not slash or not addr or proto not in ZENOH_PROTOCOLS:
            errors.append(f"{path}: key 'router.extra_listen[{i}]': {ep!r} is not a zenoh endpoint "
                          f"<protocol>/<address> (protocols: {', '.join(ZENOH_PROTOCOLS)}), e.g. 'tcp/0.0.0.0:7447'")
    return errors
