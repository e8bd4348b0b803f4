"""The manifest's structure checked against schemas/manifest-v1.json before anything reads it.

A hand-edited or damaged manifest (`null`, `[]`, `"episodes": "abc"`, `"rules": "abc"`) used to
reach code that indexes it and crash with a traceback. This interprets the subset of JSON Schema
that file uses (type, enum, required, properties, items, minimum, maximum, pattern, anyOf, $ref),
so the schema file is the one statement of the structure and no jsonschema dependency is needed
(tests check the file with jsonschema where it is installed). Problems come back as short lines
naming the JSON path, e.g. `$.episodes: expected an object, got a string`.
"""

from __future__ import annotations

import json
import re
from functools import lru_cache
from typing import Any

from dlo_data.resources import resource_dir

_TYPES: dict[str, Any] = {
    "object": dict, "array": list, "string": str, "null": type(None),
    "integer": int, "number": (int, float), "boolean": bool,
}
_NAMES = {dict: "an object", list: "an array", str: "a string", type(None): "null",
          int: "an integer", float: "a number", bool: "a boolean"}


@lru_cache(maxsize=1)
def manifest_schema() -> dict[str, Any]:
    return json.loads((resource_dir("schemas") / "manifest-v1.json").read_text())


def _is(value: Any, t: str) -> bool:
    if isinstance(value, bool) and t in ("integer", "number"):
        return False
    if t == "integer" and isinstance(value, float):
        return value.is_integer()
    return isinstance(value, _TYPES[t])


def _problems(value: Any, schema: dict[str, Any], where: str, root: dict[str, Any]
              ) -> list[str]:
    if "$ref" in schema:
        schema = root["$defs"][schema["$ref"].rsplit("/", 1)[-1]]
    if "anyOf" in schema:
        options = [_problems(value, s, where, root) for s in schema["anyOf"]]
        return [] if any(not o for o in options) else min(options, key=len)
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        if not any(_is(value, t) for t in types):
            want = " or ".join(_NAMES[_TYPES[t] if t != "number" else float] for t in types)
            got = _NAMES.get(type(value), type(value).__name__)
            return [f"{where}: expected {want}, got {got}"]
    if "enum" in schema and value not in schema["enum"]:
        return [f"{where}: {value!r} is not one of {schema['enum']}"]
    out: list[str] = []
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            out.append(f"{where}: {value} is below the minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            out.append(f"{where}: {value} is above the maximum {schema['maximum']}")
    if isinstance(value, str) and "pattern" in schema and not re.search(schema["pattern"], value):
        out.append(f"{where}: {value[:40]!r} does not match {schema['pattern']}")
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                out.append(f"{where}: missing key {key!r}")
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                out += _problems(value[key], sub, f"{where}.{key}", root)
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            out += _problems(item, schema["items"], f"{where}[{i}]", root)
            if len(out) > 20:
                break
    return out


def structure_problems(doc: Any) -> list[str]:
    """Everything structurally wrong with a parsed manifest (empty when it is well formed)."""
    schema = manifest_schema()
    out = _problems(doc, schema, "$", schema)
    if out:
        return out
    idx = doc["episodes"]
    lengths = {k: len(v) for k, v in idx.items() if isinstance(v, list)}
    if len(set(lengths.values())) > 1:
        out.append(f"$.episodes: index columns differ in length ({lengths})")
    return out
