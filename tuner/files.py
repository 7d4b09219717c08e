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


def write_atomically(path: Path | str, write: Callable[[BinaryIO], None]) -> None:
    """Call ``write(fh)`` on a fresh temporary file next to ``path``, fsync it, rename it to ``path``.

    The temporary name is unique per call (``.<name>.<uuid>.tmp``, created exclusively, with the
    usual umask permissions), so concurrent writers never share one; it is removed if anything fails.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "xb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def is_npz(path: Path | str) -> bool:
    """True if ``path`` is a zip archive (what ``np.savez`` writes); OSError if it cannot be opened.

    Checked before ``np.load`` because numpy takes any non-zip file for a pickle and would report a
    text file as "pickled (object) data".
    """
    with open(path, "rb") as fh:
        return zipfile.is_zipfile(fh)
