"""File helpers (`bake.files`): portable file stems for object names."""
from __future__ import annotations

import io

import numpy as np
import pytest

from bake import files
from bake.files import MAX_STEM, file_stems


def test_file_stems_are_safe_distinct_and_portable():
    """Separators and dots cannot leave the folder; case-insensitive collisions are numbered; Windows
    device names (any case, any extension) are prefixed; a 300-character name is cut to MAX_STEM and stays
    distinct from another that shares its first MAX_STEM characters."""
    long_a, long_b = "a" * 300, "a" * 299 + "b"
    names = ["../up", "x/y", "Crate", "crate", ".hidden", "CON", "nul", "lpt1", "com3.v2", "console", "end.",
             long_a, long_b, ""]
    stems = file_stems(names)
    assert stems["../up"] == "_up" and stems["x/y"] == "x_y" and stems[".hidden"] == "hidden"
    assert stems["Crate"] == "Crate" and stems["crate"] == "crate_2"
    assert [stems[n] for n in ("CON", "nul", "lpt1", "com3.v2")] == ["_CON", "_nul", "_lpt1", "_com3.v2"]
    assert stems["console"] == "console" and stems["end."] == "end" and stems[""] == "object"
    assert len(stems[long_a]) == len(stems[long_b]) == MAX_STEM and stems[long_a] != stems[long_b]
    assert len({s.lower() for s in stems.values()}) == len(names)


@pytest.mark.parametrize("array", [np.arange(12.0).reshape(3, 4), np.asfortranarray(np.arange(6).reshape(2, 3)),
                                   np.array("a \\u00e9 {'shape': (1,)}"), np.zeros((0, 3), np.float32),
                                   np.array([True, False]), np.float64(2.5)], ids=str)
def test_npy_records_read_back_as_np_load_reads_them(array):
    """Two records in a row as np.save writes them, each equal to np.load's; one cut short is a ValueError."""
    one = io.BytesIO()
    np.save(one, array)
    record = one.getvalue()
    buf = io.BytesIO(record + record)
    first, second = files.load_npy(buf), files.load_npy(buf)
    expected = np.load(io.BytesIO(record))
    for got in (first, second):
        assert got.dtype == expected.dtype and got.shape == expected.shape and np.array_equal(got, expected)
    assert first.flags.f_contiguous == expected.flags.f_contiguous and buf.read() == b""
    for cut in (len(record) - 1, 20, 7):
        with pytest.raises(ValueError):
            files.load_npy(io.BytesIO(record[:cut]))
