"""treecore.jsonio: format_json, the text every manifest is written as; parse_json, what users' JSON
may be."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from treecore.errors import InputError
from treecore.jsonio import format_json, parse_json, read_json


def test_format_json_is_json_with_lists_of_numbers_on_one_line():
    data = {"format": "x", "up": np.array([0.0, 0.0, 1.0]), "n": np.int64(7), "ok": np.bool_(True),
            "table": {"rows": np.arange(6, dtype=np.int32).reshape(2, 3), "empty": [], "none": {}},
            "views": [{"name": "r_0", "path": Path("a/b.png"), "f": np.float32(0.5)}],
            "mixed": [1, None, "s", 2.5, False], 3: "int key"}
    text = format_json(data)
    assert json.loads(text) == {
        "format": "x", "up": [0.0, 0.0, 1.0], "n": 7, "ok": True,
        "table": {"rows": [[0, 1, 2], [3, 4, 5]], "empty": [], "none": {}},
        "views": [{"name": "r_0", "path": "a/b.png", "f": 0.5}],
        "mixed": [1, None, "s", 2.5, False], "3": "int key"}
    lines = text.splitlines()
    assert '  "up": [0.0,0.0,1.0],' in lines and "      [3,4,5]" in lines
    assert '  "mixed": [1,null,"s",2.5,false],' in lines
    assert all(line.startswith(" ") or line in "{}" for line in lines)  # indented below the top


def test_format_json_refuses_what_json_cannot_hold():
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        format_json({"x": [object()]})
    with pytest.raises(TypeError, match="not JSON serialisable"):
        format_json({"x": {1, 2}})


@pytest.mark.parametrize("text, key", [
    ('{"reconstruct": {"grid": {"level": 3}}, "reconstruct": {"grid": {"level": 5}}}', "reconstruct"),
    ('{"reconstruct": {"grid": {"level": 3, "level": 5}}}', "level"),
    ('[{"a": 1}, {"b": 2, "b": 2}]', "b"),
    ('{"": 1, "": 1}', ""),
])
def test_a_key_given_twice_is_refused(text, key):
    """The reviewer's D7: --params '{"reconstruct": {...}, "reconstruct": {...}}' kept the
    last one and dropped the other without a word."""
    with pytest.raises(InputError, match=rf"^--params: the key {key!r} is given twice in one object"):
        parse_json(text, "--params")


def test_duplicate_keys_are_refused_in_files_and_parameters_and_the_same_key_apart_is_not(tmp_path):
    from treecore.cli import _params_json

    path = tmp_path / "transforms.json"
    path.write_bytes(b'\xef\xbb\xbf{"fl_x": 30, "frames": [], "fl_x": 40}')
    with pytest.raises(InputError, match=rf"^{path}: the key 'fl_x' is given twice"):
        read_json(path)
    with pytest.raises(InputError, match=r"^--params: the key 'reconstruct' is given twice"):
        _params_json('{"reconstruct": {"grid": {"level": 3}}, "reconstruct": {}}')
    assert parse_json('{"a": {"a": 1}, "b": [{"a": 2}, {"a": 3}]}', "x") == {"a": {"a": 1}, "b": [{"a": 2}, {"a": 3}]}
