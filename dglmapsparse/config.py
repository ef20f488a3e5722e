"""Dataclass configurations overridden from JSON: every key checked against the field's type.

``override(conf, {"detect": {"foliage": 0.8}, "appearance": {"strength": 0.3}}, source)`` returns
a copy of the dataclass ``conf`` with those fields replaced; nested dataclasses and dicts are
merged key by key, so a file names only what it changes. An unknown key or a value of the wrong
type raises an ``InputError`` naming the file and the dotted key (``appearance.strenght: unknown
key; known: ...``) rather than being ignored or silently coerced.

May import: io_utils.
"""

import dataclasses
import json
import typing
from pathlib import Path

from .io_utils import InputError


def read_json(path):
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such config file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON: {e}") from e
    if not isinstance(data, dict):
        raise InputError(path, "a config file holds one JSON object of field: value")
    return data


def override(conf, values: dict, source="config", prefix=""):
    """A copy of the dataclass instance ``conf`` with ``values`` (a JSON-like dict) applied."""
    if not isinstance(values, dict):
        raise InputError(source, f"{prefix or 'the config'}: expected an object of field: value")
    hints = typing.get_type_hints(type(conf))
    names = [f.name for f in dataclasses.fields(conf)]
    changes = {}
    for key, value in values.items():
        where = f"{prefix}{key}"
        if key not in names:
            raise InputError(source, f"{where}: unknown key; known: {', '.join(names)}")
        changes[key] = _value(getattr(conf, key), hints[key], value, source, where)
    return dataclasses.replace(conf, **changes)


def _fail(source, where, expected, value):
    raise InputError(source, f"{where}: expected {expected}, got {json.dumps(value)}")


def _value(current, hint, value, source, where):
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return override(current, value, source, where + ".")
    if origin is dict:
        if not isinstance(value, dict):
            _fail(source, where, "an object", value)
        merged = dict(current)
        for key, item in value.items():
            if key in merged:
                merged[key] = _value(merged[key], args[1], item, source, f"{where}.{key}")
            elif dataclasses.is_dataclass(args[1]):  # a new entry must give every field
                missing = [f.name for f in dataclasses.fields(args[1]) if f.name not in (item or {})]
                if not isinstance(item, dict) or missing:
                    raise InputError(source, f"{where}.{key}: a new entry needs every field; missing {missing}")
                blank = args[1](**{f.name: None for f in dataclasses.fields(args[1])})
                merged[key] = _value(blank, args[1], item, source, f"{where}.{key}")
            else:
                raise InputError(source, f"{where}.{key}: unknown key; known: {', '.join(merged)}")
        return merged
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            _fail(source, where, "a list", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(None, args[0], v, source, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(source, where, f"a list of {len(args)} values", value)
        return tuple(_value(None, a, v, source, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is bool:
        if not isinstance(value, bool):
            _fail(source, where, "true or false", value)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(source, where, "an integer", value)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(source, where, "a number", value)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            _fail(source, where, "a string", value)
        return value
    raise TypeError(f"{where}: no JSON conversion for {hint}")  # a field type this module does not know
