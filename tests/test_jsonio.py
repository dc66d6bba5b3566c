"""treecore.jsonio.format_json: the text every manifest is written as."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from treecore.jsonio import format_json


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
