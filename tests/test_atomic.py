"""rotorswarm.atomic: a file is replaced whole or left as it was."""

from __future__ import annotations

import json

import pytest

from rotorswarm.atomic import replace_atomically, write_bytes_atomically, write_json_atomically


def test_a_file_is_replaced_whole_and_no_temporary_file_is_left(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text("old")
    write_json_atomically(path, {"a": 1, "b": [1.5, 2]})
    assert json.loads(path.read_text()) == {"a": 1, "b": [1.5, 2]}
    write_bytes_atomically(tmp_path / "blob", b"\x00\x01")
    assert (tmp_path / "blob").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blob", "summary.json"]


def test_a_writer_that_fails_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = tmp_path / "table.parquet"
    path.write_text("the old table")

    def half_then_fail(p):
        p.write_text("half a ta")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        replace_atomically(path, half_then_fail)
    assert path.read_text() == "the old table"
    assert [p.name for p in tmp_path.iterdir()] == ["table.parquet"]
    with pytest.raises(TypeError):  # not JSON: refused before anything is replaced
        write_json_atomically(path, {"x": object()})
    assert path.read_text() == "the old table"
