"""srwm.atomic: a file is replaced whole or left as it was."""

import os
import stat

import numpy as np
import pytest

from srwm.atomic import atomic_path, atomic_write_text


def test_a_write_replaces_the_file_whole_with_an_ordinary_mode(tmp_path):
    p = tmp_path / "sub" / "a.json"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two" and os.listdir(p.parent) == ["a.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask
    with atomic_path(tmp_path / "x.npz", suffix=".npz") as tmp:  # np.savez keeps a name ending in .npz
        np.savez(tmp, a=np.arange(3))
    assert np.load(tmp_path / "x.npz")["a"].tolist() == [0, 1, 2]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["a.txt"]
