import os

import pytest

from packbench._io import atomic_write_bytes, atomic_write_json


def test_atomic_write__replaces_whole_file_with_umask_mode(tmp_path):
    path = tmp_path / "sub" / "a.json"
    atomic_write_json(path, {"x": 1})
    atomic_write_json(path, {"x": 2})
    assert path.read_text() == '{\n  "x": 2\n}\n'
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # like open(), not mkstemp's 0600
    assert [p.name for p in path.parent.iterdir()] == ["a.json"]  # no temporary left behind


def test_atomic_write__failure_keeps_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "a.bin"
    atomic_write_bytes(path, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # fails inside the write
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_portable_path__names_no_machine_folder(tmp_path, monkeypatch):
    from pathlib import Path

    import packbench
    from packbench.paths import portable_path

    monkeypatch.setenv("PACKBENCH_HOME", str(tmp_path / "home"))
    assert portable_path(tmp_path / "home" / "runs" / "x" / "ckpt") == "<data root>/runs/x/ckpt"
    shipped = Path(packbench.__file__).parent / "learned" / "weights" / "blockout"
    assert portable_path(shipped) == "packbench/learned/weights/blockout"
    assert portable_path("/somewhere/else/file.pt") == "file.pt"


def test_local_path__inverts_portable_path_on_this_machine(tmp_path, monkeypatch):
    from pathlib import Path

    import packbench
    from packbench.paths import local_path, portable_path

    monkeypatch.setenv("PACKBENCH_HOME", str(tmp_path / "home"))
    inside = (tmp_path / "home" / "runs" / "x" / "ckpt").resolve()
    shipped = Path(packbench.__file__).resolve().parent / "learned" / "weights" / "blockout"
    assert local_path(portable_path(inside)) == inside and local_path(portable_path(shipped)) == shipped
    assert local_path("file.pt") == Path("file.pt")  # a bare name stays what it was
