"""Files the tuner writes and reads back: atomic replacement, and telling an .npz archive from junk.

Standard library only, so both the gait module and the numpy-only deploy path (the robot's PC) use
it. A gait or a deployment log is written to a temporary file of its own in the same folder,
synced, and renamed over the target: a crash, a full disk or a second writer of the same name (two
browser tabs accepting one gait name) never leaves a half-written or interleaved file behind.
"""

from __future__ import annotations

import os
import uuid
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
"""What ``np.load`` looks for at offset 0 (a local file header, or the end record of an empty zip)."""


def write_atomically(path: Path | str, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(fh)`` on a fresh temporary file next to ``path``, fsync it, rename it to ``path``.

    The temporary name is unique per call (``.<name>.<uuid>.tmp``, created exclusively, with the
    usual umask permissions), so concurrent writers never share one; it is removed if anything fails.
    An OSError names ``path``, the file the caller asked for, not the hidden temporary.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "xb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if exc.errno is None:
            raise OSError(f"cannot write {path}: {exc}") from exc
        raise OSError(exc.errno, exc.strerror, str(path)) from exc
    finally:
        tmp.unlink(missing_ok=True)


def npz_problem(path: Path | str) -> str | None:
    """None if ``path`` is a zip archive ``np.load`` opens as an .npz, else what it is instead (for an
    error message); OSError if it cannot be opened.

    Checked before ``np.load`` because numpy takes any file not starting with a zip header for a
    pickle, and would report a text file, or a zip with data in front of it, as "pickled data".
    """
    with open(path, "rb") as fh:
        head = fh.read(4)
        if not zipfile.is_zipfile(fh):
            return "not an .npz archive" if head else "empty, not an .npz archive"
        if head in _ZIP_MAGIC:
            return None
        with zipfile.ZipFile(fh) as archive:
            infos = archive.infolist()
        start = min((info.header_offset for info in infos), default=0)
        return f"a zip archive with data in front of it (its first entry starts at byte {start}), not an .npz"


def is_npz(path: Path | str) -> bool:
    """True if ``path`` is an .npz archive ``np.load`` can open (see :func:`npz_problem`)."""
    return npz_problem(path) is None
