"""Optional features (`bake.extras`): without their extra, one error line naming it, exit 2."""
from __future__ import annotations

import sys

import pytest
from click.testing import CliRunner

from bake import extras
from bake.cli import main
from bake.files import BakeError
from conftest import box, write_level


@pytest.mark.parametrize("module", sorted(extras.EXTRAS))
def test_a_missing_optional_library_is_one_line_naming_its_extra(module, monkeypatch):
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    with pytest.raises(BakeError) as e:
        extras.require(module, "this feature")
    said = str(e.value)
    assert "\n" not in said and said.startswith("this feature needs ") and \
        f"pip install 'conviction-bake[{extras.EXTRAS[module]}]'" in said


def test_every_extra_named_is_declared_in_pyproject():
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    declared = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert set(extras.EXTRAS.values()) <= set(declared)


def test_bake_level_on_a_farm_without_distributed_says_which_extra(tmp_path, monkeypatch):
    v, f = box((0, 0, 0), (1, 1, 1))
    level = write_level(tmp_path / "l.glb", [{"name": "crate", "vertices": v, "faces": f}])
    monkeypatch.setitem(sys.modules, "distributed", None)
    res = CliRunner().invoke(main, ["level", str(level), "-o", str(tmp_path / "out"), "--scheduler", "local:1"])
    assert res.exit_code == 2, res.output
    assert res.output.count("\n") == 1 and "conviction-bake[farm]" in res.output
    assert not (tmp_path / "out").exists()
