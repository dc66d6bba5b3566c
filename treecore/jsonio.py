"""JSON in and out.

Read (``parse_json``, ``read_json``): JSON written by users (cameras, manifests, parameters);
every way a text can fail to be JSON (invalid syntax or UTF-8, nesting too deep, an integer
too long to convert) becomes one InputError naming where it came from. So does a key given
twice in one object, which ``json`` would silently take the last of.

Written (``format_json``, and ``write_json`` to a file atomically): indented, with each
list of plain values on one line, so that a manifest's large tables (one row per view) stay
compact and its structure stays readable.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .paths import atomic_file

_NESTED = (dict, list, tuple, np.ndarray)


def parse_json(text: str | bytes, where: str):
    """The JSON value of ``text`` (bytes: UTF-8, a byte-order mark allowed).

    Raises InputError ``"<where>: ..."`` for anything that is not JSON, and for an object
    that gives a key twice (``_unique_keys``)."""
    try:
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).decode("utf-8-sig")
        return json.loads(text, object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:
        raise InputError(f"{where}: the key {exc.key!r} is given twice in one object (give it once; "
                         f"JSON readers differ on which one counts)") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{where}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    except RecursionError:
        raise InputError(f"{where}: JSON nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise InputError(f"{where}: unreadable JSON ({exc})") from None


class _DuplicateKey(Exception):
    """A key ``_unique_keys`` found twice (not a ValueError: json would turn it into one)."""

    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    """``json.loads``' object_pairs_hook: the object's dict; _DuplicateKey for a key given
    twice (O(n) per object)."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen = set()
        for key, _ in pairs:
            if key in seen:
                raise _DuplicateKey(key)
            seen.add(key)
    return out


def read_json(path: str | os.PathLike):
    """The JSON value of a file; InputError naming the file when it cannot be read or parsed."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    return parse_json(data, str(path))


def format_json(data, *, indent: int = 2) -> str:
    """``data`` as JSON text: objects and lists of containers indented by ``indent``, lists of
    plain values (numbers, strings, booleans, null) on one line without spaces. numpy arrays
    and scalars become lists and numbers, paths strings; keys as ``json.dumps`` writes them."""
    def text(value, pad: str) -> str:
        if isinstance(value, np.ndarray) and value.ndim > 1:
            value = list(value)  # rows: one line each, their values known to be plain
        elif isinstance(value, np.ndarray):
            return json.dumps(value.tolist(), separators=(",", ":"), default=_plain_or_fail)
        value = _plain(value)
        if isinstance(value, dict):
            items = [(_key(k), v) for k, v in value.items()]
        elif isinstance(value, (list, tuple)):
            if not any(isinstance(v, _NESTED) for v in value):
                return json.dumps(value, separators=(",", ":"), default=_plain_or_fail)
            items = [(None, v) for v in value]
        else:
            return json.dumps(value, default=_plain_or_fail)
        if not items:
            return "{}" if isinstance(value, dict) else "[]"
        inner = pad + " " * indent
        body = ",\n".join(inner + (f"{k}: " if k is not None else "") + text(v, inner) for k, v in items)
        open_, close = "{}" if isinstance(value, dict) else "[]"
        return f"{open_}\n{body}\n{pad}{close}"

    return text(data, "")


def write_json(path: str | os.PathLike, data, *, durable: bool = False) -> None:
    """Write ``format_json(data)`` to ``path`` atomically: the old file or none, never half
    (``durable``: on the disk when this returns, see ``atomic_file``)."""
    text = format_json(data)
    with atomic_file(Path(path), durable=durable) as tmp:
        tmp.write_text(text)


def _key(key) -> str:
    return json.dumps(key if isinstance(key, str) else json.dumps(key))


def _plain(value):
    """numpy arrays -> lists, numpy scalars -> Python numbers, paths -> strings."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def _plain_or_fail(value):
    plain = _plain(value)
    if plain is value:
        raise TypeError(f"not JSON serialisable: {type(value).__name__}")
    return plain
