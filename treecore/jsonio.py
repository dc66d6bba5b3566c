"""JSON written by users (cameras, manifests, parameters): every way a text can fail to be
JSON (invalid syntax or UTF-8, nesting too deep, an integer too long to convert) becomes one
InputError naming where it came from."""
from __future__ import annotations

import json
import os
from pathlib import Path

from .errors import InputError


def parse_json(text: str | bytes, where: str):
    """The JSON value of ``text`` (bytes: UTF-8, a byte-order mark allowed).

    Raises InputError ``"<where>: ..."`` for anything that is not JSON."""
    try:
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).decode("utf-8-sig")
        return json.loads(text)
    except UnicodeDecodeError as exc:
        raise InputError(f"{where}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    except RecursionError:
        raise InputError(f"{where}: JSON nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise InputError(f"{where}: unreadable JSON ({exc})") from None


def read_json(path: str | os.PathLike):
    """The JSON value of a file; InputError naming the file when it cannot be read or parsed."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    return parse_json(data, str(path))
