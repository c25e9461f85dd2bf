"""pbd's message types, their validating msgpack codec and their JSON schemas."""

from .core import (  # noqa: F401
    Arr, F32, F64, I32, U8, U16, SchemaError, decode, decoder, encode, encoder, fields_equal, json_schema, peek_type,
    registry, type_name,
)
from .messages import *  # noqa: F401,F403
from .messages import Header  # noqa: F401


def by_name(name: str) -> type:
    """Message class for ``pbd.Name`` or ``pbd.Name/1``; KeyError if unknown."""
    base = name.rpartition("/")[0] if "/" in name else name
    return registry()[base]
