"""A robot's servo calibration: the ``[Offset]`` block of the ROBOTIS framework's ``config.ini``.

Why: each DARwIn-OP's horns sit a few ticks off their nominal zero; the framework's
``offset_tuner`` measures that per servo and MotionManager adds it to every goal it sends. We add
the same numbers, so a gait tuned here lands on the robot as it would from the framework.

Format (facts/darwin-op-bus-and-tuners.md §4): keys ``ID_01``..``ID_20``, integer MX-28 ticks,
one ``key=value`` a line (minIni: case-insensitive names, ``;``/``#`` comments). A missing key
keeps 0. The framework reads each key with −1024 as its "not set" default, so a literal −1024
also means 0. Other sections and unknown keys are ignored, as the framework ignores them.

Strict where a file could be read two ways (issue 14: a plain reader and ours disagreed and put
goals outside the joint limits): a servo given twice, a key that looks like an ID key but is not
``ID_`` + two ASCII digits (``ID_1``, ``ID_013``, ``ID_1_3``, full-width digits: the framework
looks up ``ID_%.2d`` and would not see it), or a value that is not plain ASCII ``[+-]digits``
(``1_0``, full-width digits, which Python's ``int`` would accept) is refused with file:line.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from tuner.darwin import NUM_JOINTS
from tuner.errors import FileFormatError

SECTION = "offset"
UNSET = -1024
"""The framework's "no offset stored" sentinel; reads as 0."""
MAX_OFFSET = 1023
"""Largest |offset| accepted (a quarter turn); anything larger is a corrupt file, not a horn; ticks."""
_KEY = re.compile(r"id_([0-9]{2})", re.IGNORECASE | re.ASCII)
_ID_LIKE = re.compile(r"id\W*_?\W*\d|id_", re.IGNORECASE)
"""A key a person or another reader could take for an ID key (Unicode digits included)."""
_TICKS = re.compile(r"[+-]?[0-9]+", re.ASCII)


def parse_offsets(text: str, source: str = "<text>") -> np.ndarray:
    """Offsets (20,) int ticks, column i = servo ID i+1, from the text of a config.ini."""
    offsets = np.zeros(NUM_JOINTS, dtype=np.int64)
    section: str | None = None
    seen = False
    given: dict[int, int] = {}  # servo ID -> line it was set on
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split(";", 1)[0].split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("["):
            if not line.endswith("]"):
                raise FileFormatError(f"{source}:{number}: malformed section header {raw.strip()!r}")
            section = line[1:-1].strip().lower()
            seen |= section == SECTION
            continue
        if section != SECTION:
            continue
        key, sep, value = line.partition("=")
        match = _KEY.fullmatch(key.strip())
        if not sep:
            raise FileFormatError(
                f"{source}:{number}: expected ID_nn=<ticks> in [Offset], got {raw.strip()!r}"
            )
        if match is None:
            if _ID_LIKE.match(key.strip()):
                raise FileFormatError(
                    f"{source}:{number}: key {key.strip()!r} is not ID_01..ID_{NUM_JOINTS:02d} "
                    "(ID_ and exactly two ASCII digits, as the framework reads it)"
                )
            continue
        servo = int(match.group(1))
        if not 1 <= servo <= NUM_JOINTS:
            continue
        if servo in given:
            raise FileFormatError(
                f"{source}:{number}: {key.strip()} is given again (first on line {given[servo]}); "
                "one value per servo"
            )
        given[servo] = number
        if not _TICKS.fullmatch(value.strip()):
            raise FileFormatError(
                f"{source}:{number}: {key.strip()}={value.strip()!r} is not an integer number of ticks "
                "(ASCII digits with an optional sign)"
            )
        ticks = int(value.strip())
        if ticks == UNSET:
            ticks = 0
        if abs(ticks) > MAX_OFFSET:
            raise FileFormatError(
                f"{source}:{number}: {key.strip()}={ticks} ticks is outside ±{MAX_OFFSET} (a quarter turn)"
            )
        offsets[servo - 1] = ticks
    if not seen:
        raise FileFormatError(f"{source}: no [Offset] section (expected keys ID_01..ID_{NUM_JOINTS:02d})")
    return offsets


def load_offsets(path: Path | str) -> np.ndarray:
    """Offsets (20,) int ticks from a config.ini file; FileFormatError if unreadable or malformed."""
    path = Path(path)
    try:
        # Comments may be in any 8-bit encoding; only the ASCII keys and numbers matter.
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise FileFormatError(f"cannot read offsets file {path}: {exc}") from exc
    if "\x00" in text:
        raise FileFormatError(f"{path} is not a text config.ini")
    return parse_offsets(text, str(path))
