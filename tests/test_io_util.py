import os
import stat

import pytest

from kneeprep.io_util import atomic_path, file_hash, write_json_atomic


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    dest = tmp_path / "a.txt"
    dest.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(dest) as tmp:
            tmp.write_text("half")
            raise RuntimeError("fail")
    assert dest.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_atomic_write_mode_and_suffix(tmp_path):
    dest = tmp_path / "x.nii.gz"
    with atomic_path(dest) as tmp:
        assert "".join(tmp.suffixes).endswith(".nii.gz")
        tmp.write_bytes(b"1")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(dest.stat().st_mode) == 0o666 & ~mask


def test_file_hash_changes_with_content(tmp_path):
    p = tmp_path / "j.json"
    write_json_atomic(p, {"a": 1})
    h1 = file_hash(p)
    write_json_atomic(p, {"a": 2})
    assert file_hash(p) != h1
    d = tmp_path / "d"
    d.mkdir()
    (d / "f").write_text("x")
    h2 = file_hash(d)
    (d / "f").write_text("y")
    assert file_hash(d) != h2
