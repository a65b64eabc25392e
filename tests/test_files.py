"""runtime.files: the one home of atomic writes (a file or folder appears whole or not at all)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from placechange_jax.runtime.files import (
    atomic_dir,
    atomic_path,
    atomic_write,
    json_default,
    tmp_name,
    write_json,
)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    write_json(path, {"x": 1})

    def dies(f):
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, dies, fsync=True)
    assert json.loads(path.read_text()) == {"x": 1}
    assert not list(tmp_path.glob("*.tmp"))


def test_json_bytes_and_numpy_fallback(tmp_path):
    obj = {"b": np.int64(3), "a": np.arange(2), "c": (1.5, "x")}
    write_json(tmp_path / "s.json", obj, indent=1, sort_keys=True)
    assert (tmp_path / "s.json").read_text() == json.dumps(
        {"a": [0, 1], "b": 3, "c": [1.5, "x"]}, indent=1, sort_keys=True
    )
    assert json_default(tmp_path) == str(tmp_path)  # anything else as its str


def test_text_mode_and_suffix(tmp_path):
    atomic_write(tmp_path / "t.csv", lambda f: f.write("a,b\r\n1,2\r\n"), text=True)
    assert (tmp_path / "t.csv").read_bytes() == b"a,b\r\n1,2\r\n"  # newline="": kept as written
    assert tmp_name(tmp_path / "f.png", keep_suffix=True).suffix == ".png"
    with atomic_path(tmp_path / "f.png", keep_suffix=True) as tmp:
        assert tmp.name.endswith(".tmp.png") and tmp.parent == tmp_path
        tmp.write_bytes(b"img")
    assert (tmp_path / "f.png").read_bytes() == b"img" and not list(tmp_path.glob("*.tmp*"))


def test_atomic_dir(tmp_path):
    out = tmp_path / "d"
    with pytest.raises(RuntimeError), atomic_dir(out) as tmp:
        (tmp / "x").write_text("1")
        raise RuntimeError
    assert not out.exists() and not list(tmp_path.iterdir())
    with atomic_dir(out) as tmp:
        (tmp / "x").write_text("1")
    assert (out / "x").read_text() == "1"
    with pytest.raises(OSError), atomic_dir(out) as tmp:  # never replaces a folder unasked
        (tmp / "y").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["x"]
    with atomic_dir(out, replace=True) as tmp:
        (tmp / "y").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["y"] and len(list(tmp_path.iterdir())) == 1
