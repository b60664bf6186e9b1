"""File helpers (`bake.files`): portable file stems for object names."""
from __future__ import annotations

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
