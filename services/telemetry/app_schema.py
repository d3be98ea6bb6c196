"""The part of JSON Schema that Foxglove-compatible apps (Foxglove, Lichtblick) turn into message
definitions for a ``json`` channel with a ``jsonschema`` schema; a channel whose schema goes beyond
it is refused whole ("Failed to parse channel schema"). Pure.

The root and every nested object are ``"type": "object"`` with ``properties``; each property has one
``type`` (a string: no type arrays, no ``"null"``) of boolean, string (no ``contentEncoding`` but
base64), number, integer, object, or array whose ``items`` is one schema of those types (no array of
arrays, no encoded strings); or ``oneOf`` alternatives that are all number constants (an enum). Other
keywords (``required``, ``enum``, ``minimum``, ``additionalProperties``...) are ignored by the apps.
A field that may have no value is left out of ``required`` and out of the message, not typed null.
"""
from __future__ import annotations

_SCALARS = ("boolean", "string", "number", "integer")


def app_schema_problems(schema, where: str = "schema") -> list[str]:
    """What a Foxglove-compatible app refuses in the JSON schema of a channel's messages, each
    naming the field (empty: the apps parse it)."""
    if not isinstance(schema, dict) or schema.get("type") != "object":
        got = schema.get("type") if isinstance(schema, dict) else schema
        return [f'{where}: must be "type": "object", got {got!r}']
    properties = schema.get("properties", {})
    if not isinstance(properties, dict):
        return [f"{where}.properties: must be an object of field schemas, got {properties!r}"]
    problems = []
    for name, field in properties.items():
        at = f"{where}.{name}"
        if not isinstance(field, dict):
            problems.append(f"{at}: a field's schema must be an object, got {field!r}")
        elif "oneOf" in field:
            alternatives = field["oneOf"]
            if not (isinstance(alternatives, list) and all(
                    isinstance(a, dict) and isinstance(a.get("const"), (int, float))
                    and not isinstance(a.get("const"), bool) for a in alternatives)):
                problems.append(f"{at}: oneOf alternatives must all be number constants")
        else:
            problems += _field_problems(field, at, in_array=False)
    return problems


def _field_problems(field: dict, at: str, in_array: bool) -> list[str]:
    kind = field.get("type")
    if isinstance(kind, list):
        return [f"{at}: type arrays ({kind!r}) are not parsed: one type, and leave the field out when it has none"]
    if kind == "object":
        return app_schema_problems(field, at)
    if kind == "string":
        encoding = field.get("contentEncoding")
        if encoding is not None and (in_array or encoding != "base64"):
            return [f"{at}: contentEncoding {encoding!r} is not parsed" + (" in array items" if in_array else "")]
        return []
    if kind in _SCALARS:
        return []
    if kind == "array" and not in_array:
        items = field.get("items")
        if not isinstance(items, dict):
            return [f"{at}: an array needs one items schema, got {items!r}"]
        return _field_problems(items, f"{at}[]", in_array=True)
    if kind == "array":
        return [f"{at}: arrays of arrays are not parsed"]
    return [f"{at}: unsupported type {kind!r}"]
