"""The one exception root of the tuner.

Every error a user can cause derives from :class:`TunerError`, so the CLI and the UI can show its
message instead of a traceback. Modules define their own specific subclasses next to the code
that raises them; the messages say what was wrong and what is allowed.
"""

import math
import reprlib


def shown(value: object) -> str:
    """``repr(value)`` cut to one readable line: a 10**400 from a file or a flag is not printed whole
    (and an int past Python's 4300-digit limit cannot be printed at all)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        digits = math.floor(value.bit_length() * math.log10(2)) + 1  # within one of the true count
        return f"{'-' if value < 0 else ''}<an integer of ~{digits} digits>"
    return reprlib.repr(value)


class TunerError(Exception):
    """Root of every error the tuner reports to a person."""


class ParameterError(TunerError, ValueError):
    """A parameter is outside its allowed range (names the field, the value and the range)."""

    def __init__(self, field: str, value: object, allowed: str) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}={shown(value)} is not allowed: {allowed}")


class FileFormatError(TunerError):
    """A file (gait, parameters, offsets) is corrupt, foreign or of the wrong version."""
