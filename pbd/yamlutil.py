"""A YAML loader that refuses duplicate keys.

YAML maps silently keep the last of two equal keys, so a pipeline with two nodes named ``camera``
runs one of them, and ``pbd check`` cannot see it once the file is parsed. :class:`UniqueKeyLoader`
is PyYAML's safe loader with a mapping constructor that raises a ``yaml.constructor.ConstructorError``
(a ``yaml.YAMLError``: line, column and the first occurrence in the text) on a repeated key.
"""

from __future__ import annotations

import yaml
from yaml.constructor import ConstructorError

__all__ = ["UniqueKeyLoader", "safe_load_unique"]


class UniqueKeyLoader(yaml.SafeLoader):
    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            self.flatten_mapping(node)  # merge keys (<<) first: an override through a merge is no duplicate
            seen: dict = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:  # an unhashable key: the base constructor reports it
                    continue
                if first is not None:
                    raise ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"duplicate key {key!r} (first at line {first.line + 1}; YAML would silently keep the last)",
                        key_node.start_mark)
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def safe_load_unique(text: str):
    """``yaml.safe_load`` that raises on a duplicate key."""
    return yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 -- a SafeLoader subclass
