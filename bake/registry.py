"""The bake stages in run order: the one list the pipeline loops over (`bake.stage.Stage`). A new stage is
one entry here and its own module."""
from __future__ import annotations

from .characters import stage as character_ao
from .fields import stage as ao_fields
from .lightmaps import stage as lightmap_ao
from .occluders import stage as occluders
from .vertex_ao import stage as vertex_ao
from .fields import volume as level_volume
from .stage import Stage

STAGES: dict[str, Stage] = {s.name: s for s in (vertex_ao.STAGE, lightmap_ao.STAGE, ao_fields.STAGE,
                                                level_volume.STAGE, character_ao.STAGE, occluders.STAGE)}
# A stage hands work only to a later one, which names it in `after`.
assert all(s.after is None or (s.after in STAGES and list(STAGES).index(s.after) < list(STAGES).index(s.name)
                               and STAGES[s.after].hands_over) for s in STAGES.values())
