"""Atomic JSON writes: a reader sees the old file or the whole new one, never a half-written one."""

import json

import pytest

from lerobot_trajfm.datasets.io import write_json_atomic


def test_writes_the_object_with_the_asked_indent(tmp_path):
    path = write_json_atomic(tmp_path / "r.json", {"a": [1, 2]}, indent=4)
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    assert path.read_text() == json.dumps({"a": [1, 2]}, indent=4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no temporary file left behind


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    import lerobot_trajfm.datasets.io as io

    path = tmp_path / "r.json"
    write_json_atomic(path, {"old": True})
    with pytest.raises(TypeError):
        write_json_atomic(path, {"new": object()})  # not JSON-serialisable
    written = []

    def crash(src, dst):  # the writer dies after writing the new content, before the rename
        written.append(json.loads(open(src).read()))
        raise OSError("disk gone")

    monkeypatch.setattr(io.os, "replace", crash)
    with pytest.raises(OSError, match="disk gone"):
        write_json_atomic(path, {"new": True})
    assert written == [{"new": True}]  # the new content went to a temporary, not to the file
    assert json.loads(path.read_text()) == {"old": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
