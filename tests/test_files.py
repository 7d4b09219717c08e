"""Atomic file replacement and the .npz sniff shared by gait files and deployment logs."""

import io
import os
import stat

import numpy as np
import pytest

from tuner.files import is_npz, npz_problem, write_atomically


def test_replaces_whole_with_its_own_temporary_and_ordinary_permissions(tmp_path):
    path = tmp_path / "walk.npz"
    path.write_bytes(b"old")
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    temporaries: list[str] = []

    def write(fh: io.BufferedWriter) -> None:
        temporaries.append(os.path.basename(fh.name))
        fh.write(b"new")

    write_atomically(path, write)
    write_atomically(path, write)
    assert path.read_bytes() == b"new"
    assert temporaries[0] != temporaries[1] and all(n.startswith(".walk.npz.") for n in temporaries)
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)  # umask, not 0600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain", "walk.npz"]


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "log.npz"
    path.write_bytes(b"old")

    def fail(fh: io.BufferedWriter) -> None:
        fh.write(b"half")
        raise OSError("disk full (injected)")

    with pytest.raises(OSError, match="disk full"):
        write_atomically(path, fail)
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["log.npz"]


def test_is_npz_tells_an_archive_from_text_and_pickles(tmp_path):
    np.savez(tmp_path / "a.npz", x=np.zeros(2))
    np.save(tmp_path / "b.npy", np.zeros(2))
    (tmp_path / "c.npz").write_text("stride_length = 0.05\n")
    assert is_npz(tmp_path / "a.npz")
    assert not is_npz(tmp_path / "b.npy") and not is_npz(tmp_path / "c.npz")
    with pytest.raises(FileNotFoundError):
        is_npz(tmp_path / "missing.npz")


def test_an_error_names_the_users_path_not_the_temporary(tmp_path):
    target = tmp_path / "no-such-folder" / "walk.npz"
    with pytest.raises(FileNotFoundError) as err:
        write_atomically(target, lambda fh: fh.write(b"x"))
    assert err.value.filename == str(target) and ".tmp" not in str(err.value)
    folder = tmp_path / "a-folder"
    folder.mkdir()
    with pytest.raises(IsADirectoryError) as err:  # the rename over a folder fails
        write_atomically(folder, lambda fh: fh.write(b"x"))
    assert err.value.filename == str(folder) and [p.name for p in tmp_path.iterdir()] == ["a-folder"]


def test_a_zip_with_data_in_front_is_named_as_such(tmp_path):
    np.savez(tmp_path / "a.npz", x=np.zeros(2))
    (tmp_path / "j.npz").write_bytes(b"#!junk\n" * 5 + (tmp_path / "a.npz").read_bytes())
    (tmp_path / "e.npz").write_bytes(b"")
    assert npz_problem(tmp_path / "a.npz") is None
    assert npz_problem(tmp_path / "j.npz") == (
        "a zip archive with data in front of it (its first entry starts at byte 35), not an .npz"
    )
    assert not is_npz(tmp_path / "j.npz")
    assert npz_problem(tmp_path / "e.npz") == "empty, not an .npz archive"
