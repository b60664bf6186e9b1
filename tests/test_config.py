"""The pipeline file (`bake.config`): aliases bounded before they are expanded, values echoed cut short."""
from __future__ import annotations

import time

import pytest

from bake import config
from bake.files import BakeError

STAGES = {"vertex_ao", "lightmap_ao"}


def _bomb(levels: int) -> str:
    """A "billion laughs" file: each level's list holds 9 aliases of the one below, 9^levels leaves."""
    lines = ['    l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"    l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "stages:\n  vertex_ao:\n" + "\n".join(lines) + "\n"


@pytest.mark.parametrize("levels", [6, 8, 9])
def test_an_alias_bomb_is_refused_before_it_expands(tmp_path, levels):
    """9^6 to 9^9 leaves: one short error line in well under a second (expanded, 9^9 hangs and 9^8 takes
    gigabytes), not the expanded value."""
    (tmp_path / "p.yaml").write_text(_bomb(levels))
    start = time.perf_counter()
    with pytest.raises(BakeError, match="aliases expand to more than 100,000 values") as e:
        config.load(tmp_path / "p.yaml", STAGES)
    assert time.perf_counter() - start < 5 and len(str(e.value)) < 300


def test_an_alias_inside_itself_is_refused(tmp_path):
    (tmp_path / "p.yaml").write_text("stages:\n  vertex_ao: &a\n    receivers: *a\n")
    with pytest.raises(BakeError, match="aliases expand"):
        config.load(tmp_path / "p.yaml", STAGES)


def test_anchors_and_merge_keys_within_the_bound_load(tmp_path):
    (tmp_path / "p.yaml").write_text("stages:\n  vertex_ao: &d\n    samples: 64\n    distance: 2.0\n"
                                     "  lightmap_ao:\n    <<: *d\n    texels_per_unit: 8\n")
    cfg = config.load(tmp_path / "p.yaml", STAGES)
    assert cfg.stages["lightmap_ao"] == {"samples": 64, "distance": 2.0, "texels_per_unit": 8}


def test_a_huge_value_is_echoed_cut_short(tmp_path):
    """A megabyte-long value in a setting is one error line of bounded length naming its size."""
    from bake import pipeline
    from bake.vertex_ao import stage

    cfg = config.Config(stages={"vertex_ao": {"method": "x" * 1_000_000}})
    with pytest.raises(BakeError) as e:
        pipeline.stage_settings(stage.STAGE, cfg)
    said = str(e.value)
    assert "\n" not in said and len(said) < 500 and "characters)" in said
