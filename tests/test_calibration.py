"""Importing the [Offset] block of the ROBOTIS framework's config.ini."""

from pathlib import Path

import numpy as np
import pytest

from tuner.errors import FileFormatError
from tuner.robot.calibration import load_offsets, parse_offsets

CONFIG = """\
[Walking Config]
x_offset=-10.000000
p_gain=32

[Offset]
ID_01=40
id_03 = 90   ; comments and case do not matter to minIni
ID_15=-40
ID_07=-1024
ID_21=99
# ID_02 has no entry

[Camera]
Brightness=128
"""


def test_parses_offsets_in_id_order() -> None:
    offsets = parse_offsets(CONFIG)
    expected = np.zeros(20, dtype=int)
    expected[[0, 2, 14]] = [40, 90, -40]
    np.testing.assert_array_equal(offsets, expected)
    assert offsets.dtype.kind == "i"


def test_sentinel_and_missing_keys_read_as_zero() -> None:
    offsets = parse_offsets("[Offset]\nID_07=-1024\n")
    assert offsets[6] == 0 and not offsets.any()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[Walking Config]\nx_offset=1\n", "no \\[Offset\\] section"),
        ("[Offset]\nID_05=ten\n", "ID_05='ten' is not an integer"),
        ("[Offset]\nID_05=2000\n", "outside ±1023"),
        ("[Offset]\nID_05\n", "expected ID_nn=<ticks>"),
        ("[Offset\nID_05=1\n", "malformed section header"),
        ("[Offset]\nID_05=10\nid_05=20\n", r"robot\.ini:3: id_05 is given again \(first on line 2\)"),
        ("[Offset]\nID_05=\uff19\uff10\n", r"robot\.ini:2: ID_05='９０' is not an integer.*ASCII"),
        ("[Offset]\nID_05=1_0\n", r"robot\.ini:2: ID_05='1_0' is not an integer"),
        ("[Offset]\nID_\uff10\uff15=10\n", r"robot\.ini:2: key 'ID_０５' is not ID_01\.\.ID_20"),
        ("[Offset]\nID_0_5=10\n", r"robot\.ini:2: key 'ID_0_5' is not ID_01"),
        ("[Offset]\nID_5=10\n", r"robot\.ini:2: key 'ID_5' is not ID_01"),
        ("[Offset]\nID_005=10\n", r"robot\.ini:2: key 'ID_005' is not ID_01"),
    ],
)
def test_garbage_is_a_file_format_error(text: str, match: str) -> None:
    with pytest.raises(FileFormatError, match=match):
        parse_offsets(text, "robot.ini")


def test_load_from_file_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "config.ini"
    path.write_text(CONFIG)
    assert load_offsets(path)[2] == 90
    with pytest.raises(FileFormatError, match="cannot read"):
        load_offsets(tmp_path / "missing.ini")
    binary = tmp_path / "walk.npz"
    binary.write_bytes(b"PK\x03\x04\x00\x00binary")
    with pytest.raises(FileFormatError, match=r"not a text config\.ini"):
        load_offsets(binary)
