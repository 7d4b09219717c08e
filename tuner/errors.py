"""The one exception root of the tuner.

Every error a user can cause derives from :class:`TunerError`, so the CLI and the UI can show its
message instead of a traceback. Modules define their own specific subclasses next to the code
that raises them; the messages say what was wrong and what is allowed.
"""


class TunerError(Exception):
    """Root of every error the tuner reports to a person."""


class ParameterError(TunerError, ValueError):
    """A parameter is outside its allowed range (names the field, the value and the range)."""

    def __init__(self, field: str, value: object, allowed: str) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}={value!r} is not allowed: {allowed}")


class FileFormatError(TunerError):
    """A file (gait, parameters, offsets) is corrupt, foreign or of the wrong version."""
